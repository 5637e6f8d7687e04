"""The paper experiments on the campaign engine: the pieces in isolation, seeded runs as
campaign episodes read back from their logs, `--quick` end to end, the report and the row
diff of two reports."""

import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pytest

from nerfcbf_drake.evaluation.metrics import LOG_TIMING_COLUMNS
from nerfcbf_drake.experiments import figures, plan, report, runs

ROOT = Path(__file__).resolve().parents[1]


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
    m = runs.run_metrics(table, "single")
    assert m["first_intervention_t"] == pytest.approx(0.3)
    assert m["first_intervention_true_depth"] == pytest.approx(0.3)
    assert m["first_intervention_h"] == pytest.approx(-0.2)
    assert m["max_intervention_jump"] == pytest.approx(0.6)
    assert m["max_intervention_beyond_1m"] == 0.0
    never = runs.run_metrics(synthetic_table([0, 0], [2.0, 1.0]), "single")
    assert np.isnan(never["first_intervention_true_depth"])


def test_summary_stats_and_format():
    s = runs.summary_stats([1.0, 2.0, np.nan, None, 3.0])
    assert (s["mean"], s["min"], s["max"], s["n"]) == (2.0, 1.0, 3.0, 3)
    assert report.fmt(s, 1) == "2.0 [1.0, 3.0]"
    assert report.fmt(runs.summary_stats([0.5]), 2) == "0.50"
    assert report.fmt(runs.summary_stats([]), 2) == "n/a"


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


def _run_parts(out, the_plan, names, predictor="ground-truth", seed=0, workers=0):
    """Runs the paper suite's parts `names` into `out` (in this process with `workers` 0);
    their runs read back."""
    from nerfcbf_drake.campaign.suite import SuiteConfig, run_suite
    from nerfcbf_drake.evaluation.collision import scene_distance
    from nerfcbf_drake.scenes.scene import load_scene

    suite = plan.paper_suite(the_plan, predictor, seed)
    suite = SuiteConfig(parts=[p for p in suite.parts if p.name in names])
    run_suite(suite, out, workers=workers, progress=False, log=lambda *a: None)
    mesh = scene_distance(load_scene(None))
    return {name: runs.read_part_runs(Path(out) / name, mesh) for name in names}


@pytest.mark.slow
def test_paper_runs_are_seeded_campaign_episodes_read_back_from_their_logs(tmp_path):
    from nerfcbf_drake.campaign.generator import paper_run_start
    from nerfcbf_drake.campaign.results import read_results
    from nerfcbf_drake.scenes.scene import load_scene

    the_plan = plan.make_plan(quick=True)
    the_plan.duration, the_plan.runs = 1.0, 2
    a = _run_parts(tmp_path / "a", the_plan, ["si-cbf"], seed=3)["si-cbf"]["ground-truth"]
    b = _run_parts(tmp_path / "b", the_plan, ["si-cbf"], seed=3)["si-cbf"]["ground-truth"]
    for ra, rb in zip(a, b, strict=True):
        for column in ("x", "y", "yaw", "command_v_forward", "h"):
            np.testing.assert_array_equal(ra.table[column], rb.table[column])
    assert [r.seed for r in a] == [3, 4]
    assert not np.array_equal(a[0].table["x"], a[1].table["x"])  # Different start jitter.
    scene = load_scene(None)
    for r in a:  # Each run starts where its seed puts it (the paper experiments' protocol).
        np.testing.assert_allclose(
            [r.table[k][0] for k in ("x", "y", "yaw")],
            np.asarray(paper_run_start(scene, r.seed))[[0, 1, 3]],
            atol=1e-9,
        )
    # The numbers are the campaign rows' and the logs': both are there, and they agree.
    rows = read_results(tmp_path / "a" / "si-cbf").to_pylist()
    assert [row["seed"] for row in rows] == [3, 4]
    for row, r in zip(rows, a, strict=True):
        assert r.metrics["min_true_depth_m"] == row["min_true_depth_m"]
        assert r.metrics["steps"] == len(r.table["t"]) == 10
        np.testing.assert_allclose(r.metrics["min_true_depth_m"], r.table["true_min_depth"].min())
        episode = tmp_path / "a" / "si-cbf" / "episodes" / f"{row['episode_id']:06d}"
        assert (episode / "log.csv").is_file() and (episode / "metrics.json").is_file()


@pytest.mark.slow
def test_paper_runs_on_ray_are_the_runs_in_process(tmp_path, monkeypatch):
    """`--workers 1`: the same runs on a local Ray worker, their logs written where the
    driver reads them (a relative --out: the workers run in the driver's directory)."""
    monkeypatch.chdir(tmp_path)
    the_plan = plan.make_plan(quick=True)
    the_plan.duration = 1.0
    here = _run_parts("here", the_plan, ["di-cbf"], seed=2)["di-cbf"]["ground-truth"]
    ray = _run_parts("ray", the_plan, ["di-cbf"], seed=2, workers=1)["di-cbf"]["ground-truth"]
    assert (tmp_path / "ray" / "di-cbf" / "episodes" / "000000" / "log.csv").is_file()
    for column in here[0].table:
        if column not in LOG_TIMING_COLUMNS:
            np.testing.assert_array_equal(here[0].table[column], ray[0].table[column], column)


def test_the_paper_experiments_use_the_paper_search():
    """Every part of the paper suite searches as the paper did (the default search is the
    boundary one), the sweeps included, and keeps its own d_c."""
    suite = plan.paper_suite(plan.make_plan(quick=True), "ground-truth", seed=0)
    assert {p.run.cbf.search for p in suite.parts} == {"paper"}
    by_name = {p.name: p for p in suite.parts}
    assert by_name["si-cbf"].run.cbf.d_c == 0.1 and by_name["sweep-dc-0.5"].run.cbf.d_c == 0.5


@pytest.mark.slow
@pytest.mark.parametrize("dynamics", ["single", "double"])
def test_nerf_navigation_runs_repeat_exactly(tmp_path, monkeypatch, dynamics):
    """The baseline is a function of its seed: the same short NeRF-Navigation episode twice
    (ground-truth density, the --quick plan) gives the same commands bit for bit, whether the
    density grid is built (cold cache) or loaded (warm), and whatever torch's thread count."""
    import torch

    from nerfcbf_drake.cache import CACHE_ENV

    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))  # Cold: the first run builds it.
    the_plan = plan.make_plan(quick=True)
    the_plan.duration = 2.5  # From 2.5 m at the wall: the planner feels it within the horizon.
    part = f"nav-{dynamics[0]}i"
    threads = torch.get_num_threads()
    try:
        a = _run_parts(tmp_path / "a", the_plan, [part], seed=1)[part]["ground-truth"][0]
        torch.set_num_threads(1 if threads > 1 else 2)
        b = _run_parts(tmp_path / "b", the_plan, [part], seed=1)[part]["ground-truth"][0]
    finally:
        torch.set_num_threads(threads)
    assert any((tmp_path / "cache" / "density").iterdir())  # The second run loaded the grid.
    columns = [c for c in a.table if c.startswith("command_")]
    assert len(columns) == 3
    for column in columns + ["x", "y", "yaw"]:
        np.testing.assert_array_equal(a.table[column], b.table[column], err_msg=column)
    # The planner's own record (metrics.json "controller"): a plan per step, the first with
    # the first-plan iterations, and its cost fell.
    assert a.extra["plan_iterations"] == b.extra["plan_iterations"]
    assert a.extra["plan_iterations"] == [the_plan.nav.first_iterations] + [
        the_plan.nav.replan_iterations
    ] * (len(a.table["t"]) - 1)
    np.testing.assert_array_equal(a.table["candidates"], a.extra["plan_iterations"])
    cost0, cost1 = a.extra["first_plan_cost"]
    assert cost1 < cost0
    # It did plan around something: the planner moved the command off the nominal.
    assert np.max(a.table["intervention"]) > 0.05


SECTIONS = [
    "## 1. Single integrator",
    "## 2. Double integrator",
    "## 3. NeRF-Navigation",
    "## 4. Runtime",
    "## 5. Parameter sweeps",
    "## 6. Ablation: density CBF",
    "## Reproduction checklist",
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
    # The numbers come from the runs: the report's SI row is the campaign row of its one run,
    # whose log and metrics.json the campaign kept.
    from nerfcbf_drake.campaign.results import read_results

    (row,) = read_results(out / "suite" / "si-cbf").to_pylist()
    assert (out / "suite" / "si-cbf" / "episodes" / "000000" / "log.csv").is_file()
    metrics = json.loads(
        (out / "suite" / "si-cbf" / "episodes" / "000000" / "metrics.json").read_text()
    )
    assert metrics["min_true_depth_m"] == row["min_true_depth_m"]
    assert (
        f"| ground-truth | {0 if row['collided'] else 1}/1 | 0/1 | "
        f"{row['min_true_depth_m']:.3f} |" in report
    )
    parts = [p.name for p in plan.paper_suite(plan.make_plan(True), "ground-truth", 0).parts]
    assert list(summary["settings"]) == parts
    for key in parts:
        assert summary["settings"][key]["ground-truth"]["runs"] == 1
    # The suite's own report: one row per part, each linking its campaign report.
    suite_report = (out / summary["suite"]).read_text()
    for key in parts:
        assert f"| {key} |" in suite_report and f"({key}/REPORT.md)" in suite_report
    runtime = summary["runtime"]["ground-truth"]
    assert runtime["batch_10_candidates"] == 11 and runtime["nominal_safe_candidates"] == 1


def test_report_is_its_sections_in_order():
    """REPORT.md is a function of summary.json alone (here the committed run's, which it
    reproduces): one function per section, each opening with its own heading, joined in the
    report's order."""
    docs = ROOT / "docs" / "paper_results"
    summary = json.loads((docs / "summary.json").read_text())
    text = report.write_report(summary)
    assert text == (docs / "REPORT.md").read_text()
    parts = [report.REPORT_SECTIONS[0](summary)]
    for section, heading in zip(report.REPORT_SECTIONS[1:-1], SECTIONS, strict=True):
        lines = section(summary)
        assert lines[0].startswith(heading), section.__name__
        parts.append(lines)
    parts.append(report.REPORT_SECTIONS[-1](summary))
    assert text == "\n".join(line for lines in parts for line in lines)
    assert text.startswith("# NeRF-CBF paper experiments")
    # The summary's numbers reach the report: the SI reference row's min true depth.
    g = summary["settings"]["si-cbf"]["ground-truth"]
    assert f"| ground-truth | {g['runs'] - g['collisions']}/{g['runs']} |" in text
    assert report.fmt(g["min_true_depth_m"]) in text


def _diff_tool():
    spec = importlib.util.spec_from_file_location(
        "diff_paper_reports", ROOT / "tools" / "diff_paper_reports.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_report_row_diff_finds_changed_numbers_and_ignores_timings():
    """tools/diff_paper_reports.py, on the committed report and edited copies of it."""
    tool = _diff_tool()
    text = (ROOT / "docs" / "paper_results" / "REPORT.md").read_text()
    assert tool.diff_reports(text, text) == []
    row = next(line for line in text.splitlines() if line.startswith("| ground-truth | "))
    cells = row.split(" | ")
    cells[3] = "9.999"  # min true depth of the first table's reference row.
    changed = tool.diff_reports(text, text.replace(row, " | ".join(cells), 1))
    assert len(changed) == 1 and "min true depth (m): " in changed[0] and "9.999" in changed[0]
    # Timings are left out: the runtime table and the in-loop step-time lines.
    timing = next(line for line in text.splitlines() if line.startswith("| visual CBF, nominal"))
    loop = next(line for line in text.splitlines() if line.startswith("- in-loop"))
    edited = text.replace(timing, timing.replace(" / ", " / 1")).replace(loop, loop + "0")
    assert tool.diff_reports(text, edited) == []
    # A row in one report only is a difference; the checklist's old name matches the new.
    assert tool.diff_reports(text, text.replace(row + "\n", "", 1))[0].startswith("only in OLD")
    old_name = text.replace("## Reproduction checklist", "## Issue checklist")
    assert tool.diff_reports(old_name, text) == []
