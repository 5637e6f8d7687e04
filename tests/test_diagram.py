"""Headless closed-loop runs of the whole diagram, judged by ground truth."""

import csv
import json

import numpy as np
import pytest

from diagrams.room1_teleop import config_from_args, main, parse_args
from nerfcbf_drake.evaluation.metrics import LOG_TIMING_COLUMNS
from nerfcbf_drake.sim.episode import run_episode

REQUIRED_METRICS = (
    "collided",
    "min_true_clearance_m",
    "min_true_depth_m",
    "max_intervention",
    "mean_intervention",
    "intervened_steps",
    "infeasible_steps",
    "steps",
    "step_ms_median",
    "step_ms_p95",
)


def worst_case(dynamics, *extra, predictor="ground-truth"):
    """The paper's worst case: full speed at the wall ahead. Ground-truth foresight by
    default, so these tests judge the filter itself, apart from any map's errors."""
    args = [
        "--headless",
        "--dynamics",
        dynamics,
        "--policy",
        "forward",
        "--duration",
        "10",
        "--predictor",
        predictor,
        *extra,
    ]
    metrics, systems = run_episode(config_from_args(parse_args(args)))
    return metrics, systems.logger.table()


@pytest.mark.slow
@pytest.mark.parametrize("dynamics", ["single", "double", "dubins"])
def test_paper_worst_case_is_safe_and_not_timid(dynamics):
    d_c = 0.1
    metrics, table = worst_case(dynamics)
    assert metrics["steps"] == 100
    assert not metrics["collided"]
    assert metrics["min_true_clearance_m"] > 0.0
    assert metrics["min_true_depth_m"] >= d_c - 0.02
    assert metrics["final_true_depth_m"] <= d_c + 0.15  # It got close to the wall, not timid.
    assert metrics["infeasible_steps"] == 0
    speed = np.hypot(table["vx"], table["vy"]) if dynamics == "double" else 0.0
    # No intervention while far from the wall: for the double integrator "far" is in barrier
    # terms (its h carries beta * speed, so it must brake earlier at speed).
    far = table["true_min_depth"] - 1.0 * speed > 0.5
    assert np.all(table["intervention"][far] == 0.0)
    assert np.any(table["intervention"] > 0.0)  # And it did have to intervene.


@pytest.mark.slow
@pytest.mark.parametrize("dynamics", ["single", "double"])
def test_paper_worst_case_with_the_nerf_map_and_live_tracking(dynamics):
    """The closed-loop target: the robot's own map and tracked pose in the loop, judged
    by ground truth: no collision and min true depth >= d_c - 0.03 m."""
    d_c = 0.1
    metrics, table = worst_case(dynamics, predictor="nerf")
    assert metrics["steps"] == 100 and metrics["predictor"] == "nerf"
    assert not metrics["collided"]
    assert metrics["min_true_depth_m"] >= d_c - 0.03
    # It stops where the margin lets it: the rig's range barrier takes the near bin's margin
    # of the map's range table off (nerf.calibration.MarginTable), and with the robust
    # reference (search.py) the margin enters the stopping distance once, so the robot parks
    # near d_c + that (0.12 m with the shipped map's 2.0 cm), never much farther.
    from nerfcbf_drake.nerf.calibration import margin_table
    from nerfcbf_drake.scenes.scene import load_scene
    from nerfcbf_drake.sensing.rig import make_rig
    from nerfcbf_drake.sim.diagram import load_nerf_map

    ranges = margin_table(
        load_nerf_map(load_scene(None)), "range", make_rig("ring4-tall").camera.shape
    )
    assert ranges is not None
    assert metrics["final_true_depth_m"] <= d_c + ranges.margins[0] + 0.05
    # The filter ran on the tracked pose, which stayed near the truth (parked at a flat wall
    # included, where sliding along it is unobservable).
    est_err = np.hypot(table["est_x"] - table["x"], table["est_y"] - table["y"])
    assert est_err.max() < 0.05, est_err.max()


@pytest.mark.slow
@pytest.mark.parametrize("d_c", [0.5, 0.9])
def test_stops_at_the_clearance_asked_for(d_c):
    metrics, _ = worst_case("single", "--d-c", str(d_c))
    assert not metrics["collided"]
    assert abs(metrics["min_true_depth_m"] - d_c) <= 0.05
    assert abs(metrics["final_true_depth_m"] - d_c) <= 0.05


def test_cli_writes_metrics_and_log(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["--headless", "--policy", "forward", "--duration", "1.0", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in REQUIRED_METRICS:
        assert key in metrics, key
    with open(out / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == metrics["steps"] == 10
    for column in (
        "t",
        "x",
        "y",
        "yaw",
        "vel_x",
        "vel_y",
        "nominal_v_forward",
        "command_v_forward",
        "h",
        "h_next",
        "intervention",
        "true_min_depth",
        "true_clearance",
        "candidates",
        "compute_ms",
    ):
        assert column in rows[0], column
    np.testing.assert_allclose([float(r["t"]) for r in rows], np.arange(10) * 0.1, atol=1e-9)
    # The command applied over [t_k, t_k+1) comes from the image at t_k: no extra delay.
    x = np.array([float(r["y"]) for r in rows])  # The start pose faces +y.
    np.testing.assert_allclose(np.diff(x), 0.1, atol=1e-9)


@pytest.mark.slow
def test_scene_flag_and_start_pose(box_room):
    metrics, table = worst_case("single", "--scene", str(box_room), "--start", "0.5", "0", "1", "0")
    assert metrics["scene"] == "box_room" and not metrics["collided"]
    np.testing.assert_allclose(table["x"][0], 0.5)
    assert metrics["final_true_depth_m"] <= 0.25


def test_bad_input_exits_with_a_named_error(tmp_path, capsys):
    assert main(["--headless", "--scene", str(tmp_path / "missing.obj"), "--duration", "1"]) == 2
    assert "missing.obj" in capsys.readouterr().err
    assert main(["--headless", "--policy", "teleop", "--duration", "1"]) == 2
    assert "needs Meshcat" in capsys.readouterr().err


@pytest.mark.slow
def test_block_map_storage_drives_the_same_episode_as_the_dense_grid():
    """`--map-storage blocks` renders the same depths as the dense grid, so with inline
    mapping (no thread timing) the whole closed loop, map updates included, logs the same
    numbers but for the measured step times."""
    tables = {}
    for storage in ("dense", "blocks"):
        args = [
            "--headless",
            "--policy",
            "forward",
            "--duration",
            "3",
            "--mapping",
            "inline",
            "--map-storage",
            storage,
        ]
        metrics, systems = run_episode(config_from_args(parse_args(args)))
        assert metrics["steps"] == 30 and not metrics["collided"]
        tables[storage] = systems.logger.table()
        renderer = systems.slam.core.map.renderer  # The snapshot after the last commit.
        assert (renderer.blocks is not None) == (storage == "blocks")
        assert systems.slam.core.map.version > 1  # The map was updated and re-snapshot.
    dense, blocks = tables["dense"], tables["blocks"]
    keys = [k for k in dense if k not in LOG_TIMING_COLUMNS]
    assert "min_depth" in keys and "est_x" in keys
    for k in keys:
        np.testing.assert_array_equal(np.asarray(dense[k]), np.asarray(blocks[k]), err_msg=k)
