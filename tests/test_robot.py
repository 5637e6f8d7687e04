"""The robot abstraction: the registry, the planar robots (plant = model, every port as the
planar plant's), the tracked robots' ports and frames behind the station's names, the
collision body and the default d_c derived from the committed tracking measurement."""

import dataclasses
import math

import numpy as np
import pytest
from pydrake.geometry import SceneGraph
from pydrake.math import RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.robots import quadrotor
from nerfcbf_drake.robots.dynamics import PlantLimits, make_model
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.robots.robot import (
    BASE_CLEARANCE_M,
    ROBOT_NAMES,
    ROBOT_SPECS,
    BodySphere,
    CollisionBody,
    make_robot,
    run_commands,
)
from nerfcbf_drake.robots.tracking import TrackingTable
from nerfcbf_drake.safety.cbf import CbfConfig


def test_registry_names_models_and_errors():
    assert set(ROBOT_NAMES) == {"single", "double", "dubins", "quadrotor", "diff-drive"}
    for name, spec in ROBOT_SPECS.items():
        robot = make_robot(name)
        assert robot.name == name and robot.model.name == spec.default_model
        for model in spec.models:
            assert make_robot(name, model).model.name == model
    assert make_robot("quadrotor").model.name == "ratelimited3d"
    assert make_robot("quadrotor").model.can_climb
    with pytest.raises(UserError, match="unknown robot 'boat'"):
        make_robot("boat")
    with pytest.raises(UserError, match="robot 'diff-drive' has no top-level model 'single3d'"):
        make_robot("diff-drive", "single3d")


@pytest.mark.parametrize("name", ["single", "double", "dubins"])
def test_planar_robots_keep_d_c_and_step_their_model_exactly(name):
    robot = make_robot(name)
    assert robot.plant_is_model and robot.tracking_bound_m == 0.0
    # Today's d_c = 0.1 m for the 5 cm sphere: what BASE_CLEARANCE_M was derived from.
    assert robot.collision.bounding_radius() == BODY_RADIUS
    assert robot.default_d_c == CbfConfig().d_c == BODY_RADIUS + BASE_CLEARANCE_M
    model = make_model(name)
    command = {"single": [0.5, 0.2, 0.3], "double": [1.0, -0.5, 0.3], "dubins": [0.7, 0.4]}[name]
    start = np.zeros(model.state_size)
    start[:4] = [0.5, -1.0, 0.4, 0.3]
    run = run_commands(robot, np.tile(command, (10, 1)), start)
    x = start
    for _ in range(10):
        x = model.step(x, command, 0.1)[0]
    # The state port at the end of the last period: x_10, the model stepped 10 times.
    np.testing.assert_allclose(run["state"][-1], x, atol=1e-12)
    np.testing.assert_allclose(run["tracking_error"], 0.0)


def test_tracked_robots_derive_d_c_from_the_committed_measurement():
    table = TrackingTable.load()
    for name in ("quadrotor", "diff-drive"):
        for model in ROBOT_SPECS[name].models:
            robot = make_robot(name, model)
            bound = table.bound_m(name, robot.model)
            assert robot.tracking_bound_m == bound > 0.0
            total = robot.collision.bounding_radius() + bound + BASE_CLEARANCE_M
            assert total <= robot.default_d_c < total + 0.01 + 1e-12
            assert round(robot.default_d_c * 100) == pytest.approx(robot.default_d_c * 100)
    # Limits nobody measured: refused with the command that measures them.
    with pytest.raises(UserError, match="measure_tracking --robot quadrotor --model single3d"):
        make_robot("quadrotor", "single3d", PlantLimits(max_speed=0.7)).default_d_c


def test_d_c_below_the_body_and_tracking_bound_is_refused_in_one_line():
    robot = make_robot("quadrotor", "single3d")
    floor = robot.collision.bounding_radius() + robot.tracking_bound_m
    assert robot.check_d_c(robot.default_d_c) == robot.default_d_c
    with pytest.raises(UserError) as info:
        robot.check_d_c(0.1)
    message = str(info.value)
    assert "\n" not in message and "0.1" in message and f"{floor:.3f}" in message
    assert "--allow-small-d-c" in message
    assert robot.check_d_c(0.1, allow_small=True) == 0.1
    # The single integrator at 1 m/s costs the quadrotor ~0.5 m more than the rate-limited
    # velocity model (its reversals cannot be followed).
    assert make_robot("quadrotor").default_d_c < robot.default_d_c - 0.3


def test_collision_body_spheres_hold_the_quadrotors_drawn_shapes():
    robot = make_robot("quadrotor")
    body = robot.collision
    params = robot.params
    np.testing.assert_allclose(
        body.bounding_radius(),
        math.hypot(params.arm, quadrotor.ROTOR_HEIGHT)
        + math.hypot(quadrotor.ROTOR_RADIUS, quadrotor.ROTOR_THICKNESS / 2),
    )
    # Points of the drawn geometry: hub corners, arm edges, the rotor discs' rims.
    hx, hy, hz = quadrotor.HUB_HALF_SIZE
    w, t = quadrotor.ARM_HALF_SECTION
    points = [[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    for s in np.linspace(-params.arm, params.arm, 41):
        for dw in (-w, w):
            for dt in (-t, t):
                points += [[s, dw, dt], [dw, s, dt]]
    for c in quadrotor.rotor_positions(params):
        for a in np.linspace(0, 2 * np.pi, 37):
            for dz in (-0.5, 0.5):
                rim = [np.cos(a) * quadrotor.ROTOR_RADIUS, np.sin(a) * quadrotor.ROTOR_RADIUS]
                points.append([c[0] + rim[0], c[1] + rim[1], c[2] + dz * quadrotor.ROTOR_THICKNESS])
    points = np.asarray(points)
    centres = np.array([s.centre for s in body.spheres])
    radii = np.array([s.radius for s in body.spheres])
    inside = np.linalg.norm(points[:, None, :] - centres[None], axis=-1) <= radii[None] + 1e-12
    assert inside.any(axis=1).all()


def test_collision_body_world_centres_and_clearance():
    body = CollisionBody((BodySphere((0.2, 0.0, 0.0), 0.05), BodySphere((0.0, 0.0, 0.0), 0.1)))
    X = np.eye(4)
    X[:3, :3] = RollPitchYaw(0.0, 0.0, np.pi / 2).ToRotationMatrix().matrix()
    X[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(body.centres_world(X)[0], [[1.0, 2.2, 3.0], [1.0, 2.0, 3.0]])

    def floor(points):  # distance to the plane z = 2.9
        return points[:, 2] - 2.9

    np.testing.assert_allclose(body.clearance(floor, X), [0.0], atol=1e-12)
    d = body.to_dict()
    assert d["bounding_radius_m"] == pytest.approx(0.25) and len(d["spheres"]) == 2


def _station(robot_name, start):
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    robot = make_robot(robot_name)
    ports = robot.add_to_builder(builder, scene_graph, start)
    command = np.zeros(robot.model.command_size)
    source = builder.AddSystem(ConstantVectorSource(command))
    builder.Connect(source.get_output_port(), ports.command)
    diagram = builder.Build()
    return robot, ports, scene_graph, diagram


@pytest.mark.parametrize("name", ["quadrotor", "diff-drive", "single"])
def test_station_ports_frames_and_restart(name):
    robot = make_robot(name)
    start = np.zeros(robot.model.state_size)
    start[:4] = [1.0, -0.5, 1.2, 0.7]
    robot, ports, scene_graph, diagram = _station(name, start)
    assert ports.command.size() == robot.model.command_size
    assert ports.state.size() == robot.model.state_size
    assert ports.tracking_error.size() == 1
    context = diagram.CreateDefaultContext()
    ports.initialize(context)
    np.testing.assert_allclose(
        ports.state.Eval(ports.state.get_system().GetMyContextFromRoot(context)), start
    )
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    X_WM = query.GetPoseInWorld(ports.camera_frame_id)
    np.testing.assert_allclose(X_WM.translation(), start[:3], atol=1e-12)
    np.testing.assert_allclose(RollPitchYaw(X_WM.rotation()).vector(), [0, 0, 0.7], atol=1e-12)
    error = ports.tracking_error.Eval(
        ports.tracking_error.get_system().GetMyContextFromRoot(context)
    )
    np.testing.assert_allclose(error, [0.0], atol=1e-12)
    moved = start.copy()
    moved[:3] += [0.5, 0.5, 0.5]
    ports.set_state(context, moved)
    body = ports.body_pose.Eval(ports.body_pose.get_system().GetMyContextFromRoot(context))
    np.testing.assert_allclose(body.translation(), moved[:3], atol=1e-12)


def test_quadrotor_station_hovers_with_a_level_camera_mount_while_the_body_tilts():
    start = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    robot, ports, scene_graph, diagram = _station("quadrotor", start)
    simulator = Simulator(diagram)
    ports.initialize(simulator.get_mutable_context())
    simulator.AdvanceTo(0.5)
    context = simulator.get_context()
    full = ports.full_state.Eval(ports.full_state.get_system().GetMyContextFromRoot(context))
    np.testing.assert_allclose(full[:3], start[:3], atol=1e-9)
    # Tilt the body: the camera mount stays level at the body's position and heading.
    plant_context = ports.full_state.get_system().GetMyMutableContextFromRoot(
        simulator.get_mutable_context()
    )
    tilted = full.copy()
    tilted[3:6] = [0.3, -0.2, 0.4]
    plant_context.SetContinuousState(tilted)
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    np.testing.assert_allclose(
        RollPitchYaw(query.GetPoseInWorld(ports.camera_frame_id).rotation()).vector(),
        [0.0, 0.0, 0.4],
        atol=1e-12,
    )


def test_cameras_on_the_quadrotors_mount_see_the_room_level_whatever_the_attitude(box_room):
    """RgbdSensors on `camera_frame_id` with cube6's mounts, in the box room (x in [-3, 3],
    z in [0, 2.5]): from (0.5, 0, 1) the front camera's centre pixel reads the +x wall 2.5 m
    away, the up camera the ceiling 1.5 m up, the down camera the floor 1 m down, and so they
    do with the body rolled and pitched (the mount is level)."""
    from pydrake.systems.sensors import RgbdSensor

    from nerfcbf_drake.scenes.scene import add_scene_geometry, load_scene
    from nerfcbf_drake.sensing.drake_render import add_renderer
    from nerfcbf_drake.sensing.rig import make_rig

    builder = DiagramBuilder()
    scene_graph = SceneGraph()
    builder.AddSystem(scene_graph)
    add_renderer(scene_graph)
    add_scene_geometry(scene_graph, load_scene(box_room))
    robot = make_robot("quadrotor")
    start = np.array([0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    ports = robot.add_to_builder(builder, scene_graph, start)
    source = ConstantVectorSource(np.zeros(4))
    builder.AddSystem(source)
    builder.Connect(source.get_output_port(), ports.command)
    rig = make_rig("cube6")
    small = dataclasses.replace(rig.camera, width=21, height=21, fx=10.0, fy=10.0, cx=10.5, cy=10.5)
    sensors = {}
    for camera in rig.cameras:
        if camera.name in ("front", "up", "down"):
            sensor = RgbdSensor(
                ports.camera_frame_id,
                camera.X_BC(),
                small.color_camera(),
                small.depth_camera(),
            )
            builder.AddSystem(sensor)
            builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
            sensors[camera.name] = sensor
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    ports.initialize(context)
    plant = ports.full_state.get_system()
    for attitude in ([0.0, 0.0], [0.35, -0.25]):
        x = plant.GetMyContextFromRoot(context).get_continuous_state_vector().CopyToVector()
        x[3:5] = attitude
        plant.GetMyMutableContextFromRoot(context).SetContinuousState(x)
        for name, expected in (("front", 2.5), ("up", 1.5), ("down", 1.0)):
            sensor = sensors[name]
            image = sensor.depth_image_32F_output_port().Eval(sensor.GetMyContextFromRoot(context))
            np.testing.assert_allclose(np.asarray(image.data)[10, 10, 0], expected, rtol=1e-4)
