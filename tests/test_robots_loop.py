"""Robots in the loop: `--robot` / `--model` (config, CLI, YAML), the station taking any robot,
the policies' 4-entry commands, the collision body swept along the sampled trajectory, and the
quadrotor's worst cases through the whole loop with ground truth."""

import dataclasses
import math

import numpy as np
import pytest
from loopback import loopback_meshcat
from pydrake.systems.analysis import Simulator

from diagrams.room1_teleop import config_from_args, parse_args
from nerfcbf_drake.config import TeleopConfig, load_config
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.evaluation.collision import swept_body_check, swept_check
from nerfcbf_drake.robots.robot import BASE_CLEARANCE_M, make_robot
from nerfcbf_drake.robots.toplevel import DoubleIntegrator3DModel, RateLimitedVelocity3DModel
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.scenes.mesh_distance import MeshDistance
from nerfcbf_drake.scenes.scene import load_scene
from nerfcbf_drake.sensing.camera import cbf_camera_config
from nerfcbf_drake.sensing.rig import make_rig
from nerfcbf_drake.sim.policies import (
    ScriptedKeyboard,
    ScriptSegment,
    TeleopPolicy,
    velocity_tracking_command,
)
from nerfcbf_drake.sim.station import MakeRoomStation

# ------------------------------------------------------------------------------------------
# The options: one source of truth for the robot.


def test_robot_and_its_older_name_dynamics_are_one_option(tmp_path):
    assert config_from_args(parse_args(["--dynamics", "double"])).robot == "double"
    assert config_from_args(parse_args(["--robot", "diff-drive"])).robot == "diff-drive"
    path = tmp_path / "run.yaml"
    path.write_text("dynamics: dubins\n")
    assert load_config(path).robot == "dubins"
    path.write_text("robot: double\ndynamics: single\n")
    with pytest.raises(UserError, match=r"line 2: key 'robot' given twice \(first at line 1\)"):
        load_config(path)


def test_a_robots_defaults_come_from_the_robot():
    planar = TeleopConfig().validate().resolved()
    assert (planar.model, planar.rig, planar.cbf.d_c, planar.cbf.beta) == (
        "single",
        "ring4-tall",
        0.1,
        1.0,
    )
    quad = TeleopConfig(robot="quadrotor", predictor="ground-truth").validate().resolved()
    robot = make_robot("quadrotor")
    assert quad.model == "ratelimited3d" and quad.rig == "cube6"  # cube6 sees up and down.
    assert quad.cbf.d_c == robot.default_d_c
    radius, bound = robot.collision.bounding_radius(), robot.tracking_bound_m
    assert quad.cbf.d_c == math.ceil(round((radius + bound + BASE_CLEARANCE_M) * 100, 6)) / 100
    # beta |v| covers the model's braking distance v^2 / (2 a_max) up to its speed limit.
    limits = quad.limits
    assert quad.cbf.beta == pytest.approx(limits.max_speed / (2 * limits.max_acceleration))
    v = np.linspace(0.0, limits.max_speed, 11)
    assert np.all(quad.cbf.beta * v >= v**2 / (2 * limits.max_acceleration) - 1e-12)
    single3d = (
        TeleopConfig(robot="quadrotor", model="single3d", predictor="ground-truth")
        .validate()
        .resolved()
    )
    assert single3d.cbf.d_c == make_robot("quadrotor", "single3d").default_d_c > quad.cbf.d_c
    assert (
        TeleopConfig(robot="quadrotor", rig="ring4", predictor="ground-truth")
        .validate()
        .resolved()
        .rig
        == "ring4"
    )
    resolved = TeleopConfig(robot="quadrotor", predictor="ground-truth")
    resolved.resolved()
    assert resolved.cbf.d_c is None  # The config itself is not changed.


def test_a_small_d_c_is_refused_naming_both_unless_allowed():
    robot = make_robot("quadrotor")
    floor = robot.collision.bounding_radius() + robot.tracking_bound_m
    small = TeleopConfig(
        robot="quadrotor", predictor="ground-truth", cbf=CbfConfig(d_c=0.2, beta=None)
    )
    with pytest.raises(UserError, match=rf"d_c 0.2 m is below .*{floor:.3f} m"):
        small.validate()
    small.allow_small_d_c = True
    assert small.validate().resolved().cbf.d_c == 0.2
    args = parse_args(
        ["--robot", "quadrotor", "--predictor", "ground-truth", "--d-c", "0.2", "--allow-small-d-c"]
    )
    assert config_from_args(args).validate().resolved().cbf.d_c == 0.2


@pytest.mark.parametrize(
    "changes, message",
    [
        (
            {"robot": "quadrotor", "model": "double", "predictor": "ground-truth"},
            "robot 'quadrotor' has no top-level model",
        ),
        ({"model": "single3d"}, "robot 'single' has no top-level model 'single3d'"),
        ({"robot": "quadrotor", "predictor": "nerf"}, "predictor 'nerf' cannot protect robot"),
        ({"robot": "diff-drive", "controller": "density-cbf"}, "reasons with the planar models"),
        (
            {
                "robot": "quadrotor",
                "predictor": "ground-truth",
                "policy": "velocity-script",
                "script": [ScriptSegment(0, [1, 0, 0])],
            },
            r"have 4 \[forward, left, up, yaw\]",
        ),
        (
            {
                "robot": "quadrotor",
                "predictor": "ground-truth",
                "policy": "scripted",
                "script": [ScriptSegment(0, [1, 0, 0])],
            },
            r"'ratelimited3d' commands have 4 \[v_forward, v_left, v_up, yaw_rate\]",
        ),
    ],
)
def test_bad_robot_settings_are_one_line(changes, message):
    with pytest.raises(UserError, match=message):
        dataclasses.replace(TeleopConfig(), **changes).validate()


# ------------------------------------------------------------------------------------------
# Policies: the command's components are the model's.


def test_velocity_commands_of_the_3d_models():
    rate = RateLimitedVelocity3DModel()
    state = np.array([0.0, 0.0, 1.0, 0.5, 0.3, 0.0, 0.2])
    # A rate-limited model takes the velocity itself (its velocity slews to it)...
    np.testing.assert_allclose(
        velocity_tracking_command(rate, state, 0.5, 0.1, 0.2, up=-0.4), [0.5, 0.1, -0.4, 0.2]
    )
    # ...a double integrator the acceleration of the proportional law, vertical included.
    double = DoubleIntegrator3DModel()
    c, s = math.cos(0.5), math.sin(0.5)
    v_body = [c * 0.3, -s * 0.3, 0.2]
    expected = 2.0 * (np.array([0.5, 0.1, -0.4]) - v_body)
    np.testing.assert_allclose(
        velocity_tracking_command(double, state, 0.5, 0.1, 0.2, up=-0.4),
        np.append(expected, 0.2),
    )


def test_teleop_keys_r_and_f_climb_and_descend_a_model_that_climbs():
    model = RateLimitedVelocity3DModel()
    keyboard = ScriptedKeyboard(
        [ScriptSegment(0.0, [0, 0, 1, 0]), ScriptSegment(1.0, [1, 0, -1, 0])]
    )
    policy = TeleopPolicy(model, keyboard)
    assert ("Up (R)", "KeyR") in keyboard.buttons and ("Down (F)", "KeyF") in keyboard.buttons
    intents = {}
    for k in range(18):  # Polled every tick, as the diagram does.
        keyboard.now = 0.1 * k
        intents[k] = policy.desired_velocity(0.1 * k)
    np.testing.assert_allclose(intents[2], [0.0, 0.0, 0.5, 0.0])
    # R's last repeat (before 1 s) has stopped acting by 1.7 s (0.6 s hold).
    np.testing.assert_allclose(intents[17], [0.5, 0.0, -0.5, 0.0])
    planar = TeleopPolicy(
        make_robot("single").model, ScriptedKeyboard([ScriptSegment(0, [1, 0, 0])])
    )
    assert planar.desired_velocity(0.0).shape == (3,)  # No climb keys on a planar robot.


# ------------------------------------------------------------------------------------------
# The collision body swept along sampled poses.


def _wall_mesh(x=1.0):
    """A large wall x = `x` facing -x."""
    v = np.array([[x, -10, -10], [x, 10, -10], [x, 10, 10], [x, -10, 10]], float)
    return MeshDistance(v, np.array([[0, 1, 2], [0, 2, 3]]))


def test_a_body_of_spheres_is_swept_sphere_by_sphere():
    mesh = _wall_mesh(1.0)
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 0.3, 0.6]  # Towards the wall, 0.4 m from it at the end.
    yaw = np.pi / 2  # The last pose turned: the rotor at +x in the body points along +y.
    poses[2, :2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    spheres = [((0.0, 0.0, 0.0), 0.1), ((0.25, 0.0, 0.0), 0.1)]
    check = swept_body_check(mesh, poses, spheres)
    # The rotor reaches x = 0.55 + 0.1 at the second pose; the last pose turns it away.
    rotor = swept_check(mesh, poses[:, :3, :3] @ np.array([0.25, 0, 0]) + poses[:, :3, 3], 0.1)
    hub = swept_check(mesh, poses[:, :3, 3], 0.1)
    assert check.min_clearance == pytest.approx(min(rotor.min_clearance, hub.min_clearance))
    np.testing.assert_allclose(check.min_clearance, 1.0 - 0.6 - 0.1, atol=1e-9)  # The hub.
    assert not check.collided
    spheres[1] = ((0.35, 0.0, 0.0), 0.1)  # A longer arm: at the second pose 0.65 + 0.1 < 1...
    poses[1, 0, 3] = 0.58  # ...moved on: 0.93 + 0.1 > 1, a collision at pose 1.
    check = swept_body_check(mesh, poses, spheres)
    assert check.collided and check.first_collision_index == 0  # On the segment 0 -> 1.


# ------------------------------------------------------------------------------------------
# The station takes a robot.


def test_a_quadrotor_station_flies_its_cameras_with_it(box_room):
    """The quadrotor's station: its ports, `initialize` at the start, and the rig on its level
    mount seeing the room move as it climbs."""
    rig = make_rig("cube6")
    up = next(i for i, c in enumerate(rig.cameras) if c.name == "up")
    cameras = {f"cam_{c.name}": c.camera for c in rig.cameras}
    mounts = {f"cam_{c.name}": c.X_BC() for c in rig.cameras}
    start = np.array([0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0])
    robot = make_robot("quadrotor")
    station = MakeRoomStation(load_scene(box_room), robot, None, cameras, start, mounts=mounts)
    assert station.robot is robot and station.model.name == "ratelimited3d"
    assert station.GetInputPort("command").size() == 4
    assert station.GetOutputPort("state").size() == 7
    assert station.GetOutputPort("full_state").size() == 12
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    station.initialize(context)
    station.GetInputPort("command").FixValue(context, [0.0, 0.0, 0.5, 0.0])
    np.testing.assert_allclose(station.GetOutputPort("full_state").Eval(context)[:3], start[:3])
    name = f"cam_{rig.cameras[up].name}"
    before = np.nanmin(np.asarray(station.GetOutputPort(f"{name}.depth_image").Eval(context).data))
    simulator.AdvanceTo(1.0)
    full = station.GetOutputPort("full_state").Eval(context)
    state = station.GetOutputPort("state").Eval(context)
    assert 0.3 < full[2] - start[2] < 0.5  # Climbing at up to 0.5 m/s.
    # `state` is the model's x_{k+1}: the reference's position at the next tick, 0.5 m/s on.
    assert 0.0 < state[2] - full[2] < 0.5 * 0.1 + 0.06
    assert 0.0 < station.GetOutputPort("tracking_error").Eval(context)[0] < 0.06  # The bound.
    after = np.nanmin(np.asarray(station.GetOutputPort(f"{name}.depth_image").Eval(context).data))
    # The up camera, level whatever the body's tilt, sees the ceiling come nearer by the climb.
    np.testing.assert_allclose(before - after, full[2] - start[2], atol=0.02)
    X_WB = station.GetOutputPort("body_pose").Eval(context)
    np.testing.assert_allclose(X_WB.translation(), full[:3], atol=1e-12)


def test_a_planar_station_is_its_plant(box_room):
    station = MakeRoomStation(load_scene(box_room), "double", cameras={"a": cbf_camera_config()})
    assert station.robot.plant_is_model and station.model.name == "double"
    context = station.CreateDefaultContext()
    station.initialize(context, [1.0, 0.0, 0.5, 0.2, 0.3, 0.0])
    np.testing.assert_allclose(
        station.GetOutputPort("state").Eval(context), [1.0, 0.0, 0.5, 0.2, 0.3, 0.0]
    )
    assert station.GetOutputPort("tracking_error").Eval(context)[0] == 0.0


# ------------------------------------------------------------------------------------------
# The whole loop.


@pytest.mark.slow
def test_the_quadrotor_flown_at_a_wall_logs_its_body_and_stops_short(tmp_path):
    """Headless, ground truth, full speed at the wall the Room1 start faces: log.csv has the
    true body pose and tracking error, metrics.json the robot and the d_c used; the true
    collision body, swept along its 100 Hz trajectory, never touches the room."""
    from nerfcbf_drake.evaluation.metrics import read_log
    from nerfcbf_drake.sim.episode import run_episode

    config = TeleopConfig(
        robot="quadrotor",
        policy="forward",
        predictor="ground-truth",
        duration=4.0,
        headless=True,
        out=str(tmp_path),
    )
    config.cbf.step_budget_ms = 3.6e6
    metrics, systems = run_episode(config)
    log = read_log(tmp_path / "log.csv")
    for column in ("x", "z", "vz", "vel_z", "body_roll", "body_pitch", "tracking_error"):
        assert column in log, column
    assert metrics["robot"] == "quadrotor" and metrics["dynamics"] == "ratelimited3d"
    assert metrics["d_c"] == make_robot("quadrotor").default_d_c
    described = metrics["robot_description"]["collision_body"]
    assert len(described["spheres"]) == 5
    assert metrics["tracking_error_max_m"] == pytest.approx(float(np.max(log["tracking_error"])))
    trajectory = systems.body_trajectory
    assert len(trajectory.times) >= 10 * len(log["t"])  # 100 Hz, finer than the ticks.
    assert not metrics["collided"] and metrics["min_true_clearance_m"] > 0.0
    body = np.stack([log["body_x"], log["body_y"], log["body_z"]], axis=1)
    distance = systems.evaluator.mesh_distance.distance(body[-1:])[0]
    assert distance <= metrics["d_c"] + 0.15  # Stopped short of the wall, not far away.
    assert np.max(log["y"]) - log["y"][0] > 1.5  # It flew most of the way first.


@pytest.mark.slow
@pytest.mark.parametrize("case", ["floor", "ceiling"])
def test_the_quadrotor_sent_at_the_floor_or_ceiling_stops_short(case):
    from nerfcbf_drake.experiments.worst_cases import run_case

    config = TeleopConfig(robot="quadrotor", predictor="ground-truth")
    config.cbf.step_budget_ms = 3.6e6
    result = run_case(config, case, speed=1.0, duration=4.0)
    assert result.command[2] == (1.0 if case == "ceiling" else -1.0)
    assert not result.collided and result.min_body_clearance_m > 0.0
    assert result.final_distance_m <= result.d_c + 0.15 and result.passed


def test_meshcat_draws_the_quadrotor_and_its_rig(box_room):
    """The teleop diagram of the quadrotor in Meshcat: its shapes (SceneGraph source
    `quadrotor`), one frustum per cube6 camera, and the R / F buttons."""

    from nerfcbf_drake.sim import visualization as viz
    from nerfcbf_drake.sim.diagram import build_teleop_diagram, create_context

    meshcat = loopback_meshcat()
    config = TeleopConfig(
        robot="quadrotor",
        policy="teleop",
        scene=str(box_room),
        start=[0.0, 0.0, 1.2, 0.0],
        predictor="ground-truth",
    )
    diagram, systems = build_teleop_diagram(config, meshcat=meshcat)
    Simulator(diagram, create_context(diagram, systems)).AdvanceTo(0.25)
    assert meshcat.HasPath("/drake/visualizer/quadrotor_body/hub")  # Its drawn shapes.
    for name in ("frustum", "frustum_up", "frustum_down"):
        assert meshcat.HasPath(f"{viz.VIEW_PATH}/robot/{name}/lines"), name
    assert meshcat.GetButtonClicks("Up (R)") == 0 and meshcat.GetButtonClicks("Down (F)") == 0
