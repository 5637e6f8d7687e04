"""The quadrotor in isolation: the plant's equations against Drake's QuadrotorPlant, the
cascaded controller tracking a hover, a velocity step, an acceleration ramp, a climb and a yaw
rate, its limits (rotor forces, tilt), its ports and frames, and the Drake systems against the
batched simulation the tracking measurement runs."""

import numpy as np
import pytest
from pydrake.geometry import SceneGraph
from pydrake.math import RollPitchYaw

from nerfcbf_drake.robots import quadrotor as q
from nerfcbf_drake.robots import tracking
from nerfcbf_drake.robots.dynamics import PlantLimits
from nerfcbf_drake.robots.robot import make_robot, run_commands
from nerfcbf_drake.robots.toplevel import TOP_MODELS

PARAMS = q.QuadrotorParams()
LIMITS = PlantLimits(max_speed=1.0, max_acceleration=3.0, max_yaw_rate=2.0)


def test_params_are_drakes_quadrotor_and_hover_balances_gravity():
    assert q.QuadrotorParams.from_plant(q.make_quadrotor_plant()) == PARAMS
    np.testing.assert_allclose(PARAMS.hover_input * 4, PARAMS.mass * PARAMS.gravity)
    np.testing.assert_allclose(PARAMS.max_input, 2.5 * PARAMS.hover_input)
    # The mixer: equal inputs give pure thrust; rotor 1 (+y arm) rolls, rotor 2 (-x) pitches.
    np.testing.assert_allclose(PARAMS.mixer() @ np.ones(4), [4.0, 0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(PARAMS.mixer() @ [0, 1, 0, 0], [1.0, 0.15, 0.0, -0.0245])
    np.testing.assert_allclose(PARAMS.mixer() @ [0, 0, 1, 0], [1.0, 0.0, 0.15, 0.0245])


def test_derivatives_match_drakes_quadrotor_plant():
    plant = q.make_quadrotor_plant()
    context = plant.CreateDefaultContext()
    rng = np.random.default_rng(4)
    x = rng.normal(size=(12, 12))
    x[:, 3:5] = rng.uniform(-1.2, 1.2, size=(12, 2))  # Away from the pitch singularity.
    u = rng.uniform(0.0, PARAMS.max_input, size=(12, 4))
    mine = q.derivatives(PARAMS, x, u)
    for i in range(len(x)):
        context.SetContinuousState(x[i])
        plant.get_input_port(0).FixValue(context, u[i])
        drake = plant.EvalTimeDerivatives(context).CopyToVector()
        np.testing.assert_allclose(mine[i], drake, rtol=1e-12, atol=1e-12)


def _reference(p=(0, 0, 1), v=(0, 0, 0), a=(0, 0, 0), yaw=0.0, yaw_rate=0.0):
    return np.concatenate([p, v, a, [yaw, yaw_rate]])[None, :]


def test_on_the_reference_at_rest_the_controller_commands_hover():
    x = np.zeros((1, 12))
    x[0, 2], x[0, 5] = 1.0, 0.4
    u, saturated = q.control(PARAMS, q.QuadrotorGains(), x, _reference(yaw=0.4))
    np.testing.assert_allclose(u[0], np.full(4, PARAMS.hover_input), atol=1e-12)
    assert not saturated[0]


def test_rotor_forces_and_commanded_tilt_hold_their_limits_for_any_error():
    rng = np.random.default_rng(0)
    n = 500
    x = np.zeros((n, 12))
    x[:, :3] = rng.normal(scale=3.0, size=(n, 3))
    x[:, 3:6] = rng.uniform(-0.8, 0.8, size=(n, 3))
    x[:, 6:] = rng.normal(scale=2.0, size=(n, 6))
    ref = np.hstack([rng.normal(scale=3.0, size=(n, 9)), rng.normal(size=(n, 2))])
    u, saturated = q.control(PARAMS, q.QuadrotorGains(), x, ref)
    assert u.min() >= 0.0 and u.max() <= PARAMS.max_input
    assert saturated.any() and not saturated.all()


def _sim(model_name, commands, **limits):
    model = TOP_MODELS[model_name](PlantLimits(**{**LIMITS.__dict__, **limits}))
    return tracking.simulate(model, q.QuadrotorTracker(PARAMS), np.asarray(commands)[None])


def test_hover_holds():
    run = _sim("single3d", np.zeros((5, 4)))
    np.testing.assert_allclose(run["error"], 0.0, atol=1e-9)
    assert run["saturated"][0] == 0


def test_velocity_step_is_tracked_and_settles():
    commands = np.zeros((20, 4))
    commands[:, 0] = 1.0  # 1 m/s forward for 2 s.
    run = _sim("single3d", commands)
    error, time = run["error"][0], run["time"]
    # A step in velocity opens an error (the vehicle must tilt to accelerate) that closes.
    assert 0.05 < error.max() < 0.3
    assert error[time > 1.8].max() < 0.005
    body, ref = run["body"][0], run["reference"][0]
    np.testing.assert_allclose(body[:, 1], 0.0, atol=1e-4)  # Hardly sideways.
    np.testing.assert_allclose(body[:, 2], 0.0, atol=0.01)  # Tilting costs a little lift.
    np.testing.assert_allclose(ref[-1, 0], 2.0 - 0.002, atol=1e-9)


def test_acceleration_ramp_is_tracked_closely():
    commands = np.zeros((20, 4))
    commands[:10, 0] = 1.0  # 1 m/s^2 forward for 1 s, then coast at 1 m/s.
    run = _sim("double3d", commands)
    assert run["error"][0].max() < 0.02
    np.testing.assert_allclose(run["reference"][0, -1, 3], 1.0, atol=1e-6)


@pytest.mark.slow
def test_climb_descend_and_yaw_follow():
    commands = np.zeros((30, 4))
    commands[:10, 2] = 1.0  # Climb at 1 m/s, then descend at 0.5 m/s.
    commands[10:20, 2] = -0.5
    commands[:, 3] = 1.0  # Turning at 1 rad/s all along.
    commands[:, 0] = 0.3
    run = _sim("ratelimited3d", commands)
    assert run["error"][0].max() < 0.03
    assert run["error"][0][run["time"] > 2.5].max() < 0.01
    yaw = run["final_state"][0, 5]
    np.testing.assert_allclose(yaw, run["reference"][0, -1, 9], atol=0.01)
    np.testing.assert_allclose(run["reference"][0, -1, 9], 3.0 - 0.002, atol=1e-9)


@pytest.mark.slow
def test_full_speed_reversals_keep_the_tilt_near_its_limit_and_the_rotors_in_range():
    commands = np.zeros((25, 4))
    commands[:, 0] = np.where(np.arange(25) < 12, 1.0, -1.0)
    run = _sim("single3d", commands)
    assert 34.0 < run["max_tilt_deg"][0] < 36.0  # The 35 degree limit, +1 degree transient.
    assert run["saturated"][0] > 0
    # A reversal opens at least the 0.29 m a 35 degree tilt implies (issue's lower bound).
    assert 0.29 < run["error"][0].max() < 0.6


def test_controller_and_frames_ports():
    controller = q.QuadrotorController(PARAMS)
    assert controller.GetInputPort("plant_state").size() == 12
    assert controller.GetInputPort("reference").size() == 11
    assert controller.GetOutputPort("propeller_force").size() == 4
    context = controller.CreateDefaultContext()
    np.testing.assert_allclose(
        controller.GetOutputPort("propeller_force").Eval(context), np.full(4, PARAMS.hover_input)
    )
    scene_graph = SceneGraph()
    frames = q.QuadrotorFrames(scene_graph, PARAMS)
    context = frames.CreateDefaultContext()
    x = np.zeros(12)
    x[:6] = [1.0, 2.0, 1.5, 0.3, -0.2, 0.8]
    frames.GetInputPort("plant_state").FixValue(context, x)
    body = frames.GetOutputPort("body_pose").Eval(context)
    mount = frames.GetOutputPort("mount_pose").Eval(context)
    np.testing.assert_allclose(body.translation(), x[:3])
    np.testing.assert_allclose(mount.translation(), x[:3])
    np.testing.assert_allclose(RollPitchYaw(body.rotation()).vector(), x[3:6], atol=1e-12)
    # The camera mount is level: the body's heading, no roll or pitch.
    np.testing.assert_allclose(RollPitchYaw(mount.rotation()).vector(), [0, 0, 0.8], atol=1e-12)
    poses = frames.GetOutputPort("geometry_pose").Eval(context)
    np.testing.assert_allclose(
        poses.value(frames.mount_frame_id).GetAsMatrix4(), mount.GetAsMatrix4()
    )
    inspector = scene_graph.model_inspector()
    assert inspector.NumGeometriesForFrame(frames.body_frame_id) == 7
    assert inspector.NumGeometriesForFrame(frames.mount_frame_id) == 0


@pytest.mark.slow
def test_drake_systems_match_the_batched_simulation():
    robot = make_robot("quadrotor", "single3d", LIMITS)
    commands = np.zeros((15, 4))
    commands[:6] = [1.0, 0.0, 0.3, 1.0]
    commands[6:] = [-1.0, 0.0, -0.3, -1.0]  # A full reversal at 0.6 s.
    start = np.array([0.5, -0.2, 1.0, 0.3])
    drake = run_commands(robot, commands, start)
    batch = tracking.simulate(
        robot.model, robot.batched_tracker(), commands[None], initial_states=start[None]
    )
    np.testing.assert_allclose(drake["time"], batch["time"])
    np.testing.assert_allclose(drake["tracking_error"], batch["error"][0], atol=1e-6)
    np.testing.assert_allclose(drake["full_state"][:, :3], batch["body"][0], atol=1e-6)
    assert drake["tracking_error"].max() > 0.2
    assert drake["saturated"].max() == 1.0
