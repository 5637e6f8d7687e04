"""The differential-drive base in isolation: its rolling dynamics and torque limits, the
tracking controller on a speed step, a ramp, a turn and a reversal, its ports, and the Drake
systems against the batched simulation."""

import numpy as np
import pytest
from pydrake.geometry import SceneGraph

from nerfcbf_drake.robots import diff_drive as dd
from nerfcbf_drake.robots import tracking
from nerfcbf_drake.robots.dynamics import PlantLimits, make_model
from nerfcbf_drake.robots.robot import make_robot, run_commands
from nerfcbf_drake.robots.toplevel import TOP_MODELS

PARAMS = dd.DiffDriveParams()
LIMITS = PlantLimits(max_speed=1.0, max_acceleration=1.0, max_yaw_rate=2.0)


def test_rolls_without_slip_and_clamps_the_wheel_torques():
    x = np.array([[0.0, 0.0, 0.4, np.pi / 3, 0.8, 0.5]])
    d = dd.derivatives(PARAMS, x, np.array([[0.1, 0.3]]))[0]
    # The velocity lies along the heading: no sideways slip.
    np.testing.assert_allclose(d[:2], 0.8 * np.array([np.cos(np.pi / 3), np.sin(np.pi / 3)]))
    np.testing.assert_allclose(d[2:4], [0.0, 0.5])
    np.testing.assert_allclose(d[4], 0.4 / (PARAMS.wheel_radius * PARAMS.mass))
    np.testing.assert_allclose(
        d[5], PARAMS.half_track * 0.2 / (PARAMS.wheel_radius * PARAMS.yaw_inertia)
    )
    over = dd.derivatives(PARAMS, x, np.array([[5.0, 5.0]]))[0]
    np.testing.assert_allclose(over[4], PARAMS.max_acceleration)
    np.testing.assert_allclose(PARAMS.max_acceleration, 2.5)
    np.testing.assert_allclose(PARAMS.max_angular_acceleration, 20.0)


def test_controller_is_quiet_on_the_reference_and_clamps():
    gains = dd.DiffDriveGains()
    x = np.array([[1.0, 2.0, 0.4, 0.3, 0.5, 0.0]])
    ref = np.array([[1.0, 2.0, 0.4, 0.5 * np.cos(0.3), 0.5 * np.sin(0.3), 0, 0, 0, 0, 0.3, 0.0]])
    tau, saturated = dd.control(PARAMS, gains, x, ref)
    np.testing.assert_allclose(tau, 0.0, atol=1e-12)
    assert not saturated[0]
    far = ref.copy()
    far[0, 0] += 5.0
    tau, saturated = dd.control(PARAMS, gains, x, far)
    np.testing.assert_allclose(np.abs(tau).max(), PARAMS.max_wheel_torque)
    assert saturated[0]


def _sim(model, commands):
    return tracking.simulate(model, dd.DiffDriveTracker(PARAMS), np.asarray(commands)[None])


def test_ratelimited_speed_step_and_turn_are_tracked_closely():
    commands = np.zeros((30, 2))
    commands[:, 0] = 1.0
    commands[10:20, 1] = 1.5  # A turn in the middle.
    run = _sim(TOP_MODELS["ratelimited-dubins"](LIMITS), commands)
    assert run["error"][0].max() < 0.05
    np.testing.assert_allclose(run["final_state"][0, 4], 1.0, atol=0.01)
    np.testing.assert_allclose(run["final_state"][0, 3], 1.5, atol=0.05)  # The heading.


def test_dubins_velocity_steps_open_the_error_its_torque_limit_implies():
    commands = np.zeros((40, 2))
    commands[:20, 0] = 1.0
    commands[20:, 0] = -1.0  # A full reversal at 2 s.
    run = _sim(make_model("dubins", LIMITS), commands)
    error, time = run["error"][0], run["time"]
    # From rest to 1 m/s at 2.5 m/s^2 falls v^2 / 2a = 0.2 m behind; the reversal (2 m/s of
    # change) at least 2 * 0.8 - 0.5 * 2.5 * 0.8^2 = 0.8 m.
    assert 0.18 < error[time < 2.0].max() < 0.25
    assert 0.78 < error.max() < 1.0
    assert run["saturated"][0] > 0


def test_plant_and_controller_ports():
    scene_graph = SceneGraph()
    plant = dd.DiffDrivePlant(PARAMS, [1.0, 2.0, 0.5, 0.3, 0.0, 0.0], scene_graph)
    assert plant.GetInputPort("wheel_torque").size() == 2
    assert plant.GetOutputPort("state").size() == dd.STATE_SIZE
    context = plant.CreateDefaultContext()
    np.testing.assert_allclose(
        plant.GetOutputPort("pose").Eval(context).translation(), [1.0, 2.0, 0.5]
    )
    poses = plant.GetOutputPort("geometry_pose").Eval(context)
    np.testing.assert_allclose(poses.value(plant.body_frame_id).translation(), [1.0, 2.0, 0.5])
    with pytest.raises(ValueError, match="6 entries"):
        plant.set_state(context, np.zeros(4))
    controller = dd.DiffDriveController(PARAMS)
    assert controller.GetOutputPort("wheel_torque").size() == 2
    assert controller.GetInputPort("reference").size() == 11


@pytest.mark.slow
def test_drake_systems_match_the_batched_simulation():
    robot = make_robot("diff-drive", "dubins")
    commands = np.zeros((20, 2))
    commands[:8] = [1.0, 1.0]
    commands[8:] = [-0.7, -2.0]
    start = np.array([0.5, -0.2, 0.4, 0.3])
    drake = run_commands(robot, commands, start)
    batch = tracking.simulate(
        robot.model, robot.batched_tracker(), commands[None], initial_states=start[None]
    )
    np.testing.assert_allclose(drake["tracking_error"], batch["error"][0], atol=1e-6)
    np.testing.assert_allclose(drake["full_state"][-1], batch["final_state"][0], atol=1e-6)
    assert drake["tracking_error"].max() > 0.1
