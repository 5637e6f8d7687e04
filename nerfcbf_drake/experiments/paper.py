"""The paper's Section V experiments end to end: `run_all` runs every setting, then writes the
figures, summary.json and REPORT.md (see the package docstring for the list)."""

import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from nerfcbf_drake.baselines import scene_bounds_xy
from nerfcbf_drake.baselines.density import (
    DENSITY_BETA,
    DENSITY_TRUNCATION,
    density_at_distance,
    density_for,
    density_slice,
    mesh_density_slice,
)
from nerfcbf_drake.baselines.nerf_navigation import (
    PUBLISHED_FIRST_ITERATIONS,
    PUBLISHED_REPLAN_ITERATIONS,
)
from nerfcbf_drake.experiments.figures import (
    STRIP_PERIOD_S,
    plot_density_cbf,
    plot_density_slices,
    plot_render_strip,
    plot_sweeps,
    plot_time_series,
    render_frames,
    until_stopped,
    write_video,
)
from nerfcbf_drake.experiments.report import label, write_report
from nerfcbf_drake.experiments.runner import (
    ALPHA_SWEEP,
    DC_SWEEP,
    PAPER_DENSITY_DC,
    ExperimentRunner,
    make_plan,
    planned_runs,
    summarize,
    summary_stats,
)
from nerfcbf_drake.experiments.runtime import measure_runtime, offline_predictor
from nerfcbf_drake.registry import PREDICTORS
from nerfcbf_drake.robots.plants import BODY_RADIUS

SLICE_Z = 0.5  # meters; the paper's density-slice height (Replica's frame, which is ours).


class _SectionTimer:
    """Wall-clock seconds of each named part of the run, in the order they ran."""

    def __init__(self):
        self.seconds = {}

    def __call__(self, name, fn):
        t0 = time.perf_counter()
        value = fn()
        self.seconds[name] = time.perf_counter() - t0
        return value


def density_margin():
    """(margin_m, d_c) of the density-CBF row of ours: the density 0.10 m beyond the body
    radius, or as far as the SDF truncation allows, or at most 5 beta beyond the body: further
    out a sharp density (beta = 3 mm) is ~1e-14 /m, down in the map's free-space floor, and
    the level set means nothing."""
    margin_m = min(
        BODY_RADIUS + 0.10,
        DENSITY_TRUNCATION - 2.0 * DENSITY_BETA,
        BODY_RADIUS + 5.0 * DENSITY_BETA,
    )
    return margin_m, -density_at_distance(margin_m)


def run_settings(runner, timed):
    """Runs every closed-loop setting, in the report's order; returns the groups by name."""
    plan = runner.plan
    g = {}
    g["si"] = timed(
        "si_cbf",
        lambda: runner.run_setting("si_cbf", "single", "visual-cbf", plan.runs, d_c=0.1, alpha=0.5),
    )
    g["di"] = timed(
        "di_cbf",
        lambda: runner.run_setting(
            "di_cbf", "double", "visual-cbf", plan.runs, d_c=0.1, alpha=0.5, beta=1.0
        ),
    )
    g["nav_si"] = timed(
        "nav_si", lambda: runner.run_setting("nav_si", "single", "nerf-navigation", plan.nav_runs)
    )
    g["nav_di"] = timed(
        "nav_di", lambda: runner.run_setting("nav_di", "double", "nerf-navigation", plan.nav_runs)
    )
    if plan.published_nav_run_s:
        published = dataclasses.replace(
            plan.nav,
            first_iterations=PUBLISHED_FIRST_ITERATIONS,
            replan_iterations=PUBLISHED_REPLAN_ITERATIONS,
        )
        for dyn in ("single", "double"):
            timed(
                f"nav_published_{dyn}",
                lambda d=dyn: runner.run_setting(
                    f"nav_published_{d}",
                    d,
                    "nerf-navigation",
                    1,
                    predictors=["ground-truth"],
                    nav=published,
                    duration=plan.published_nav_run_s,
                ),
            )
    g["dc"], g["alpha"] = {}, {}
    for dc in DC_SWEEP:
        g["dc"][dc] = (
            g["si"]
            if dc == 0.1
            else timed(
                f"dc_{dc}",
                lambda dc=dc: runner.run_setting(
                    f"sweep_dc_{dc:g}", "single", "visual-cbf", plan.sweep_runs, d_c=dc, alpha=0.5
                ),
            )
        )
    for alpha in ALPHA_SWEEP:
        g["alpha"][alpha] = (
            g["si"]
            if alpha == 0.5
            else timed(
                f"alpha_{alpha}",
                lambda a=alpha: runner.run_setting(
                    f"sweep_alpha_{a:g}", "single", "visual-cbf", plan.sweep_runs, d_c=0.1, alpha=a
                ),
            )
        )
    # Density CBF: the paper's d_c values, then one from a physical margin (ours).
    g["density"] = {}
    for dc in list(PAPER_DENSITY_DC) + [density_margin()[1]]:
        g["density"][dc] = timed(
            f"density_{dc:g}",
            lambda dc=dc: runner.run_setting(
                f"density_cbf_{dc:g}", "single", "density-cbf", plan.density_runs, d_c=dc, alpha=0.5
            ),
        )
    return g


def sweep_rows(groups, name, predictor):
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


def write_time_series_figures(fig_dir, g, labels):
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


def write_render_strip_and_video(out, runner, first):
    """Fig. 3 from the first single-integrator run, and its video; returns the video path."""
    strip = render_frames(runner.scene, first.table, every_s=STRIP_PERIOD_S)
    strip, omitted = until_stopped(strip, first.table)
    plot_render_strip(
        out / "figures" / "fig3_render_strip.png",
        strip,
        f"Single integrator, visual CBF, predictor {runner.predictor}, every "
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
    if not runner.plan.video:
        return None
    return write_video(
        out / "figures" / "single_cbf_run0", render_frames(runner.scene, first.table)
    )


def density_slices(runner):
    """Fig. 7b's slices: the true density at the paper's z = 0.5 m and the robot's plane, and
    the map's density at both for a map predictor; returns [(title, xs, ys, sigma)]."""
    plan, predictor = runner.plan, runner.predictor
    lo_xy, hi_xy = scene_bounds_xy(runner.scene)
    z_robot = float(runner.start[2])
    slices = [
        (
            f"ground truth (density of the mesh distance), z = {SLICE_Z} m",
            *mesh_density_slice(runner.scene, lo_xy, hi_xy, SLICE_Z, plan.slice_resolution),
        ),
        (
            f"ground truth, z = {z_robot:.3f} m (robot plane)",
            *mesh_density_slice(runner.scene, lo_xy, hi_xy, z_robot, plan.slice_resolution),
        ),
    ]
    if predictor != "ground-truth":
        from nerfcbf_drake.sensing.camera import cbf_camera_config

        pred = offline_predictor(predictor, runner.scene, cbf_camera_config())
        dens = density_for(pred, runner.scene, z_robot, cache_dir=runner.cache_dir)
        for z in (SLICE_Z, z_robot):
            slices.append(
                (
                    f"{label(predictor)}, z = {z:.3f} m",
                    *density_slice(dens, lo_xy, hi_xy, z, plan.slice_resolution),
                )
            )
    return slices


def _nav_summary(results):
    """Plan times and the first plan's cost of the two NeRF-Navigation settings."""
    keys = ("nav_si", "nav_di")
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
            for key in keys
        },
        "nav_first_plan_ms": {
            key: {
                p: summary_stats([r.extra["plan_ms"][0] for r in rs])
                for p, rs in results[key].items()
            }
            for key in keys
        },
        "nav_first_cost": {
            key: {
                p: [rs[0].extra["first_cost_history"][0], rs[0].extra["first_cost_history"][-1]]
                for p, rs in results[key].items()
            }
            for key in keys
        },
    }


def run_all(out_dir="out/paper", quick=False, predictor=None, seed=0, show_progress=True):
    """Runs every experiment, writes figures, raw logs, summary.json and REPORT.md.

    Returns the summary dict.
    """
    from tqdm import tqdm

    if predictor is None:
        predictor = "nerf" if "nerf" in PREDICTORS else "ground-truth"
    if predictor not in PREDICTORS:
        raise ValueError(
            f"predictor '{predictor}' is not available in this checkout "
            f"(available: {list(PREDICTORS)})"
        )
    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    plan = make_plan(quick)
    wall_start = time.perf_counter()
    bar = tqdm(
        total=planned_runs(plan, predictor),
        unit="run",
        disable=not show_progress,
        dynamic_ncols=True,
    )
    runner = ExperimentRunner(out, plan, predictor, seed, bar)
    timed = _SectionTimer()
    g = run_settings(runner, timed)
    bar.set_description("runtime")
    runtime = timed("runtime", lambda: measure_runtime(runner, plan.runtime_repeats))
    bar.close()

    t0 = time.perf_counter()
    write_time_series_figures(fig_dir, g, {p: label(p) for p in runner.predictors})
    video_path = write_render_strip_and_video(out, runner, g["si"][predictor][0])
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
    slices = density_slices(runner)
    plot_density_slices(fig_dir / "fig7b_density_slice.png", slices, runner.start)
    slice_stats = [
        {
            "title": title,
            "max": float(sigma.max()),
            "p99": float(np.percentile(sigma, 99)),
            "median": float(np.median(sigma)),
        }
        for title, xs, ys, sigma in slices
    ]
    timed.seconds["figures"] = time.perf_counter() - t0

    summary = {
        "quick": quick,
        "predictor": predictor,
        "seed": seed,
        "plan": dataclasses.asdict(plan),
        "start_pose": runner.start.tolist(),
        "settings": {
            key: {p: summarize(rs) for p, rs in groups.items()}
            for key, groups in runner.results.items()
        },
        **_nav_summary(runner.results),
        "dc_sweep": dc_rows,
        "alpha_sweep": alpha_rows,
        "density_dcs": list(g["density"]),
        "density_margin_dc": margin_dc,
        "density_margin_m": margin_m,
        "density_beta": DENSITY_BETA,
        "density_truncation": DENSITY_TRUNCATION,
        "density_slices": slice_stats,
        "runtime": runtime,
        "loop_step_ms": {p: loop_step_ms(rs) for p, rs in g["si"].items()},
        "video": str(video_path.relative_to(out)) if video_path else None,
        "section_seconds": timed.seconds,
        "wall_seconds": time.perf_counter() - wall_start,
        "machine": machine(),
    }
    with open(out / "summary.json", "w") as f:
        json.dump(summary, f, indent=1, default=_json_default)
    (out / "REPORT.md").write_text(write_report(summary))
    return summary


def machine():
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


def loop_step_ms(results):
    """In-loop filter step times grouped by the number of predicted images of the step."""
    ms = np.concatenate([r.table["compute_ms"] for r in results])
    candidates = np.concatenate([r.table["candidates"] for r in results]).astype(int)
    out = {}
    for c in np.unique(candidates):
        sel = ms[candidates == c]
        out[str(int(c))] = {
            "median": float(np.median(sel)),
            "p95": float(np.percentile(sel, 95)),
            "n": int(len(sel)),
        }
    return out


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value)}")
