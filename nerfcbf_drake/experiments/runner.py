"""Closed-loop runs of the paper's settings: the plan, the runner and per-run metrics.

`ExperimentRunner.run_setting` runs one setting (plant, controller, CBF parameters) N times with
each predictor through `episode.run_episode` and keeps a `RunResult` per run. Run k of a
setting uses seed `seed + k`: it draws the CBF's random candidates and a small perturbation of
the start pose (the paper starts "approximately 2.5 m" from the wall) of `start_jitter_m`
meters in x and y and `start_jitter_deg` degrees in yaw. `run_metrics` adds what the report
needs beyond `evaluation.metrics.compute_metrics`, all from ground truth; `summarize` gives the
across-run statistics of one setting.
"""

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nerfcbf_drake.baselines.nerf_navigation import NerfNavConfig
from nerfcbf_drake.config import TeleopConfig

PAPER_DENSITY_DC = (-20.0, -30.0, -40.0)  # 1/m; the paper's density-CBF d_c values.
DC_SWEEP = (0.1, 0.5, 0.9)
ALPHA_SWEEP = (0.25, 0.5, 0.75)
FAR_M = 1.0  # meters; "far from the wall" for NeRF-Navigation's early-intervention claim.


@dataclass
class ExperimentConfig(TeleopConfig):
    """`TeleopConfig` plus the baselines' settings (read by `make_baseline_controller`)."""

    nerf_nav: NerfNavConfig = field(default_factory=NerfNavConfig)
    cache_dir: str = ""  # where the ground-truth density grid is cached; empty: no cache.


@dataclass
class Plan:
    """How much of everything to run."""

    duration: float = 10.0  # seconds of simulated time per run (the paper's 10 s).
    runs: int = 5  # runs per setting (the paper's 5).
    sweep_runs: int = 5
    nav_runs: int = 5
    density_runs: int = 5
    reference_runs: int = 5  # runs of the ground-truth reference rows.
    start_jitter_m: float = 0.02  # meters (std) in x and y.
    start_jitter_deg: float = 1.0  # degrees (std) in yaw.
    # NeRF-Navigation at 1/5 of the published 2500/250 iterations, so that its 20 runs (two
    # plants, ours and the reference) fit the 30-minute budget with the rest.
    nav: NerfNavConfig = field(
        default_factory=lambda: NerfNavConfig(first_iterations=500, replan_iterations=50)
    )
    runtime_repeats: int = 30
    published_nav_timing: bool = True  # also time one plan at the published iteration counts.
    # One closed-loop run per plant at the published 2500/250 iterations (ground-truth density),
    # to see whether the scaled counts change the outcome; its duration in seconds, 0: none.
    published_nav_run_s: float = 10.0
    slice_resolution: float = 0.025  # meters.
    video: bool = True
    # Online mapping of the NeRF rows. "inline" refines the map inside the tick that added the
    # keyframe; with "thread" the commits land at wall-clock-dependent ticks (two runs of one
    # seed differed by 0.2 m/s in command). See docs/experiments.md, reproducibility.
    mapping: str = "inline"


def make_plan(quick):
    """The full run (the paper's protocol) or `--quick` (one short run of each)."""
    if not quick:
        return Plan()
    return Plan(
        duration=4.0,
        runs=1,
        sweep_runs=1,
        nav_runs=1,
        density_runs=1,
        reference_runs=1,
        nav=NerfNavConfig(horizon_s=1.0, first_iterations=20, replan_iterations=4),
        runtime_repeats=5,
        published_nav_timing=False,
        published_nav_run_s=0.0,
        slice_resolution=0.1,
        video=True,
    )


@dataclass
class RunResult:
    """One closed-loop run."""

    key: str
    predictor: str
    seed: int
    metrics: dict
    table: dict  # StepLogger columns -> arrays.
    extra: dict = field(default_factory=dict)


def summary_stats(values):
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


def segments_cross_mesh(vertices, triangles, p0, p1, eps=1e-9):
    """True for each segment p0[k] -> p1[k] that passes through a triangle (Moller-Trumbore).

    Catches a robot that jumps through a thin surface between two control steps, which a
    per-step clearance can miss.
    """
    p0 = np.atleast_2d(np.asarray(p0, float))
    p1 = np.atleast_2d(np.asarray(p1, float))
    a = vertices[triangles[:, 0]]
    e1 = vertices[triangles[:, 1]] - a
    e2 = vertices[triangles[:, 2]] - a
    out = np.zeros(len(p0), dtype=bool)
    for k, (o, q) in enumerate(zip(p0, p1)):
        d = q - o
        if not np.any(d):
            continue
        pvec = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        ok = np.abs(det) > eps
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = o - a
        u = np.einsum("ij,ij->i", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        v = (qvec @ d) * inv
        t = np.einsum("ij,ij->i", e2, qvec) * inv
        out[k] = bool(np.any(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)))
    return out


def run_metrics(table, dynamics, scene=None):
    """Per-run numbers beyond `evaluation.metrics.compute_metrics`, all from ground truth."""
    intervened = table["intervened"] > 0.5
    depth = table["true_min_depth"]
    clearance = table["true_clearance"]
    out = {}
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
    if scene is not None:
        pos = np.stack([table["x"], table["y"], table["z"]], axis=1)
        crossed = segments_cross_mesh(scene.vertices, scene.triangles, pos[:-1], pos[1:])
        out["surface_crossings"] = int(crossed.sum())
        out["passed_through_surface"] = bool(crossed.any())
    out["median_step_ms"] = float(np.median(table["compute_ms"]))
    out["p95_step_ms"] = float(np.percentile(table["compute_ms"], 95))
    out["max_step_ms"] = float(np.max(table["compute_ms"]))
    return out


class ExperimentRunner:
    """Runs closed-loop settings and keeps their results.

    Args:
        out_dir: output directory (raw logs go to out_dir/raw/...).
        plan: a `Plan`.
        predictor: the foresight of "ours" rows ("nerf" or "ground-truth").
        seed: base seed; run k of a setting uses seed + k.
        progress: a tqdm bar (or None) advanced once per run.
    """

    def __init__(self, out_dir, plan, predictor, seed=0, progress=None):
        from nerfcbf_drake.scenes.scene import default_start_pose, load_scene

        self.out_dir = Path(out_dir)
        self.plan = plan
        self.predictor = predictor
        self.seed = seed
        self.progress = progress
        self.scene = load_scene(None)
        self.start = np.asarray(default_start_pose(self.scene), dtype=np.float64)
        from nerfcbf_drake.cache import cache_root

        # Ground-truth density grids are cached by content hash, so runs and CI reuse them.
        self.cache_dir = str(cache_root() / "density")
        self.results = {}

    @property
    def predictors(self):
        """The predictors each setting runs with: ours first, then the ground-truth reference."""
        return (
            [self.predictor]
            if self.predictor == "ground-truth"
            else [self.predictor, "ground-truth"]
        )

    def runs_for(self, predictor, runs):
        return runs if predictor == self.predictor else min(runs, self.plan.reference_runs)

    def start_for(self, seed):
        rng = np.random.default_rng([seed, 7])
        start = self.start.copy()
        start[:2] += rng.normal(0.0, self.plan.start_jitter_m, size=2)
        start[3] += math.radians(rng.normal(0.0, self.plan.start_jitter_deg))
        return start

    def config(self, dynamics, controller, predictor, seed, nav=None, duration=None, **cbf):
        cfg = ExperimentConfig(
            dynamics=dynamics,
            policy="forward",
            predictor=predictor,
            controller=controller,
            duration=duration or self.plan.duration,
            headless=True,
            seed=seed,
            rig="front",  # The paper's camera.
            start=[float(v) for v in self.start_for(seed)],
            forward_magnitude=1.0,
            nerf_nav=nav or self.plan.nav,
            cache_dir=self.cache_dir,
            mapping=self.plan.mapping,
        )
        # The paper's candidate search (Gaussian batches), unless a setting says otherwise.
        cfg.cbf = dataclasses.replace(cfg.cbf, **{"search": "paper", **cbf})
        return cfg.validate()

    def run_setting(
        self, key, dynamics, controller, runs, predictors=None, nav=None, duration=None, **cbf
    ):
        """Runs one setting with each predictor; stores and returns {predictor: [RunResult]}."""
        from nerfcbf_drake.sim.episode import run_episode

        out = {}
        for predictor in predictors or self.predictors:
            results = []
            for k in range(self.runs_for(predictor, runs)):
                seed = self.seed + k
                cfg = self.config(
                    dynamics, controller, predictor, seed, nav=nav, duration=duration, **cbf
                )
                cfg.out = str(self.out_dir / "raw" / key / predictor / f"run{k}")
                if self.progress is not None:
                    self.progress.set_description(f"{key} [{predictor}] run {k + 1}")
                metrics, systems = run_episode(cfg)
                table = systems.logger.table()
                metrics.update(run_metrics(table, dynamics, self.scene))
                extra = {}
                planner = getattr(systems.safety_filter, "planner", None)
                if planner is not None:
                    extra["plan_ms"] = [p.compute_ms for p in planner.history]
                    extra["plan_iterations"] = [p.iterations for p in planner.history]
                    extra["first_cost_history"] = planner.history[0].cost_history
                results.append(RunResult(key, predictor, seed, metrics, table, extra))
                if self.progress is not None:
                    self.progress.update(1)
            out[predictor] = results
        self.results[key] = out
        return out


def planned_runs(plan, predictor):
    """How many closed-loop runs `paper.run_all` will do (for the progress bar)."""
    per = {"ours": 1, "ref": 0 if predictor == "ground-truth" else 1}

    def n(runs):
        return runs * per["ours"] + min(runs, plan.reference_runs) * per["ref"]

    return (
        n(plan.runs) * 2
        + n(plan.nav_runs) * 2
        + (2 if plan.published_nav_run_s else 0)
        + n(plan.sweep_runs) * (len(DC_SWEEP) + len(ALPHA_SWEEP) - 2)
        + n(plan.density_runs) * (len(PAPER_DENSITY_DC) + 1)
    )


def summarize(results):
    """Across-run statistics of one setting and predictor."""
    m = [r.metrics for r in results]
    keys = (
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
    out = {k: summary_stats([x.get(k) for x in m]) for k in keys if any(k in x for x in m)}
    # A collision is the swept-path one of `metrics.json` (`collision.swept_check`: the body
    # sphere along the path between logged states touched the mesh); going through a surface
    # is one way to collide, counted apart for the report.
    out["collisions"] = int(sum(bool(x["collided"]) for x in m))
    out["passed_through"] = int(sum(bool(x.get("passed_through_surface")) for x in m))
    out["runs"] = len(m)
    out["steps"] = int(m[0]["steps"]) if m else 0
    return out
