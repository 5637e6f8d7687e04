"""Campaign suites (nerfcbf_drake/campaign/suite.py): loading and its errors, the shipped
`full` and `paper` suites, a tiny suite end to end and its resume, the results comparison,
the `paper` family's starts and the baselines' deterministic torch settings."""

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from nerfcbf_drake.campaign.config import FAMILIES, CampaignConfig, load_campaign_config
from nerfcbf_drake.campaign.generator import (
    PAPER_START_XY_M,
    PAPER_START_YAW_DEG,
    EpisodeGenerator,
    teleop_config,
)
from nerfcbf_drake.campaign.report import clopper_pearson_upper
from nerfcbf_drake.campaign.results import TIMING_COLUMNS, compare, compare_dirs, read_results
from nerfcbf_drake.campaign.runner import _settings, deterministic_torch
from nerfcbf_drake.campaign.suite import (
    load_suite,
    paired_comparison,
    part_configs,
    run_suite,
    shipped_suites,
)
from nerfcbf_drake.errors import Terminated, interrupt_exit_code
from tests.test_campaign import fake_row

# The lead's ground-truth campaign (/work/campaigns/full_gt.yaml), which `full` must resume.
FULL_GT_YAML = """\
scenes: [room1, multiroom, corridor_poles, office]
episodes: 3024
predictors: [ground-truth]
episode_seconds: 5.0
seed: 0
workers: 2
out: /work/campaigns/full/ground-truth
"""


def _identity(config):
    return json.loads(json.dumps(_settings(config)))


def test_full_suite_resumes_the_ground_truth_campaign(tmp_path):
    path = tmp_path / "full_gt.yaml"
    path.write_text(FULL_GT_YAML)
    gt = load_campaign_config(path).validate()
    (part, gt_part), (nerf, nerf_part) = part_configs(load_suite("full"), tmp_path / "out")
    assert (part.name, nerf.name) == ("ground-truth", "nerf")
    assert _identity(gt_part) == _identity(gt)  # Same episodes: the campaign resumes.
    assert gt_part.out == str(tmp_path / "out" / "ground-truth")
    assert (gt_part.robots, gt_part.families) == (["single", "double", "dubins"], list(FAMILIES))
    assert gt_part.run.mapping == "inline" and gt_part.controller == "visual-cbf"
    # The NeRF part: same scenes, plants and families, at least 7 episodes in every cell
    # (>= 600 NeRF episodes).
    assert nerf_part.predictors == ["nerf"] and nerf_part.episodes == 600
    cells = len(nerf_part.scenes) * len(nerf_part.robots) * len(nerf_part.families)
    assert nerf_part.episodes >= 7 * cells
    for key in ("scenes", "robots", "families", "seed", "episode_seconds", "run"):
        assert getattr(nerf_part, key) == getattr(gt_part, key), key


def test_paper_suite_is_the_paper_experiments_settings_with_50_starts(tmp_path):
    """The shipped `paper` suite is `experiments.plan.paper_suite` (what
    diagrams.paper_experiments runs) part by part, with 50 `paper`-family starts instead of
    the 5 seeded runs; only the runs at the published iteration counts are left out."""
    from nerfcbf_drake.experiments.plan import Plan, paper_suite

    shipped = {p.name: c for p, c in part_configs(load_suite("paper"), tmp_path)}
    code = {p.name: c for p, c in part_configs(paper_suite(Plan(), "ground-truth", 0), tmp_path)}
    assert set(code) - set(shipped) == {"nav-published-single", "nav-published-double"}
    assert set(shipped) <= set(code)
    differ = {"episodes", "families", "workers", "episode_logs"}
    for name, c in shipped.items():
        assert c.episodes >= 50 and c.families == ["paper"], name
        for f in dataclasses.fields(CampaignConfig):
            if f.name in differ or (f.name == "nerf_nav" and c.controller != "nerf-navigation"):
                continue
            assert getattr(c, f.name) == getattr(code[name], f.name), (name, f.name)
    for c in shipped.values():
        assert c.run.mapping == "inline"
        assert c.run.cbf.search == "paper"  # The paper's Gaussian batches, not the default.
        # Rows are a function of the seed: no wall-clock step budget fires (within the
        # episode timeout), however loaded the machine.
        assert c.run.cbf.step_budget_ms >= 1000.0 * c.timeout_s


@pytest.mark.slow
def test_paper_runs_family_is_the_paper_experiments_seeded_protocol(tmp_path):
    """`paper-runs`: repetition r of every cell runs with seed + r, which also moves the
    default start by N(0, 2 cm) in x and y and N(0, 1 deg) in yaw, drawn from
    default_rng([seed + r, 7]) (the protocol of the paper experiments' earlier runner)."""
    from nerfcbf_drake.campaign.generator import PAPER_RUNS_JITTER_DEG, PAPER_RUNS_JITTER_M
    from nerfcbf_drake.scenes.scene import default_start_pose, load_scene

    config = CampaignConfig(
        workers=0,
        robots=["single", "double"],
        families=["paper-runs"],
        episodes=6,
        seed=3,
        out=str(tmp_path),
    ).validate()
    specs = [EpisodeGenerator(config).spec(i) for i in range(6)]
    assert [s.seed for s in specs] == [3, 3, 4, 4, 5, 5]
    paper = np.asarray(default_start_pose(load_scene(None)), float)
    for spec in specs:
        rng = np.random.default_rng([spec.seed, 7])
        want = paper.copy()
        want[:2] += rng.normal(0.0, PAPER_RUNS_JITTER_M, size=2)
        want[3] += math.radians(rng.normal(0.0, PAPER_RUNS_JITTER_DEG))
        np.testing.assert_array_equal(spec.start, want)
        assert (spec.policy, spec.script) == ("forward", [])
    assert specs[0].start == specs[1].start and specs[0].start != specs[2].start
    assert (PAPER_RUNS_JITTER_M, PAPER_RUNS_JITTER_DEG) == (0.02, 1.0)
    assert "paper-runs" not in CampaignConfig().families  # Not a default family.


@pytest.mark.parametrize(
    "text, message",
    [
        ("parts:\n  - name: a\n    episodez: 3\n", "episodez"),
        ("parts: []\n", "at least one part"),
        ("parts:\n  - episodes: 3\n", "part 0: name ''"),
        ("parts:\n  - name: a/b\n", "name 'a/b'"),
        ("parts:\n  - name: a\n  - name: a\n", "two parts are named 'a'"),
        (
            "parts:\n  - name: a\n    families: [nope]\n",
            "line 3: key 'parts[0].families[0]': 'nope' is not one of forward, any",
        ),
        ("parts:\n  - name: a\n    out: /tmp/x\n", "'out' is not a part key"),
        ("parts: {name: a\n", "bad suite file"),
        ("parts:\n  - name: a\n    compare_with: b\n", "compare_with 'b' is not a part"),
        ("parts:\n  - name: a\n    compare_with: a\n", "compare_with names the part itself"),
    ],
)
def test_bad_suite_file_is_one_line_naming_it(tmp_path, text, message):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    with pytest.raises(ValueError) as e:
        load_suite(path)
    assert message in str(e.value) and str(path) in str(e.value)
    assert "\n" not in str(e.value)


def test_cli_suite_errors_exit_2_with_one_line(tmp_path, capsys):
    from diagrams.campaign import main

    assert main(["--suite", "nope", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "unknown suite 'nope'" in err and "full" in err and err.count("\n") == 1
    assert main(["--suite", "full", "--episodes", "3", "--out", str(tmp_path / "o")]) == 2
    assert "--episodes" in capsys.readouterr().err
    assert set(shipped_suites()) >= {"full", "paper"}


TINY = """\
description: a tiny suite
parts:
  - name: first
    scenes: [{scene}]
    episodes: 3
    dynamics: [single]
    families: [forward]
    episode_seconds: 1.0
  - name: second
    scenes: [{scene}]
    episodes: 2
    dynamics: [double]
    families: [reverse, any]
    episode_seconds: 1.0
"""


@pytest.mark.slow
def test_tiny_suite_end_to_end_resumes_each_part(tmp_path):
    from tests.test_campaign import write_room_with_block

    scene = write_room_with_block(tmp_path / "room.obj")
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY.format(scene=scene))
    suite = load_suite(path)
    calls = []

    def episode(config, spec, scenes):
        calls.append((config.out, spec.episode_id))
        return fake_row(config, spec, collided=spec.episode_id == 1)

    out = tmp_path / "out"
    report = run_suite(
        suite, out, workers=0, progress=False, command="cmd", log=lambda m: None, episode_fn=episode
    )
    assert sorted(calls) == sorted(
        [(str(out / "first"), i) for i in range(3)] + [(str(out / "second"), i) for i in range(2)]
    )
    assert [r["plant"] for r in read_results(out / "second").to_pylist()] == ["double"] * 2
    text = report.read_text()
    rows = [
        line
        for line in text.splitlines()
        if line.startswith("| first") or line.startswith("| second")
    ]
    assert len(rows) == 2
    first = rows[0].split(" | ")
    # n, collisions and the bound of each part: 1 collision in 3, 1 in 2.
    assert first[2:5] == ["3 of 3", "1", f"{100 * clopper_pearson_upper(1, 3):.2f} %"]
    assert rows[1].split(" | ")[2:5] == [
        "2 of 2",
        "1",
        f"{100 * clopper_pearson_upper(1, 2):.2f} %",
    ]
    assert "[REPORT.md](first/REPORT.md)" in rows[0]
    assert (out / "first" / "REPORT.md").is_file() and (out / "second" / "REPORT.md").is_file()
    # Resume: nothing runs again; other settings in a part's directory are refused.
    calls.clear()
    run_suite(suite, out, workers=0, progress=False, log=lambda m: None, episode_fn=episode)
    assert calls == []
    resumed = [
        line.split(" | ")
        for line in (out / "REPORT.md").read_text().splitlines()
        if line.startswith("| first") or line.startswith("| second")
    ]
    assert [r[2:4] for r in resumed] == [["3 of 3", "1"], ["2 of 2", "1"]]
    assert [r[-2] for r in resumed] == ["n/a", "n/a"]  # Nothing ran: no wall time claimed.
    path.write_text(TINY.format(scene=scene).replace("episodes: 2", "episodes: 4"))
    with pytest.raises(ValueError, match="other settings"):
        run_suite(
            load_suite(path), out, workers=0, progress=False, log=lambda m: None, episode_fn=episode
        )
    assert calls == []  # Refused before any part ran.


@pytest.mark.slow
def test_quick_suite_of_real_episodes_through_the_cli(tmp_path):
    """`--suite FILE --quick`: one short real episode per cell of each part."""
    from diagrams.campaign import main
    from tests.test_campaign import write_room_with_block

    scene = write_room_with_block(tmp_path / "room.obj")
    path = tmp_path / "tiny.yaml"
    path.write_text(
        TINY.format(scene=scene).replace("episode_seconds: 1.0", "episode_seconds: 8.0")
    )
    out = tmp_path / "out"
    assert (
        main(
            ["--suite", str(path), "--out", str(out), "--workers", "0", "--quick", "--no-progress"]
        )
        == 0
    )
    first, second = (read_results(out / p).to_pylist() for p in ("first", "second"))
    assert len(first) == 1 and len(second) == 2  # One per cell.
    assert all(
        r["status"] == "ok" and r["sim_seconds"] == pytest.approx(3.0, abs=0.11)
        for r in first + second
    )
    assert "| first |" in (out / "REPORT.md").read_text()


def test_compare_lists_differing_columns_timings_aside(tmp_path):
    config = CampaignConfig(
        workers=0, robots=["single"], families=["forward"], episodes=3, out=str(tmp_path)
    ).validate()
    generator = EpisodeGenerator(config)
    a = [fake_row(config, generator.spec(i)) for i in range(3)]
    b = [dict(r) for r in a]
    for r in b:  # Timings differ between runs; nothing else may.
        r.update(wall_seconds=r["wall_seconds"] + 1.0, step_ms_max=99.0, worker="other:1")
    assert compare(a, b) == []
    b[1]["collided"] = True
    b[2]["min_true_clearance_m"] = np.nextafter(a[2]["min_true_clearance_m"], 1.0)
    diff = compare(a, b)
    assert [(i, c) for i, c, _, _ in diff] == [(1, "collided"), (2, "min_true_clearance_m")]
    assert compare(a[:2], a) == [(2, None, "missing", "present")]
    assert compare(a[:2], a, common_only=True) == []
    nan = [dict(r, first_collision_t=math.nan) for r in a]
    assert compare(nan, [dict(r) for r in nan]) == []  # NaN equals NaN.
    assert set(TIMING_COLUMNS) >= {"wall_seconds", "step_ms_p50", "finished_at"}


@pytest.mark.slow
def test_compare_dirs_of_two_suites_part_by_part(tmp_path):
    import shutil

    from nerfcbf_drake.campaign.results import ResultStore
    from tests.test_campaign import write_room_with_block

    scene = write_room_with_block(tmp_path / "room.obj")
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY.format(scene=scene))
    run_suite(
        load_suite(path),
        tmp_path / "a",
        workers=0,
        progress=False,
        log=lambda m: None,
        episode_fn=lambda c, s, _: fake_row(c, s),
    )
    for name in ("b", "c"):
        shutil.copytree(tmp_path / "a", tmp_path / name)
    for part, episode in (("first", 0), ("second", 1)):  # c: one episode differs per part.
        store = ResultStore(tmp_path / "c" / part)
        store.add(dict(store.rows[episode], collided=True, wall_seconds=7.0))
        store.close()
    store = ResultStore(tmp_path / "b" / "first")  # b: a timing alone differs.
    store.add(dict(store.rows[2], wall_seconds=7.0, step_ms_p95=1e3))
    store.close()
    assert compare_dirs(tmp_path / "a", tmp_path / "b") == []
    assert compare_dirs(tmp_path / "a", tmp_path / "c") == [
        "part first: episode 0: collided: False vs True",
        "part second: episode 1: collided: False vs True",
    ]
    shutil.rmtree(tmp_path / "b" / "second")
    assert compare_dirs(tmp_path / "a", tmp_path / "b") == [
        f"part second: only in {tmp_path / 'a'}"
    ]
    assert compare_dirs(tmp_path / "a", tmp_path / "b", common_only=True) == []
    from diagrams.campaign import main

    assert main(["--compare", str(tmp_path / "a" / "first"), str(tmp_path / "b" / "first")]) == 0
    assert main(["--compare", str(tmp_path / "a"), str(tmp_path / "c")]) == 1
    assert main(["--compare", str(tmp_path / "a"), str(tmp_path / "nope")]) == 2


@pytest.mark.slow
def test_paper_family_starts_near_the_paper_start_facing_the_wall(tmp_path):
    from nerfcbf_drake.scenes.scene import default_start_pose, load_scene

    config = CampaignConfig(
        workers=0,
        robots=["single", "double"],
        families=["paper"],
        episodes=80,
        out=str(tmp_path),
        run=dataclasses.replace(CampaignConfig().run, rig="front"),
    ).validate()
    generator = EpisodeGenerator(config)
    specs = [generator.spec(i) for i in range(config.episodes)]
    paper = default_start_pose(load_scene(None))
    starts = np.array([s.start for s in specs])
    offset = starts - paper
    assert np.all(np.abs(offset[:, :2]) <= PAPER_START_XY_M)
    assert np.all(np.abs(offset[:, 3]) <= math.radians(PAPER_START_YAW_DEG))
    assert np.all(offset[:, 2] == 0.0)
    # Spread over the ranges (uniform), not all at the nominal start.
    assert np.ptp(offset[:, 0]) > PAPER_START_XY_M and np.ptp(offset[:, 3]) > math.radians(
        PAPER_START_YAW_DEG
    )
    # Both plants of one repetition share the start; the start depends on the seed.
    np.testing.assert_array_equal(starts[0], starts[1])
    assert not np.array_equal(starts[0], starts[2])
    other = EpisodeGenerator(dataclasses.replace(config, seed=1)).spec(0)
    assert other.start != specs[0].start
    assert EpisodeGenerator(config).spec(5) == specs[5]  # Reproducible.
    run = teleop_config(config, specs[3])
    assert (run.policy, run.script, run.start) == ("forward", [], specs[3].start)
    assert "paper" not in CampaignConfig().families  # Not a default family.


def test_baselines_get_their_settings_and_deterministic_torch(tmp_path):
    import torch

    config = CampaignConfig(
        workers=0,
        robots=["single"],
        families=["paper"],
        episodes=1,
        controller="nerf-navigation",
        out=str(tmp_path),
    ).validate()
    config.nerf_nav.first_iterations = 123
    run = teleop_config(config, EpisodeGenerator(config).spec(0))
    assert run.nerf_nav.first_iterations == 123
    assert _settings(config)["nerf_nav"]["first_iterations"] == 123
    assert "nerf_nav" not in _settings(dataclasses.replace(config, controller="visual-cbf"))
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    with deterministic_torch(False):
        assert torch.get_num_threads() == threads
    with deterministic_torch(True):
        assert torch.get_num_threads() == 1 and torch.are_deterministic_algorithms_enabled()
    assert torch.get_num_threads() == threads
    assert torch.are_deterministic_algorithms_enabled() == deterministic


@pytest.mark.slow
@pytest.mark.parametrize("stop", [KeyboardInterrupt, Terminated])
def test_ctrl_c_in_a_part_stops_the_suite_with_its_reports(tmp_path, stop):
    """Ctrl-C, or SIGTERM (`Terminated`), in a part: the reports of what finished, then the
    suite stops with the same signal (the CLI's exit status 130 or 143)."""
    from tests.test_campaign import write_room_with_block

    scene = write_room_with_block(tmp_path / "room.obj")
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY.format(scene=scene))
    calls = []

    def interrupted(config, spec, scenes):
        calls.append((config.out, spec.episode_id))
        if spec.episode_id == 1:
            raise stop()
        return fake_row(config, spec)

    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt, match="part 'first'") as caught:
        run_suite(
            load_suite(path),
            out,
            workers=0,
            progress=False,
            log=lambda m: None,
            episode_fn=interrupted,
        )
    assert interrupt_exit_code(caught.value) == (143 if stop is Terminated else 130)
    assert calls == [(str(out / "first"), 0), (str(out / "first"), 1)]  # second never ran.
    assert len(read_results(out / "first")) == 1
    text = (out / "REPORT.md").read_text()
    assert "| first |" in text and "| second |" in text and "not run yet" in text


@pytest.mark.slow
def test_paired_comparison_pairs_identical_episodes_only(tmp_path):
    """Part A against part B: only the episodes both ran identically (same id, cell, start,
    seed, boxes; both ok) pair; the differences and their confidence half-width are the
    per-pair ones; a suite with `compare_with` reports them."""
    from tests.test_campaign import write_room_with_block

    config = CampaignConfig(
        scenes=[str(write_room_with_block(tmp_path / "room.obj"))],
        episodes=4,
        robots=["single"],
        families=["forward"],
        workers=0,
    )
    gen = EpisodeGenerator(config)
    a = [fake_row(config, gen.spec(i)) for i in range(4)]
    b = [dict(r) for r in a]
    for k, (ra, rb) in enumerate(zip(a, b)):
        ra["mean_intervention"], rb["mean_intervention"] = 0.5 + 0.1 * k, 0.4
    b[3]["start_x"] += 0.01  # Another start: not the same episode.
    a[2]["status"] = "failed"  # Failed rows never pair.
    c = paired_comparison(a, b)
    assert c["n"] == 2 and c["collisions_a"] == c["collisions_b"] == 0
    mean_a, mean_b, diff, half = c["metrics"]["mean_intervention"]
    np.testing.assert_allclose([mean_a, mean_b, diff], [0.55, 0.4, 0.15])
    np.testing.assert_allclose(half, 1.96 * np.std([0.1, 0.2], ddof=1) / np.sqrt(2))

    path = tmp_path / "pair.yaml"
    path.write_text(
        TINY.format(scene=config.scenes[0])
        .replace("  - name: second", "    compare_with: second\n  - name: second")
        .replace("episodes: 2", "episodes: 3")
        .replace("dynamics: [double]", "dynamics: [single]")
        .replace("families: [reverse, any]", "families: [forward]")
    )
    report = run_suite(
        load_suite(path),
        tmp_path / "out",
        workers=0,
        progress=False,
        log=lambda m: None,
        episode_fn=lambda c, s, scenes: fake_row(c, s),
    )
    text = report.read_text()
    assert "### first (A) against second (B)" in text
    assert "3 paired episodes; collisions: A 0, B 0." in text


def _fake_map_build(configs):
    """A background map job for the tests (runs in a spawned process): notes when it started,
    then writes a placeholder at each missing scene's cache path, slowly enough that the
    first part runs beside it."""
    import time as _time
    from pathlib import Path as _Path

    from nerfcbf_drake.campaign.runner import SceneCache
    from nerfcbf_drake.sim.diagram import nerf_map_source

    marker = _Path(os.environ["FAKE_MAP_MARKER"])
    marker.write_text(f"{_time.time()}\n")
    if os.environ.get("FAKE_MAP_FAIL"):
        raise RuntimeError("fake build failure")
    _time.sleep(1.0)
    for config in configs:
        scenes = SceneCache(config.run.scene_up)
        for path in config.scenes:
            target = nerf_map_source(scenes.scene(path), config.run.map)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text("placeholder map")
    with marker.open("a") as f:
        f.write(f"{_time.time()}\n")


@pytest.mark.slow
@pytest.mark.parametrize("fail", [False, True])
def test_later_parts_maps_are_built_in_the_background_while_earlier_parts_run(
    tmp_path, monkeypatch, fail
):
    """A suite whose NeRF part comes after a ground-truth part builds the NeRF part's missing
    maps in a background process while the ground-truth part runs, and waits for it before
    the NeRF part; a build that fails is logged and the NeRF part builds the maps itself."""
    import time

    import nerfcbf_drake.campaign.runner as runner
    from nerfcbf_drake.scenes.scene import load_scene
    from nerfcbf_drake.sim.diagram import nerf_map_source
    from tests.test_campaign import write_room_with_block

    scene = write_room_with_block(tmp_path / "room.obj")
    monkeypatch.setenv("NERFCBF_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("FAKE_MAP_MARKER", str(tmp_path / "marker"))
    if fail:
        monkeypatch.setenv("FAKE_MAP_FAIL", "1")
    target = nerf_map_source(load_scene(scene))
    assert not target.exists()
    path = tmp_path / "two.yaml"
    path.write_text(
        TINY.format(scene=scene).replace(
            "  - name: second\n", "  - name: second\n    predictors: [nerf]\n"
        )
    )
    prepared = []  # (part directory, map there when the part's own preparation ran)

    def prepare(config, progress=True):
        if "nerf" in config.predictors:
            prepared.append((Path(config.out).name, target.exists()))
        return {}

    monkeypatch.setattr(runner, "prepare_maps", prepare)
    seen = []  # Whether the first part's episode saw the build running beside it.

    def episode(config, spec, scenes):
        if Path(config.out).name == "first" and spec.episode_id == 0:
            deadline = time.time() + 120.0  # (The spawned process takes seconds to start.)
            while not (tmp_path / "marker").exists() and time.time() < deadline:
                time.sleep(0.05)
            seen.append((tmp_path / "marker").exists())
        return fake_row(config, spec)

    logs = []
    run_suite(
        load_suite(path),
        tmp_path / "out",
        workers=0,
        progress=False,
        log=logs.append,
        episode_fn=episode,
        map_job=_fake_map_build,
    )
    assert seen == [True]  # The build started while the first part ran.
    assert any("in the background" in m for m in logs)
    if fail:
        assert prepared == [("second", False)]  # The part itself builds what is missing.
        assert any("background NeRF map build failed" in m for m in logs)
        assert "fake build failure" in (tmp_path / "out" / "map_build.log").read_text()
    else:
        assert prepared == [("second", True)]  # Ready before the NeRF part started.
        assert any("background NeRF map build done" in m for m in logs)
    # With every map present (or with a NeRF first part) no background build starts.
    logs.clear()
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text("placeholder map")
    run_suite(
        load_suite(path),
        tmp_path / "out2",
        workers=0,
        progress=False,
        log=logs.append,
        episode_fn=episode,
        map_job=_fake_map_build,
    )
    assert not any("background" in m for m in logs)
