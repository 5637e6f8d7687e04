"""NerfSlam as a Drake system in isolation, and the whole diagram with NeRF foresight."""

import numpy as np
import pytest
from box_rooms import small_box_map, small_box_scene
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from diagrams.room1_teleop import config_from_args, parse_args
from nerfcbf_drake.nerf.checkpoint import load_map, save_map
from nerfcbf_drake.nerf.predictor import NerfPredictor
from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.sim.episode import run_episode
from nerfcbf_drake.slam.core import NerfSlamCore
from nerfcbf_drake.slam.system import NerfSlam, planar_pose_from_X_WC
from nerfcbf_drake.timing import CONTROL_PERIOD_S

TRUE_START = np.array([-0.8, -0.6, 1.0, 0.6])


def images(renderer, pose):
    X = planar_poses_to_X_WC(np.asarray(pose)[None])
    depth, color = renderer.render_depth(X)[0], renderer.render_color(X)[0]
    d = ImageDepth32F(depth.shape[1], depth.shape[0])
    d.mutable_data[:] = depth[:, :, None]
    c = ImageRgba8U(color.shape[1], color.shape[0])
    c.mutable_data[:, :, :3] = color
    c.mutable_data[:, :, 3] = 255
    return AbstractValue.Make(c), AbstractValue.Make(d)


@pytest.fixture(scope="module")
def box():
    camera = cbf_camera_config()
    return small_box_map(), SceneRenderer(small_box_scene(), camera), camera


def test_planar_pose_round_trip():
    pose = np.array([1.0, -2.0, 0.3, 2.5])
    np.testing.assert_allclose(planar_pose_from_X_WC(planar_poses_to_X_WC(pose[None])[0]), pose)


def test_ports_and_tracking_with_the_motion_model(box):
    nerf_map, renderer, camera = box
    model = make_model("single")
    # The estimate starts 3 cm and 2 degrees off; tracking pulls it onto the true pose.
    start_guess = TRUE_START + np.array([0.03, -0.03, 0.0, 0.035])
    system = NerfSlam(model, NerfSlamCore(nerf_map, camera), start_guess, mapping="off")
    assert system.GetInputPort("applied_command").size() == 3
    assert system.GetOutputPort("state_estimate").size() == 4
    assert [system.get_output_port(i).get_name() for i in range(system.num_output_ports())] == [
        "state_estimate",
        "frame_state_estimate",
        "tracking_ok",
        "tracking_health",
        "timing",
    ]
    context = system.CreateDefaultContext()
    color, depth = images(renderer, TRUE_START)
    system.GetInputPort("color_image").FixValue(context, color)
    system.GetInputPort("depth_image").FixValue(context, depth)
    command = np.array([0.5, 0.0, 0.3])
    system.GetInputPort("applied_command").FixValue(context, command)
    simulator = Simulator(system, context)
    simulator.AdvanceTo(0.5 * CONTROL_PERIOD_S)
    estimate = system.GetOutputPort("state_estimate").Eval(context)
    assert np.linalg.norm(estimate[:2] - TRUE_START[:2]) < 0.01
    assert abs(estimate[3] - TRUE_START[3]) < np.radians(0.5)
    # Next tick: the robot moved by the command; the guess comes from the motion model.
    moved = model.step(TRUE_START, command, CONTROL_PERIOD_S)[0]
    color, depth = images(renderer, moved)
    system.GetInputPort("color_image").FixValue(context, color)
    system.GetInputPort("depth_image").FixValue(context, depth)
    simulator.AdvanceTo(1.5 * CONTROL_PERIOD_S)
    estimate = system.GetOutputPort("state_estimate").Eval(context)
    assert np.linalg.norm(estimate[:2] - moved[:2]) < 0.01
    assert abs(estimate[3] - moved[3]) < np.radians(0.5)
    assert len(system.update_ms) == 2


def test_inline_mapping_updates_the_map_the_predictor_renders(box, tmp_path):
    """The predictor sees online mapping through the map object they share, not a port: a
    keyframe commits a new snapshot, and the predictor's next render comes from it."""
    nerf_map = load_map(save_map(box[0], tmp_path / "box_map.pt"))  # A copy: box[0] is shared.
    _, renderer, camera = box
    predictor = NerfPredictor(nerf_map, camera)
    system = NerfSlam(
        make_model("single"), NerfSlamCore(nerf_map, camera), TRUE_START, mapping="inline"
    )
    X = planar_poses_to_X_WC(np.array([TRUE_START, TRUE_START + [0.2, 0.1, 0.0, -0.4]]))
    before, version = predictor.predict_depth(X), nerf_map.version
    context = system.CreateDefaultContext()
    color, depth = images(renderer, TRUE_START)
    system.GetInputPort("color_image").FixValue(context, color)
    system.GetInputPort("depth_image").FixValue(context, depth)
    system.GetInputPort("applied_command").FixValue(context, np.zeros(3))
    Simulator(system, context).AdvanceTo(0.5 * CONTROL_PERIOD_S)
    assert system.core.keyframe_count == 1  # The first frame is a keyframe...
    assert nerf_map.version == version + 1  # ...fused and refined inline, then committed.
    after = predictor.predict_depth(X)
    assert after.shape == before.shape and not np.array_equal(after, before)


def test_bad_arguments_are_named(box):
    nerf_map, _, camera = box
    core = NerfSlamCore(nerf_map, camera)
    with pytest.raises(ValueError, match="mapping mode"):
        NerfSlam(make_model("single"), core, TRUE_START, mapping="sometimes")
    with pytest.raises(ValueError, match="initial state must have 6"):
        NerfSlam(make_model("double"), core, TRUE_START)


@pytest.mark.slow
def test_headless_run_with_nerf_foresight_and_live_tracking():
    config = config_from_args(
        parse_args(["--headless", "--predictor", "nerf", "--policy", "forward", "--duration", "3"])
    )
    config.mapping = "inline"  # Deterministic for the test.
    metrics, systems = run_episode(config)
    assert systems.slam is not None and metrics["predictor"] == "nerf"
    assert metrics["steps"] == 30 and not metrics["collided"]
    # The filter ran on the tracked pose: it is close to, but not exactly, the truth.
    assert 0.0 < metrics["tracking_ate_rmse_m"] < 0.03
    # The filter first acts where h_next <= alpha h_now stops admitting the step: at true
    # depth d_c + (v dt + margin) / (1 - alpha), 0.52 m at 1 m/s with the shipped map's
    # calibration-conditional margin of 10.9 cm (above the 0.5 m "far" of the metric), so
    # no intervention while the truth is beyond 0.8 m.
    table = systems.logger.table()
    assert not np.any(table["intervened"][table["true_min_depth"] > 0.8] > 0.5)


def test_rig_cameras_are_mapped_at_the_tracked_pose_times_their_mount(box):
    """With a rig, each keyframe of the tracked (front) camera adds one keyframe per further
    camera at the tracked pose times that camera's mount, with that camera's own images."""
    from nerfcbf_drake.sensing.rig import make_rig
    from nerfcbf_drake.slam.core import MappingConfig

    nerf_map, renderer, camera = box
    rig = make_rig("ring4")
    X_BC0 = rig.cameras[0].X_BC()
    mounts = [(c.name, X_BC0.inverse().multiply(c.X_BC()).GetAsMatrix4()) for c in rig.cameras[1:]]
    # No fusion and no refinement: the module's shared map stays as it is.
    core = NerfSlamCore(
        nerf_map, camera, mapping=MappingConfig(fuse_keyframes=False, iterations_per_call=0)
    )
    system = NerfSlam(make_model("single"), core, TRUE_START, mapping="thread", rig_mounts=mounts)
    names = [system.get_input_port(i).get_name() for i in range(system.num_input_ports())]
    assert names[3:] == [
        "frame_time",
        "color_image_left",
        "depth_image_left",
        "frame_time_left",
        "color_image_back",
        "depth_image_back",
        "frame_time_back",
        "color_image_right",
        "depth_image_right",
        "frame_time_right",
    ]
    context = system.CreateDefaultContext()
    color, depth = images(renderer, TRUE_START)
    system.GetInputPort("color_image").FixValue(context, color)
    system.GetInputPort("depth_image").FixValue(context, depth)
    X_rig = rig.X_WC(TRUE_START[None])[0]
    for k, c in enumerate(rig.cameras[1:], start=1):
        d = renderer.render_depth(X_rig[k][None])[0]
        image = ImageDepth32F(d.shape[1], d.shape[0])
        image.mutable_data[:] = d[:, :, None]
        system.GetInputPort(f"depth_image_{c.name}").FixValue(context, AbstractValue.Make(image))
        system.GetInputPort(f"color_image_{c.name}").FixValue(context, color)
    system.GetInputPort("applied_command").FixValue(context, np.zeros(3))
    try:
        Simulator(system, context).AdvanceTo(0.5 * CONTROL_PERIOD_S)  # The first tick.
    finally:
        system.stop()
    assert core.keyframe_count == 4
    poses = core._keyframes.poses.cpu().numpy().astype(np.float64)
    np.testing.assert_allclose(
        np.linalg.inv(poses[0]) @ poses[1:], np.stack([X for _, X in mounts]), atol=1e-5
    )
    np.testing.assert_allclose(
        core._keyframes.depth[2].cpu().numpy().reshape(camera.shape),
        renderer.render_depth(X_rig[2][None])[0],
        atol=1e-6,
    )


def _forget_half(nerf_map):
    """A copy of the map that never observed x > 0 (as a build that explored only the other
    half): those vertices unobserved, at the fusion prior (+truncation)."""
    import copy

    import torch

    from nerfcbf_drake.nerf.map import NerfMap

    field = copy.deepcopy(nerf_map.field)
    unseen = field.vertex_points()[..., 0] > 0.0
    with torch.no_grad():
        field.sdf[0, 0][unseen] = field.config.truncation
    return NerfMap(
        field,
        scene=nerf_map.scene,
        metadata=dict(nerf_map.metadata),
        observed=nerf_map.observed & ~unseen,
    )


@pytest.mark.parametrize("start_x", [1.2, -1.2])
def test_a_start_in_space_the_map_never_observed_starts_the_map_from_its_first_frame(box, start_x):
    """Facing a wall in the half of the box the map never observed, no frame is ever verified
    (every view reaches beyond the mapped space) and tracking would brake the robot for good.
    The first frame instead starts the map at the given start pose, as a SLAM system
    initialises: it is fused (the wall ahead becomes observed, at its true depth) and the
    following frames track and verify against it. A start in the observed half is tracked
    as before, with no bootstrap."""
    nerf_map, renderer, camera = box
    forgot = _forget_half(nerf_map)
    start = np.array([start_x, 0.0, 1.0, 0.0 if start_x > 0 else np.pi])  # Facing a wall.
    X = planar_poses_to_X_WC(start[None])[0]
    system = NerfSlam(make_model("single"), NerfSlamCore(forgot, camera), start, mapping="inline")
    color, depth = images(renderer, start)
    assert system.unmapped_view(depth.get_value().data[:, :, 0], X) == (start_x > 0)
    context = system.CreateDefaultContext()
    system.GetInputPort("color_image").FixValue(context, color)
    system.GetInputPort("depth_image").FixValue(context, depth)
    system.GetInputPort("applied_command").FixValue(context, np.zeros(3))
    version = forgot.version
    simulator = Simulator(system, context)
    simulator.AdvanceTo(4.5 * CONTROL_PERIOD_S)
    assert system.bootstrapped == (start_x > 0)
    ok = system.GetOutputPort("tracking_ok").Eval(context)[0]
    assert ok == 1.0
    rows = np.array(system.health_rows)
    assert rows[:, 1].all()  # Every frame passed (frame_ok), none unverified.
    estimate = system.GetOutputPort("state_estimate").Eval(context)
    assert np.linalg.norm(estimate[:2] - start[:2]) < 0.02
    if start_x > 0:
        assert forgot.version > version
        # The wall ahead (x = 2 m) is mapped now, where it is.
        true = depth.get_value().data[:, :, 0]
        mapped = forgot.render_depth(X[None], camera)[0]
        centre = np.isfinite(true) & np.isfinite(mapped)
        assert centre.mean() > 0.5
        assert np.median(np.abs(mapped[centre] - true[centre])) < 0.05


def test_a_blank_first_frame_defers_the_bootstrap_to_the_first_trackable_one(box):
    """A sensor starting up (a blank first frame: no returns) does not use up the start: the
    first frame that can be tracked, while the robot is still at its start, starts the map
    there."""
    nerf_map, renderer, camera = box
    forgot = _forget_half(nerf_map)
    start = np.array([1.2, 0.0, 1.0, 0.0])
    system = NerfSlam(make_model("single"), NerfSlamCore(forgot, camera), start, mapping="inline")
    context = system.CreateDefaultContext()
    color, depth = images(renderer, start)
    blank = ImageDepth32F(camera.width, camera.height)
    blank.mutable_data[:] = 0.0  # "No data" everywhere.
    system.GetInputPort("color_image").FixValue(context, color)
    system.GetInputPort("depth_image").FixValue(context, AbstractValue.Make(blank))
    system.GetInputPort("applied_command").FixValue(context, np.zeros(3))
    simulator = Simulator(system, context)
    simulator.AdvanceTo(0.5 * CONTROL_PERIOD_S)
    assert not system.bootstrapped
    system.GetInputPort("depth_image").FixValue(context, depth)
    simulator.AdvanceTo(5.5 * CONTROL_PERIOD_S)
    assert system.bootstrapped
    assert system.GetOutputPort("tracking_ok").Eval(context)[0] == 1.0
    estimate = system.GetOutputPort("state_estimate").Eval(context)
    assert np.linalg.norm(estimate[:2] - start[:2]) < 0.02


def test_a_tracked_camera_that_sees_nothing_hands_tracking_to_a_rig_camera_that_does(box):
    """Facing out of the world (every pixel +inf: nothing in range), the tracked camera's
    frame cannot be aligned; the rig camera with the most returns at that tick is tracked
    instead, through its mount, and the estimate is verified; without such a camera the
    motion model carries it, unverified."""
    nerf_map, renderer, camera = box
    model = make_model("single")
    start_guess = TRUE_START + np.array([0.03, -0.03, 0.0, 0.035])
    X_front = planar_poses_to_X_WC(TRUE_START[None])[0]
    back = TRUE_START + np.array([0.0, 0.0, 0.0, np.pi])
    X_C0C1 = np.linalg.inv(X_front) @ planar_poses_to_X_WC(back[None])[0]
    nothing = ImageDepth32F(camera.width, camera.height)
    nothing.mutable_data[:] = np.inf
    color, _ = images(renderer, TRUE_START)
    estimates = {}
    for mounts in ([], [("back", X_C0C1)]):
        system = NerfSlam(
            model, NerfSlamCore(nerf_map, camera), start_guess, mapping="off", rig_mounts=mounts
        )
        context = system.CreateDefaultContext()
        system.GetInputPort("color_image").FixValue(context, color)
        system.GetInputPort("depth_image").FixValue(context, AbstractValue.Make(nothing))
        if mounts:
            back_color, back_depth = images(renderer, back)
            system.GetInputPort("color_image_back").FixValue(context, back_color)
            system.GetInputPort("depth_image_back").FixValue(context, back_depth)
        system.GetInputPort("applied_command").FixValue(context, np.zeros(3))
        Simulator(system, context).AdvanceTo(0.5 * CONTROL_PERIOD_S)
        estimates[len(mounts)] = system.GetOutputPort("state_estimate").Eval(context).copy()
        health = system.health_rows[-1]
        if mounts:
            assert system.tracking_camera == "back"
            assert system.GetOutputPort("tracking_ok").Eval(context)[0] == 1.0
            assert health[-4] == 0.0  # Verified.
        else:
            assert system.tracking_camera is None and health[-4] == 1.0  # Unverified.
    np.testing.assert_allclose(estimates[0][:4], start_guess, atol=1e-9)  # The motion model.
    assert np.linalg.norm(estimates[1][:2] - TRUE_START[:2]) < 0.01  # Tracked from behind.
    assert abs(estimates[1][3] - TRUE_START[3]) < np.radians(0.5)
