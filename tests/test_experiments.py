"""The paper-experiments runner: pieces in isolation, and `--quick` end to end."""

import json
import re

import numpy as np
import pytest

from nerfcbf_drake.experiments import figures, report, runner


def synthetic_table(intervention, depth, t=None):
    n = len(intervention)
    t = np.arange(n) * 0.1 if t is None else t
    intervention = np.asarray(intervention, float)
    return {
        "t": t,
        "intervention": intervention,
        "intervened": (intervention > 0) * 1.0,
        "true_min_depth": np.asarray(depth, float),
        "true_clearance": np.asarray(depth, float) - 0.05,
        "h": 0.1 - np.asarray(depth),
        "compute_ms": np.full(n, 2.0),
    }


def test_run_metrics_finds_the_first_intervention_and_the_sharpest_rise():
    table = synthetic_table([0, 0, 0, 0.2, 0.8, 1.0], [2.0, 1.5, 0.9, 0.3, 0.2, 0.15])
    m = runner.run_metrics(table, "single")
    assert m["first_intervention_t"] == pytest.approx(0.3)
    assert m["first_intervention_true_depth"] == pytest.approx(0.3)
    assert m["first_intervention_h"] == pytest.approx(-0.2)
    assert m["max_intervention_jump"] == pytest.approx(0.6)
    assert m["max_intervention_beyond_1m"] == 0.0
    never = runner.run_metrics(synthetic_table([0, 0], [2.0, 1.0]), "single")
    assert np.isnan(never["first_intervention_true_depth"])


def test_segments_crossing_a_wall_are_found(box_room):
    from nerfcbf_drake.scenes.scene import load_scene

    scene = load_scene(box_room)  # Box (-3, -2, 0) to (3, 2, 2.5).
    p0 = np.array([[2.95, 0.0, 1.0], [2.0, 0.0, 1.0], [2.9, 1.9, 1.0]])
    p1 = np.array([[3.05, 0.0, 1.0], [2.99, 0.0, 1.0], [2.9, 2.1, 1.0]])
    crossed = runner.segments_cross_mesh(scene.vertices, scene.triangles, p0, p1)
    np.testing.assert_array_equal(crossed, [True, False, True])


def test_summary_stats_and_format():
    s = runner.summary_stats([1.0, 2.0, np.nan, 3.0])
    assert (s["mean"], s["min"], s["max"], s["n"]) == (2.0, 1.0, 3.0, 3)
    assert report.fmt(s, 1) == "2.0 [1.0, 3.0]"
    assert report.fmt(runner.summary_stats([0.5]), 2) == "0.50"
    assert report.fmt(runner.summary_stats([]), 2) == "n/a"


def test_cbf_bar_centre_is_h_zero_and_colour_says_intervening():
    image = np.zeros((100, 50, 3), np.uint8)
    passing = figures.draw_cbf_bar(image, 0.0, False, width=10)
    assert passing.shape == (100, 60, 3)
    column = passing[:, 55]
    blue = np.flatnonzero(np.all(column == (40, 90, 220), axis=1))
    # Filled from the bottom (inside the 1-pixel frame) up to the centre line h = 0.
    assert blue.min() in (50, 51) and blue.max() == 98 and len(blue) >= 47
    assert np.all(column[50] == 0)  # The centre line.
    red = figures.draw_cbf_bar(image, figures.BAR_RANGE, True, width=10)[:, 55]
    assert np.sum(np.all(red == (220, 40, 40), axis=1)) >= 95  # Full, and red.
    low = figures.draw_cbf_bar(image, -figures.BAR_RANGE, False, width=10)[:, 55]
    assert np.sum(np.all(low == (40, 90, 220), axis=1)) == 0  # Empty at the bottom of range.


def test_runs_are_reproducible_and_seeds_differ(tmp_path):
    plan = runner.make_plan(quick=True)
    plan.duration = 1.0
    runs = runner.ExperimentRunner(tmp_path, plan, "ground-truth", seed=3)
    a = runs.run_setting("a", "single", "visual-cbf", 2)["ground-truth"]
    b = runs.run_setting("b", "single", "visual-cbf", 2)["ground-truth"]
    for ra, rb in zip(a, b):
        for column in ("x", "y", "yaw", "command_v_forward", "h"):
            np.testing.assert_array_equal(ra.table[column], rb.table[column])
    assert a[0].seed == 3 and a[1].seed == 4
    assert not np.array_equal(a[0].table["x"], a[1].table["x"])  # Different start jitter.
    assert (tmp_path / "raw" / "a" / "ground-truth" / "run1" / "log.csv").is_file()


def test_the_paper_experiments_use_the_paper_search(tmp_path):
    runs = runner.ExperimentRunner(tmp_path, runner.make_plan(quick=True), "ground-truth")
    assert runs.config("single", "visual-cbf", "ground-truth", 0, d_c=0.5).cbf.search == "paper"
    assert runs.config("single", "visual-cbf", "ground-truth", 0).cbf.d_c == 0.1


@pytest.mark.slow
@pytest.mark.parametrize("dynamics", ["single", "double"])
def test_nerf_navigation_runs_repeat_exactly(tmp_path, dynamics):
    """The baseline is a function of its seed: the same short NeRF-Navigation episode twice
    (ground-truth density, the --quick plan) gives the same commands bit for bit, whether the
    density grid is built (cold cache) or loaded (warm), and whatever torch's thread count."""
    import torch

    plan = runner.make_plan(quick=True)
    plan.duration = 2.5  # From 2.5 m at the wall: the planner feels it within the horizon.
    runs = runner.ExperimentRunner(tmp_path, plan, "ground-truth", seed=1)
    runs.cache_dir = str(tmp_path / "density")  # Cold: the first run builds the grid.
    threads = torch.get_num_threads()
    try:
        a = runs.run_setting("a", dynamics, "nerf-navigation", 1)["ground-truth"][0]
        torch.set_num_threads(1 if threads > 1 else 2)
        b = runs.run_setting("b", dynamics, "nerf-navigation", 1)["ground-truth"][0]
    finally:
        torch.set_num_threads(threads)
    assert any((tmp_path / "density").iterdir())  # The second run loaded the cached grid.
    columns = [c for c in a.table if c.startswith("command_")]
    assert len(columns) == 3
    for column in columns + ["x", "y", "yaw"]:
        np.testing.assert_array_equal(a.table[column], b.table[column], err_msg=column)
    np.testing.assert_array_equal(a.extra["plan_iterations"], b.extra["plan_iterations"])
    # It did plan around something: the planner moved the command off the nominal.
    assert np.max(a.table["intervention"]) > 0.05


SECTIONS = [
    "## 1. Single integrator",
    "## 2. Double integrator",
    "## 3. NeRF-Navigation",
    "## 4. Runtime",
    "## 5. Parameter sweeps",
    "## 6. Ablation: density CBF",
    "## Issue checklist",
]
FIGURES = [
    "fig3_render_strip.png",
    "fig4a_single_cbf.png",
    "fig4b_single_nerf_nav.png",
    "fig5a_double_cbf.png",
    "fig5b_double_nerf_nav.png",
    "fig6_sweeps.png",
    "fig7a_density_cbf.png",
    "fig7b_density_slice.png",
]


@pytest.mark.slow
def test_quick_end_to_end(tmp_path):
    from diagrams.paper_experiments import main

    out = tmp_path / "paper"
    assert main(["--quick", "--out", str(out), "--predictor", "ground-truth", "--no-progress"]) == 0
    report = (out / "REPORT.md").read_text()
    for figure in FIGURES:
        path = out / "figures" / figure
        assert path.is_file() and path.stat().st_size > 10_000, figure
        assert f"figures/{figure}" in report
    summary = json.loads((out / "summary.json").read_text())
    video = out / summary["video"]
    assert video.is_file() and video.stat().st_size > 10_000
    # Each section is there and carries measured numbers in a table.
    positions = [report.index(s) for s in SECTIONS]
    assert positions == sorted(positions)
    for start, end in zip(positions, positions[1:] + [len(report)]):
        body = report[start:end]
        rows = [
            line
            for line in body.splitlines()
            if line.startswith("| ")
            and not line.startswith("| predictor")
            and re.search(r"\d\.\d", line)
        ]
        assert rows or "[x]" in body or "[ ]" in body, report[start : start + 80]
    # The numbers come from the runs: the report's SI row matches the raw metrics.
    metrics = json.loads(
        (out / "raw" / "si_cbf" / "ground-truth" / "run0" / "metrics.json").read_text()
    )
    assert (
        f"| ground-truth | {0 if metrics['collided'] else 1}/1 | 0/1 | "
        f"{metrics['min_true_depth_m']:.3f} |" in report
    )
    for key in (
        "si_cbf",
        "di_cbf",
        "nav_si",
        "nav_di",
        "sweep_dc_0.5",
        "sweep_alpha_0.25",
        "density_cbf_-30",
    ):
        assert summary["settings"][key]["ground-truth"]["runs"] == 1
    runtime = summary["runtime"]["ground-truth"]
    assert runtime["batch_10_candidates"] == 11 and runtime["nominal_safe_candidates"] == 1


def test_report_is_its_sections_in_order():
    """REPORT.md is a function of summary.json alone (here the committed full run's): one
    function per section, each opening with its own heading, joined in the report's order."""
    from pathlib import Path

    docs = Path(__file__).resolve().parents[1] / "docs" / "paper_results"
    summary = json.loads((docs / "summary.json").read_text())
    text = report.write_report(summary)
    parts = [report.REPORT_SECTIONS[0](summary)]
    for section, heading in zip(report.REPORT_SECTIONS[1:-1], SECTIONS, strict=True):
        lines = section(summary)
        assert lines[0].startswith(heading), section.__name__
        parts.append(lines)
    parts.append(report.REPORT_SECTIONS[-1](summary))
    assert text == "\n".join(line for lines in parts for line in lines)
    assert text.startswith("# NeRF-CBF paper experiments")
    # The summary's numbers reach the report: the SI reference row's min true depth.
    g = summary["settings"]["si_cbf"]["ground-truth"]
    assert f"| ground-truth | {g['runs'] - g['collisions']}/{g['runs']} |" in text
    assert report.fmt(g["min_true_depth_m"]) in text
