"""The tracking-error measurement: command sequences within the limits, the simulation's
schedule and statistics (on a first-order tracker whose error is known in closed form), the
committed table and the CLI."""

import json

import numpy as np
import pytest

from diagrams import measure_tracking
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.robots import tracking
from nerfcbf_drake.robots.dynamics import PlantLimits, make_model
from nerfcbf_drake.robots.toplevel import TOP_MODELS


class FirstOrderTracker:
    """A point that moves at v = v_ref + k (p_ref - p): for a constant reference velocity its
    error decays as e^{-k t}; its `control` is the velocity, its state the position."""

    control_period = 0.002
    control_offset = 0.001

    def __init__(self, k: float = 5.0) -> None:
        self.k = k

    def initial_state(self, reference):
        return reference[:, :3].copy()

    def initial_input(self, x):
        return np.zeros_like(x)

    def control(self, x, reference):
        return reference[:, 3:6] + self.k * (reference[:, :3] - x), np.zeros(len(x), bool)

    def derivatives(self, x, u):
        return u

    def position(self, x):
        return x

    def diagnostics(self, x):
        return {"height": x[:, 2]}


def test_command_sequences_stay_within_the_limits_and_hold_for_whole_segments():
    model = TOP_MODELS["single3d"](PlantLimits(max_speed=0.8, max_yaw_rate=1.5))
    protocol = tracking.TrackingProtocol(episodes=30, reversal_episodes=5, seed=3)
    commands, reversal = tracking.command_sequences(model, protocol)
    assert commands.shape == (30, 100, 4) and reversal.sum() == 5 and reversal[-5:].all()
    assert np.linalg.norm(commands[..., :3], axis=-1).max() <= 0.8 + 1e-12
    assert np.abs(commands[..., 3]).max() <= 1.5
    changes = np.any(np.diff(commands, axis=1) != 0, axis=-1)
    for e in range(30):
        gaps = np.diff(np.flatnonzero(changes[e]))
        assert gaps.min() >= 5 and gaps.max() <= 20  # 0.5-2 s between changes.
    # Reversals flip a full-limit command along one axis, no yaw rate.
    rev = commands[reversal]
    np.testing.assert_allclose(np.linalg.norm(rev[..., :3], axis=-1), 0.8)
    np.testing.assert_allclose(rev[:, :, 3], 0.0)
    np.testing.assert_allclose(rev[:, 0, :3], -rev[:, np.flatnonzero(changes[-1])[0] + 1, :3])
    again, _ = tracking.command_sequences(model, protocol)
    np.testing.assert_array_equal(again, commands)
    accel = TOP_MODELS["double3d"](PlantLimits(max_acceleration=2.0))
    a, _ = tracking.command_sequences(
        accel, tracking.TrackingProtocol(episodes=4, reversal_episodes=0)
    )
    assert 1.5 < np.linalg.norm(a[..., :3], axis=-1).max() <= 2.0 + 1e-12


def test_simulation_follows_the_latch_schedule_and_measures_the_error():
    model = make_model("single", PlantLimits(max_speed=2.0))
    commands = np.zeros((1, 10, 3))
    commands[0, :, 0] = 1.0  # 1 m/s forward from the first latch at 2 ms.
    run = tracking.simulate(model, FirstOrderTracker(k=5.0), commands)
    t = run["time"]
    assert len(t) == 101 and run["updates"] == 500
    ref_x = run["reference"][0, :, 0]
    np.testing.assert_allclose(ref_x, np.maximum(t - 0.002, 0.0), atol=1e-12)
    # The controller updates at h/2 + j h: at 1 ms (before the latch) it holds still, at 3 ms
    # the reference is 1 mm ahead; from there v = v_ref + k e_j is held for h, so the error
    # shrinks by (1 - k h) per update and linearly in between.
    h, k = 0.002, 5.0
    j = np.floor((t - 0.003) / h)
    expected = 0.001 * (1 - k * h) ** j * (1 - k * (t - 0.003 - j * h))
    np.testing.assert_allclose(run["error"][0, 1:], expected[1:], rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(run["max_height"], [0.0])


def test_measure_reports_the_statistics_and_the_table_round_trips(tmp_path):
    model = TOP_MODELS["ratelimited3d"](PlantLimits(max_speed=1.0, max_acceleration=3.0))
    protocol = tracking.TrackingProtocol(episodes=6, reversal_episodes=2, duration_s=2.0)
    result = tracking.measure("point", model, FirstOrderTracker(), protocol)
    assert result.samples == 6 * 201
    assert 0 < result.error_p50_m <= result.error_p99_m <= result.error_max_m
    assert result.error_max_m == max(result.reversal_error_max_m, result.random_error_max_m)
    assert result.key == "ratelimited3d@v1.00,a3.00,w2.00"
    assert result.saturation_fraction == 0.0
    table = tracking.TrackingTable()
    table.add(result)
    table.save(tmp_path / "t.json")
    loaded = tracking.TrackingTable.load(tmp_path / "t.json")
    assert loaded.bound_m("point", model) == result.error_max_m
    other = TOP_MODELS["ratelimited3d"](PlantLimits(max_speed=0.5, max_acceleration=3.0))
    with pytest.raises(UserError, match="--max-speed 0.5 --max-acceleration 3"):
        loaded.bound_m("point", other)
    with pytest.raises(ValueError, match="reversal_episodes"):
        tracking.TrackingProtocol(episodes=2, reversal_episodes=3).validate()


def test_committed_table_holds_every_standard_run():
    table = tracking.TrackingTable.load()
    for robot, model, speed, accel in measure_tracking.STANDARD:
        m = {**TOP_MODELS}.get(model) or (lambda limits: make_model(model, limits))
        top = m(PlantLimits(max_speed=speed, max_acceleration=accel, max_yaw_rate=2.0))
        entry = table.get(robot, top)
        assert entry["protocol"]["episodes"] == 220 and entry["protocol"]["reversal_episodes"] == 20
        assert entry["error_p99_m"] <= entry["error_max_m"]


def test_cli_measures_writes_json_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / "r.json"
    argv = ["--robot", "diff-drive", "--episodes", "3", "--reversals", "1", "--duration", "1"]
    assert measure_tracking.main(argv + ["--out", str(out)]) == 0
    [result] = json.loads(out.read_text())
    assert result["robot"] == "diff-drive" and result["model"] == "ratelimited-dubins"
    assert "ratelimited-dubins@v1.00,a1.00,w2.00" in capsys.readouterr().out
    for bad, needle in [
        (["--robot", "single"], "tracking is exact"),
        (["--robot", "boat"], "unknown robot 'boat'"),
        (["--robot", "quadrotor", "--model", "dubins"], "no top-level model 'dubins'"),
        (["--robot", "quadrotor", "--max-speed", "-1"], "max_speed"),
        (["--robot", "quadrotor", "--episodes", "0"], "episodes"),
        ([], "either --robot"),
    ]:
        assert measure_tracking.main(bad) == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and needle in err and "Traceback" not in err


def test_the_committed_table_is_package_data():
    from pathlib import Path

    import tomllib

    root = Path(__file__).resolve().parents[1]
    setuptools = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = setuptools["package-data"]["nerfcbf_drake.robots"]
    assert any(Path(tracking.TABLE_FILE).match(p) for p in patterns)
    assert (Path(tracking.__file__).parent / tracking.TABLE_FILE).is_file()
