"""The paper experiments' runs, read back from the campaign that ran them, and their numbers.

A part of the paper suite (`plan.paper_suite`) is a campaign directory: its results table
holds one row per run, and with `episode_logs` each run's per-step log.csv and metrics.json
(`campaign.runner.episode_dir`). `read_part_runs` turns them into a `RunResult` per run, its
metrics the campaign row's (collision, clearance, depth, intervention, infeasible steps) plus
`run_metrics`, what the paper's report needs beyond them, all from ground truth and the log;
`summarize` gives the across-run statistics of one setting and predictor.
"""

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Sequence

import numpy as np

from nerfcbf_drake.experiments.plan import FAR_M
from nerfcbf_drake.outputs import PathLike

if TYPE_CHECKING:
    from nerfcbf_drake.scenes.mesh_distance import MeshDistance

# Results-table columns a run's metrics take from its campaign row.
ROW_METRICS = (
    "collided",
    "min_true_clearance_m",
    "tick_min_true_clearance_m",
    "min_true_depth_m",
    "mean_intervention",
    "max_intervention",
    "infeasible_steps",
    "steps",
)


@dataclass
class RunResult:
    """One closed-loop run: its part, predictor, seed, metrics and logged table."""

    key: str  # the part's name.
    predictor: str
    seed: int
    metrics: dict
    table: dict  # StepLogger columns -> arrays.
    extra: dict = field(default_factory=dict)  # the controller's own (metrics.json "controller").


def summary_stats(values: Iterable[Optional[float]]) -> Dict[str, float]:
    """mean, min, max, std and n of the finite values (NaN statistics and n = 0 if none)."""
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if len(values) == 0:
        return {"mean": math.nan, "min": math.nan, "max": math.nan, "std": math.nan, "n": 0}
    return {
        "mean": float(values.mean()),
        "min": float(values.min()),
        "max": float(values.max()),
        "std": float(values.std()),
        "n": int(len(values)),
    }


def run_metrics(
    table: Dict[str, np.ndarray], dynamics: str, mesh: Optional["MeshDistance"] = None
) -> Dict[str, Any]:
    """Per-run numbers beyond the campaign row's, all from ground truth: the first
    intervention, intervention while far, the sharpest braking, speeds (double integrator),
    surface crossings (`collision.surface_crossings`, with the scene's `MeshDistance`) and
    step times."""
    from nerfcbf_drake.evaluation.collision import surface_crossings

    intervened = table["intervened"] > 0.5
    depth = table["true_min_depth"]
    clearance = table["true_clearance"]
    out: Dict[str, Any] = {}
    if np.any(intervened):
        k = int(np.argmax(intervened))
        out["first_intervention_t"] = float(table["t"][k])
        out["first_intervention_true_depth"] = float(depth[k])
        out["first_intervention_true_clearance"] = float(clearance[k])
        out["first_intervention_h"] = float(table["h"][k])
    else:
        out["first_intervention_h"] = math.nan
        out["first_intervention_t"] = math.nan
        out["first_intervention_true_depth"] = math.nan
        out["first_intervention_true_clearance"] = math.nan
    far = depth > FAR_M
    out["max_intervention_beyond_1m"] = (
        float(np.max(table["intervention"][far])) if np.any(far) else 0.0
    )
    out["intervened_steps_beyond_1m"] = int(np.sum(intervened & far))
    # How sharply the filter brakes: the largest rise of the intervention from one step to the
    # next (the paper's reason why small alpha needs larger interventions).
    jumps = np.diff(table["intervention"])
    out["max_intervention_jump"] = float(jumps.max()) if len(jumps) else 0.0
    if dynamics == "double":
        speed = np.hypot(table["vx"], table["vy"])
        out["max_speed"] = float(speed.max())
        out["final_speed"] = float(speed[-1])
    if mesh is not None:
        pos = np.stack([table["x"], table["y"], table["z"]], axis=1)
        crossed = surface_crossings(mesh, pos)
        out["surface_crossings"] = int(crossed.sum())
        out["passed_through_surface"] = bool(crossed.any())
    out["median_step_ms"] = float(np.median(table["compute_ms"]))
    out["p95_step_ms"] = float(np.percentile(table["compute_ms"], 95))
    out["max_step_ms"] = float(np.max(table["compute_ms"]))
    return out


def read_part_runs(
    part_dir: PathLike,
    mesh: Optional["MeshDistance"],
    predictors: Optional[Sequence[str]] = None,
) -> Dict[str, List[RunResult]]:
    """{predictor: [RunResult] in run order} of the campaign in `part_dir` (predictors in the
    order of `predictors` when given).

    Raises:
        RuntimeError: an episode failed, or ran without its log (a campaign run without
            `episode_logs`): the report needs every run.
    """
    from nerfcbf_drake.campaign.results import read_results
    from nerfcbf_drake.campaign.runner import episode_dir
    from nerfcbf_drake.evaluation.metrics import read_log

    part_dir = Path(part_dir)
    rows = sorted(read_results(part_dir).to_pylist(), key=lambda r: r["episode_id"])
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        r = failed[0]
        raise RuntimeError(
            f"{len(failed)} run(s) of {part_dir} failed, e.g. episode {r['episode_id']} "
            f"({r['predictor']}): {r['error']} (see {part_dir / 'REPORT.md'})"
        )
    out: Dict[str, List[RunResult]] = {p: [] for p in predictors or ()}
    for row in rows:
        directory = episode_dir(part_dir, row["episode_id"])
        if not (directory / "log.csv").is_file():
            raise RuntimeError(
                f"episode {row['episode_id']} of {part_dir} has no log in {directory} (run "
                "without episode logs?); rerun into a fresh output directory"
            )
        metrics = json.loads((directory / "metrics.json").read_text())
        table = read_log(directory / "log.csv")
        metrics.update({k: row[k] for k in ROW_METRICS})
        metrics.update(run_metrics(table, row["plant"], mesh))
        out.setdefault(row["predictor"], []).append(
            RunResult(
                part_dir.name,
                row["predictor"],
                int(row["seed"]),
                metrics,
                table,
                metrics.get("controller") or {},
            )
        )
    return out


SUMMARY_KEYS = (
    "min_true_depth_m",
    "min_true_clearance_m",
    "final_true_depth_m",
    "max_intervention",
    "mean_intervention",
    "first_intervention_true_depth",
    "first_intervention_t",
    "max_intervention_beyond_1m",
    "median_step_ms",
    "p95_step_ms",
    "max_step_ms",
    "max_speed",
    "final_speed",
    "infeasible_steps",
    "intervened_steps",
    "first_intervention_h",
    "max_intervention_jump",
)


def summarize(results: Sequence[RunResult]) -> dict:
    """Across-run statistics of one setting and predictor."""
    m = [r.metrics for r in results]
    out: Dict[str, Any] = {
        k: summary_stats([x.get(k) for x in m]) for k in SUMMARY_KEYS if any(k in x for x in m)
    }
    # A collision is the swept-path one of the campaign row (`collision.swept_check`: the body
    # sphere along the path between logged states touched the mesh); going through a surface
    # is one way to collide, counted apart for the report.
    out["collisions"] = int(sum(bool(x["collided"]) for x in m))
    out["passed_through"] = int(sum(bool(x.get("passed_through_surface")) for x in m))
    out["runs"] = len(m)
    out["steps"] = int(m[0]["steps"]) if m else 0
    return out
