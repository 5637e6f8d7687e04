"""The paper's Section V experiments end to end: `run_all` runs the paper suite on the
campaign engine, then writes the figures, summary.json and REPORT.md from its results (see the
package docstring for the list)."""

import dataclasses
import json
import os
import platform
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, TypeVar

import numpy as np

from nerfcbf_drake.baselines import scene_bounds_xy
from nerfcbf_drake.baselines.density import (
    DENSITY_BETA,
    DENSITY_TRUNCATION,
    density_for,
    density_slice,
    mesh_density_slice,
)
from nerfcbf_drake.campaign.generator import PAPER_RUNS_JITTER_DEG, PAPER_RUNS_JITTER_M
from nerfcbf_drake.campaign.report import write_markdown
from nerfcbf_drake.errors import UserError, one_line
from nerfcbf_drake.experiments.figures import (
    STRIP_PERIOD_S,
    Slice,
    plot_density_cbf,
    plot_density_slices,
    plot_render_strip,
    plot_sweeps,
    plot_time_series,
    render_frames,
    until_stopped,
    write_video,
)
from nerfcbf_drake.experiments.plan import (
    ALPHA_SWEEP,
    DC_SWEEP,
    FAMILY,
    PAPER_DENSITY_DC,
    PaperSetup,
    density_margin,
    density_part,
    make_plan,
    make_setup,
    paper_suite,
    sweep_part,
)
from nerfcbf_drake.experiments.report import label, write_report
from nerfcbf_drake.experiments.runs import RunResult, read_part_runs, summarize, summary_stats
from nerfcbf_drake.experiments.runtime import measure_runtime, offline_predictor
from nerfcbf_drake.outputs import PathLike
from nerfcbf_drake.registry import PREDICTORS

_T = TypeVar("_T")
SLICE_Z = 0.5  # meters; the paper's density-slice height (Replica's frame, which is ours).
SUITE_DIR = "suite"  # OUT/suite/: the campaign suite that ran every closed-loop setting.


def command_line(
    quick: bool, predictor: str, seed: int, out_dir: PathLike, workers: int = 0
) -> str:
    """The command that makes this run (for the suite's reports)."""
    return (
        f"python -m diagrams.paper_experiments{' --quick' if quick else ''} "
        f"--predictor {predictor} --seed {seed} --out {out_dir}"
        + (f" --workers {workers}" if workers else "")
    )


def run_paper_suite(
    setup: PaperSetup,
    suite_dir: PathLike,
    workers: int = 0,
    show_progress: bool = True,
    command: str = "",
) -> Dict[str, Dict[str, List[RunResult]]]:
    """Runs (or resumes) the paper suite into `suite_dir` with the campaign engine (in this
    process with `workers` 0, else on a local Ray of that many workers) and reads its runs
    back: {part name: {predictor: [RunResult]}}.

    Raises:
        UserError: `suite_dir` holds a run of other settings.
    """
    from nerfcbf_drake.campaign.runner import check_settings
    from nerfcbf_drake.campaign.suite import part_configs, run_suite
    from nerfcbf_drake.evaluation.collision import scene_distance

    suite = paper_suite(setup.plan, setup.predictor, setup.seed)
    # Relative paths stay relative (the reports' rerun commands read well): a local Ray's
    # workers run in the driver's working directory.
    suite_dir = Path(suite_dir)
    for _, config in part_configs(suite, suite_dir, workers=workers):
        Path(config.out).mkdir(parents=True, exist_ok=True)
        try:
            check_settings(config, config.out)
        except ValueError as e:
            raise UserError(f"an earlier paper run in {suite_dir}: {one_line(e)}") from None
    run_suite(
        suite,
        suite_dir,
        workers=workers,
        progress=show_progress,
        command=command,
        log=print if show_progress else (lambda *args, **kwargs: None),
        background_maps=False,
    )
    mesh = scene_distance(setup.scene)
    return {
        part.name: read_part_runs(suite_dir / part.name, mesh, setup.predictors)
        for part in suite.parts
    }


def part_seconds(suite_dir: PathLike, parts: Iterable[str]) -> Dict[str, float]:
    """Wall seconds of each part: the sum of its episodes' (as the campaign rows record them;
    on Ray, episodes overlap)."""
    from nerfcbf_drake.campaign.results import read_results

    return {
        name: float(
            sum(r["wall_seconds"] or 0.0 for r in read_results(Path(suite_dir) / name).to_pylist())
        )
        for name in parts
    }


def setting_groups(results: Dict[str, Dict[str, List[RunResult]]]) -> Dict[str, Any]:
    """The runs by the report's settings: si, di, nav_si, nav_di, the sweeps by value and the
    density CBF by d_c."""
    return {
        "si": results["si-cbf"],
        "di": results["di-cbf"],
        "nav_si": results["nav-si"],
        "nav_di": results["nav-di"],
        "dc": {dc: results[sweep_part("dc", dc)] for dc in DC_SWEEP},
        "alpha": {a: results[sweep_part("alpha", a)] for a in ALPHA_SWEEP},
        "density": {
            dc: results[density_part(dc)] for dc in list(PAPER_DENSITY_DC) + [density_margin()[1]]
        },
    }


def sweep_rows(
    groups: Mapping[float, Mapping[str, Sequence[RunResult]]], name: str, predictor: str
) -> List[Dict[str, Any]]:
    """One summary row per swept value (with the ground-truth reference for a map row)."""
    rows = []
    for value, g in groups.items():
        s = summarize(g[predictor])
        rows.append(
            {
                "value": value,
                "name": name,
                **{
                    k: s[k]
                    for k in (
                        "mean_intervention",
                        "max_intervention",
                        "min_true_depth_m",
                        "min_true_clearance_m",
                        "max_intervention_jump",
                    )
                },
                "collisions": s["collisions"],
                "runs": s["runs"],
                "reference": summarize(g["ground-truth"])
                if "ground-truth" in g and predictor != "ground-truth"
                else None,
            }
        )
    return rows


def write_time_series_figures(fig_dir: Path, g: Dict[str, Any], labels: Dict[str, str]) -> None:
    """Fig. 4a, 5a (the visual CBF) and 4b, 5b (NeRF-Navigation beside the CBF's mean)."""
    plot_time_series(
        fig_dir / "fig4a_single_cbf.png",
        "Visual CBF, single integrator (d_c = 0.1 m, α = 0.5), 1 m/s at the wall",
        g["si"],
        ["h", "intervention", "true_min_depth"],
        hlines={"true_min_depth": [(0.1, "d_c = 0.1 m")], "h": [(0.0, "h = 0")]},
        predictor_labels=labels,
    )
    plot_time_series(
        fig_dir / "fig5a_double_cbf.png",
        "Visual CBF, double integrator (d_c = 0.1 m, α = 0.5, β = 1 s), 1 m/s²",
        g["di"],
        ["h", "intervention", "speed", "true_min_depth"],
        hlines={"true_min_depth": [(0.1, "d_c = 0.1 m")], "h": [(0.0, "h = 0")]},
        predictor_labels=labels,
        command_unit="m/s²",
    )
    nav_h = ("Visual CBF value of the current image (not used by NeRF-Navigation)", "h (m)")
    plot_time_series(
        fig_dir / "fig4b_single_nerf_nav.png",
        "NeRF-Navigation, single integrator, 1 m/s at the wall",
        g["nav_si"],
        ["h", "intervention", "true_min_depth"],
        reference=("visual CBF (ours, mean)", g["si"]),
        hlines={"true_min_depth": [(0.0, "contact")]},
        predictor_labels=labels,
        h_label=nav_h,
    )
    plot_time_series(
        fig_dir / "fig5b_double_nerf_nav.png",
        "NeRF-Navigation, double integrator, 1 m/s² at the wall",
        g["nav_di"],
        ["h", "intervention", "speed", "true_min_depth"],
        reference=("visual CBF (ours, mean)", g["di"]),
        hlines={"true_min_depth": [(0.0, "contact")]},
        predictor_labels=labels,
        h_label=nav_h,
        command_unit="m/s²",
    )


def write_render_strip_and_video(out: Path, setup: PaperSetup, first: RunResult) -> Optional[Path]:
    """Fig. 3 from the first single-integrator run, and its video; returns the video path."""
    strip = render_frames(setup.scene, first.table, every_s=STRIP_PERIOD_S)
    strip, omitted = until_stopped(strip, first.table)
    plot_render_strip(
        out / "figures" / "fig3_render_strip.png",
        strip,
        f"Single integrator, visual CBF, predictor {setup.predictor}, every "
        f"{STRIP_PERIOD_S} s (ground-truth renders at the logged poses)"
        + (
            f"; from t = {omitted:.1f} s on the robot stands still and the frames repeat"
            if omitted is not None
            else ""
        )
        + "\n"
        "depth (grey: black = near, white >= 3 m) | RGB; bar = h over [-2.5, 2.5] "
        "m, centre line h = 0; blue: filter passes the command, red: intervenes",
    )
    if not setup.plan.video:
        return None
    return write_video(out / "figures" / "single_cbf_run0", render_frames(setup.scene, first.table))


def density_slices(setup: PaperSetup) -> List[Slice]:
    """Fig. 7b's slices: the true density at the paper's z = 0.5 m and the robot's plane, and
    the map's density at both for a map predictor; returns [(title, xs, ys, sigma)]."""
    plan, predictor = setup.plan, setup.predictor
    lo_xy, hi_xy = scene_bounds_xy(setup.scene)
    z_robot = float(setup.start[2])
    slices: List[Slice] = [
        (
            f"ground truth (density of the mesh distance), z = {SLICE_Z} m",
            *mesh_density_slice(setup.scene, lo_xy, hi_xy, SLICE_Z, plan.slice_resolution),
        ),
        (
            f"ground truth, z = {z_robot:.3f} m (robot plane)",
            *mesh_density_slice(setup.scene, lo_xy, hi_xy, z_robot, plan.slice_resolution),
        ),
    ]
    if predictor != "ground-truth":
        from nerfcbf_drake.sensing.camera import cbf_camera_config

        pred = offline_predictor(predictor, setup.scene, cbf_camera_config())
        dens = density_for(pred, setup.scene, z_robot, cache_dir=setup.cache_dir)
        for z in (SLICE_Z, z_robot):
            slices.append(
                (
                    f"{label(predictor)}, z = {z:.3f} m",
                    *density_slice(dens, lo_xy, hi_xy, z, plan.slice_resolution),
                )
            )
    return slices


NAV_PARTS = ("nav-si", "nav-di")


def _nav_summary(results: Dict[str, Dict[str, List[RunResult]]]) -> Dict[str, Any]:
    """Plan times and the first plan's cost of the two NeRF-Navigation settings."""
    return {
        "nav_plan_ms": {
            key: {
                p: summary_stats(
                    np.concatenate([r.extra["plan_ms"][1:] for r in rs])
                    if rs[0].extra["plan_ms"][1:]
                    else []
                )
                for p, rs in results[key].items()
            }
            for key in NAV_PARTS
        },
        "nav_first_plan_ms": {
            key: {
                p: summary_stats([r.extra["plan_ms"][0] for r in rs])
                for p, rs in results[key].items()
            }
            for key in NAV_PARTS
        },
        "nav_first_cost": {
            key: {p: list(rs[0].extra["first_plan_cost"]) for p, rs in results[key].items()}
            for key in NAV_PARTS
        },
    }


class _SectionTimer:
    """Wall-clock seconds of each named part of the run, in the order they ran."""

    def __init__(self, seconds: Dict[str, float]) -> None:
        self.seconds = seconds

    def __call__(self, name: str, fn: Callable[[], _T]) -> _T:
        t0 = time.perf_counter()
        value = fn()
        self.seconds[name] = time.perf_counter() - t0
        return value


def run_all(
    out_dir: PathLike = "out/paper",
    quick: bool = False,
    predictor: Optional[str] = None,
    seed: int = 0,
    show_progress: bool = True,
    workers: int = 0,
) -> Dict[str, Any]:
    """Runs every experiment (the paper suite into OUT/suite/, resuming what a run of the
    same settings there finished), writes figures, summary.json and REPORT.md.

    Returns the summary dict.
    """
    if predictor is None:
        predictor = "nerf" if "nerf" in PREDICTORS else "ground-truth"
    if predictor not in PREDICTORS:
        raise ValueError(
            f"predictor '{predictor}' is not available in this checkout "
            f"(available: {list(PREDICTORS)})"
        )
    out = Path(out_dir)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    plan = make_plan(quick)
    wall_start = time.perf_counter()
    setup = make_setup(plan, predictor, seed)
    results = run_paper_suite(
        setup,
        out / SUITE_DIR,
        workers=workers,
        show_progress=show_progress,
        command=command_line(quick, predictor, seed, out, workers),
    )
    timed = _SectionTimer(part_seconds(out / SUITE_DIR, results))
    g = setting_groups(results)
    runtime = timed("runtime", lambda: measure_runtime(setup, plan.runtime_repeats))
    figures = timed("figures", lambda: write_figures(out, setup, g))
    summary = {
        "quick": quick,
        "predictor": predictor,
        "seed": seed,
        "plan": dataclasses.asdict(plan),
        "family": FAMILY,
        "start_jitter_m": PAPER_RUNS_JITTER_M,
        "start_jitter_deg": PAPER_RUNS_JITTER_DEG,
        "start_pose": setup.start.tolist(),
        "suite": f"{SUITE_DIR}/REPORT.md",
        "settings": {
            key: {p: summarize(rs) for p, rs in groups.items()} for key, groups in results.items()
        },
        **_nav_summary(results),
        "dc_sweep": figures.dc_rows,
        "alpha_sweep": figures.alpha_rows,
        "density_dcs": list(g["density"]),
        "density_margin_dc": figures.margin_dc,
        "density_margin_m": figures.margin_m,
        "density_beta": DENSITY_BETA,
        "density_truncation": DENSITY_TRUNCATION,
        "density_slices": figures.slice_stats,
        "runtime": runtime,
        "loop_step_ms": {p: loop_step_ms(rs) for p, rs in g["si"].items()},
        "video": str(figures.video.relative_to(out)) if figures.video else None,
        "section_seconds": timed.seconds,
        "wall_seconds": time.perf_counter() - wall_start,
        "machine": machine(),
    }
    with open(out / "summary.json", "w") as f:
        json.dump(summary, f, indent=1, default=_json_default)
    write_markdown(out / "REPORT.md", write_report(summary))
    return summary


@dataclass
class PaperFigures:
    """What `write_figures` measured on the way, for summary.json."""

    video: Optional[Path]  # The run's video (None without `plan.video`).
    dc_rows: List[Dict[str, Any]]  # `sweep_rows` of the d_c sweep.
    alpha_rows: List[Dict[str, Any]]  # and of the alpha sweep.
    margin_m: float  # The density CBF's own d_c: the density at this distance (m),
    margin_dc: float  # which is this d_c (`plan.density_margin`).
    slice_stats: List[Dict[str, Any]]  # Per density slice: its title, max, p99, median.


def write_figures(out: Path, setup: PaperSetup, g: Dict[str, Any]) -> PaperFigures:
    """Every figure into OUT/figures/ (and the video) from the runs by setting
    (`setting_groups`)."""
    predictor = setup.predictor
    fig_dir = out / "figures"
    write_time_series_figures(fig_dir, g, {p: label(p) for p in setup.predictors})
    video_path = write_render_strip_and_video(out, setup, g["si"][predictor][0])
    dc_rows = sweep_rows(g["dc"], "d_c", predictor)
    alpha_rows = sweep_rows(g["alpha"], "alpha", predictor)
    plot_sweeps(fig_dir / "fig6_sweeps.png", dc_rows, alpha_rows)
    margin_m, margin_dc = density_margin()
    dc_labels = {
        dc: (
            f"d_c = {dc:g} (paper)"
            if dc in PAPER_DENSITY_DC
            else f"d_c = {dc:.2e} (σ at {margin_m * 100:.0f} cm, ours)"
        )
        for dc in g["density"]
    }
    plot_density_cbf(fig_dir / "fig7a_density_cbf.png", g["density"], predictor, dc_labels)
    slices = density_slices(setup)
    plot_density_slices(fig_dir / "fig7b_density_slice.png", slices, setup.start)
    slice_stats = [
        {
            "title": title,
            "max": float(sigma.max()),
            "p99": float(np.percentile(sigma, 99)),
            "median": float(np.median(sigma)),
        }
        for title, xs, ys, sigma in slices
    ]
    return PaperFigures(video_path, dc_rows, alpha_rows, margin_m, margin_dc, slice_stats)


def machine() -> Dict[str, Any]:
    """What the numbers were measured on. The torch CPU kernel set is part of it: the same
    seed gives bit-identical runs on one machine, but NeRF-Navigation's outcome flips on
    last-bit rounding differences between kernel sets (docs/experiments.md, reproducibility)."""
    import torch

    return {
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }


def loop_step_ms(results: Sequence[RunResult]) -> Dict[str, Dict[str, float]]:
    """In-loop filter step times grouped by the number of predicted images of the step."""
    ms = np.concatenate([r.table["compute_ms"] for r in results])
    candidates = np.concatenate([r.table["candidates"] for r in results]).astype(int)
    out: Dict[str, Dict[str, float]] = {}
    for c in np.unique(candidates):
        sel = ms[candidates == c]
        out[str(int(c))] = {
            "median": float(np.median(sel)),
            "p95": float(np.percentile(sel, 95)),
            "n": int(len(sel)),
        }
    return out


def _json_default(value: object) -> object:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value)}")
