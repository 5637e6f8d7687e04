"""Camera rigs: coverage of every motion direction, the rig barrier (range, observation cap,
crossing check, unobserved directions), rig foresight and the rig filter system."""

import dataclasses
import math

import numpy as np
import pytest
from conftest import ConstantDepthPredictor, WallPredictor

from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.safety.cbf import CbfConfig, VisualCbf
from nerfcbf_drake.safety.rig_barrier import RigBarrier, RigVisualCbf
from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
from nerfcbf_drake.sensing.rig import (
    RIG_NAMES,
    CameraRig,
    make_rig,
    range_factors,
    vertical_coverage_deg,
)

D_C = CbfConfig().d_c


def _seen_by_some_camera(rig, points_B):
    """(P,) True where a body-frame point projects inside some rig camera's image."""
    seen = np.zeros(len(points_B), dtype=bool)
    for X in rig.X_BC_matrices():
        p = (points_B - X[:3, 3]) @ X[:3, :3]  # R_CB (p - p_BC).
        cam = rig.camera
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * p[:, 0] / p[:, 2] + cam.cx
            v = cam.fy * p[:, 1] / p[:, 2] + cam.cy
        seen |= (p[:, 2] > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return seen


def _motion_directions(dynamics, n=1441):
    """Body-frame unit directions of the first step the plant can take from rest (the double
    integrator: the direction of its velocity after one step), sampled densely over commands."""
    model = make_model(dynamics)
    a = np.linspace(-np.pi, np.pi, n)
    if dynamics == "dubins":
        v = model.limits.max_speed * np.concatenate([np.ones(n), -np.ones(n)])
        w = model.limits.max_yaw_rate * np.concatenate([np.sin(a), np.sin(a)])
        commands = np.stack([v, w], axis=1)
    else:
        scale = (
            model.limits.max_acceleration if model.has_velocity_state else model.limits.max_speed
        )
        commands = np.stack([scale * np.cos(a), scale * np.sin(a), np.zeros(n)], axis=1)
    state = np.zeros(model.state_size)
    delta = model.step(state, commands, 0.1)[:, :2]
    delta = delta / np.linalg.norm(delta, axis=1, keepdims=True)
    return np.hstack([delta, np.zeros((n if dynamics != "dubins" else 2 * n, 1))])


def _body_points_at_d_c(directions):
    """For each planar direction, the points of the body's vertical extent a surface at d_c
    would meet: at horizontal distance d_c, heights +-BODY_RADIUS and 0, and on the sphere of
    range d_c at elevation +-asin(BODY_RADIUS / d_c) (where a surface at range d_c touches the
    top and bottom of the body's swept slab)."""
    e = math.asin(BODY_RADIUS / D_C)
    out = []
    for d in directions:
        for z in (-BODY_RADIUS, 0.0, BODY_RADIUS):
            out.append([D_C * d[0], D_C * d[1], z])
        for s in (-1.0, 1.0):
            out.append([D_C * math.cos(e) * d[0], D_C * math.cos(e) * d[1], s * D_C * math.sin(e)])
    return np.asarray(out)


@pytest.mark.parametrize("dynamics", ["single", "double", "dubins"])
def test_default_rig_sees_every_motion_direction_and_the_body_at_d_c(dynamics):
    from nerfcbf_drake.config import TeleopConfig

    rig = make_rig(TeleopConfig(robot=dynamics).rig_name())  # The default: the robot's rig.
    directions = _motion_directions(dynamics)
    assert _seen_by_some_camera(rig, directions * 3.0 * D_C).all()
    points = _body_points_at_d_c(directions)
    seen = _seen_by_some_camera(rig, points)
    assert seen.all(), points[~seen][:5]


def test_ring4_covers_the_plane_but_not_the_body_at_its_seams():
    rig = make_rig("ring4")
    directions = _motion_directions("single")
    assert _seen_by_some_camera(rig, directions).all()
    seen = _seen_by_some_camera(rig, _body_points_at_d_c(directions)).reshape(-1, 5)
    azimuth = np.degrees(np.arctan2(directions[:, 1], directions[:, 0]))
    off_axis = np.abs((azimuth + 45.0) % 90.0 - 45.0)  # 0 on a camera axis, 45 at a seam.
    # Near the axes the body's top and bottom at horizontal distance d_c fit (the paper's
    # +-0.57 r), at the seams they do not; the sphere of range d_c at +-30 degrees elevation is
    # just outside the paper camera's +-29.5 degrees everywhere.
    assert seen[off_axis < 20.0, :3].all()
    assert not seen[off_axis > 44.0, :3].all()
    assert not seen[:, 3:].any()
    np.testing.assert_allclose(
        vertical_coverage_deg(rig, 45.0),
        math.degrees(math.atan(33.95 / 60 * math.cos(math.pi / 4))),
        rtol=1e-9,
    )


def test_front_rig_is_the_paper_camera_and_blind_behind():
    rig = make_rig("front")
    assert len(rig) == 1 and rig.metric == "z-depth"
    poses = np.array([[0.3, -1.0, 0.5, 0.7], [1.0, 2.0, 0.2, -2.0]])
    np.testing.assert_allclose(rig.X_WC(poses)[:, 0], planar_poses_to_X_WC(poses), atol=1e-12)
    assert not _seen_by_some_camera(rig, np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])).any()
    assert set(RIG_NAMES) >= {"front", "ring4", "ring4-tall"}


def test_rig_validation_errors():
    rig = make_rig("ring4")
    with pytest.raises(ValueError, match="image size"):
        bad = dataclasses.replace(rig.cameras[1], camera=make_rig("ring4-tall").camera)
        CameraRig("mixed", [rig.cameras[0], bad]).validate()
    with pytest.raises(ValueError, match="unknown rig"):
        make_rig("ring5")
    with pytest.raises(ValueError, match="no cameras"):
        CameraRig("empty", []).validate()


def _rig_images(rig, wall_x, pose):
    """Current z-depth images of the plane x = wall_x seen by each rig camera at `pose`."""
    return WallPredictor(wall_x, rig.camera).predict_depth(rig.X_WC([pose])[0])


def test_rig_barrier_reads_range_a_true_clearance():
    """Facing a wall 1 m away at 45 degrees between two cameras: each camera's z-depth minimum
    is 0.71 m, the rig's range minimum is the true 1 m clearance."""
    rig = make_rig("ring4")
    model = make_model("single")
    pose = [0.0, 0.0, 1.0, math.pi / 4]
    images = _rig_images(rig, 1.0, pose)
    barrier = RigBarrier(model, WallPredictor(1.0, rig.camera), CbfConfig(), rig)
    h, nearest = barrier.current(images, np.array(pose))
    z_min = np.nanmin(np.where(np.isfinite(images), images, np.nan))
    assert abs(z_min - math.cos(math.pi / 4)) < 0.02
    assert 1.0 <= nearest < 1.001
    np.testing.assert_allclose(h, D_C - nearest)
    assert barrier.last_min_camera in (0, 1)  # front or left, the two that see it.


def test_default_range_prediction_matches_the_images():
    rig = make_rig("ring4")
    predictor = WallPredictor(1.5, rig.camera)
    X = rig.X_WC([[0.0, 0.3, 1.0, 0.2], [0.5, 0.0, 1.0, 2.9]]).reshape(-1, 4, 4)
    depth = predictor.predict_depth(X).astype(np.float64)
    expected = np.nanmin(
        np.where(np.isinf(depth), rig.camera.depth_max, depth * range_factors(rig.camera)).reshape(
            len(X), -1
        ),
        axis=1,
    )
    np.testing.assert_allclose(
        predictor.predict_min_range(X), np.minimum(expected, 10.0), rtol=1e-6
    )


def _reverse_toward_wall(cbf, rig_images):
    # A wall 0.25 m behind the robot; the nominal reverses at 1 m/s.
    return cbf.solve(rig_images, np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0, 0.0]))


def test_rig_filters_reversing_into_a_wall_the_front_camera_cannot_see():
    model = make_model("single")
    rig = make_rig("ring4-tall")
    images = _rig_images(rig, -0.25, [0.0, 0.0, 1.0, 0.0])
    result = _reverse_toward_wall(
        RigVisualCbf(model, WallPredictor(-0.25, rig.camera), rig), images
    )
    assert result.intervened and not result.infeasible
    # The applied command keeps the predicted clearance within the CBF's rate.
    next_x = model.step(np.zeros(4), result.command, 0.1)[0, 0]
    h_now, h_next = D_C - 0.25, D_C - (next_x + 0.25)
    assert h_next <= 0.5 * h_now + 0.01
    np.testing.assert_allclose(result.min_depth, 0.25, rtol=1e-3)
    # The paper's single camera sees nothing ahead and certifies the reverse unchanged.
    front = make_rig("front")
    paper = VisualCbf(model, WallPredictor(-0.25, front.camera))
    paper_result = paper.solve(
        _rig_images(front, -0.25, [0.0, 0.0, 1.0, 0.0])[0],
        np.array([-1.0, 0.0, 0.0]),
        np.array([0.0, 0.0, 1.0, 0.0]),
    )
    assert not paper_result.intervened


def test_rig_observation_cap_and_unobserved_directions():
    model = make_model("single")
    rig = make_rig("ring4")
    blind = ConstantDepthPredictor(np.inf, rig.camera)  # A map hole everywhere.
    barrier = RigBarrier(model, blind, CbfConfig(), rig)
    state = np.array([0.0, 0.0, 1.0, 0.0])
    images = _rig_images(rig, -0.6, state)
    nxt = model.step(state, np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), 0.1)
    bound = barrier.observed_bound(images, state, nxt)
    # The rear camera (index 2) still sees the wall, 0.5 m away after reversing 0.1 m.
    assert abs(bound[0, 2] - 0.5) < 0.02 and abs(bound[1, 2] - 0.6) < 0.02
    h = barrier.predict(state, nxt, images)
    assert abs(h[0] - (D_C - 0.5)) < 0.03  # The blind predictor is capped by what is seen.
    # A rig without a rear camera never certifies a move backwards (nothing observes it).
    two = CameraRig("front-left", rig.cameras[:2]).validate()
    barrier2 = RigBarrier(model, WallPredictor(-0.6, rig.camera), CbfConfig(), two)
    crosses = barrier2.crosses_observed_surface(_rig_images(two, 5.0, state), state, nxt)
    assert crosses[0] and not crosses[1]  # Reversing refused; standing still is left alone.


def test_rig_barrier_unusable_camera_and_bad_images():
    model = make_model("single")
    rig = make_rig("ring4")
    barrier = RigBarrier(model, WallPredictor(2.0, rig.camera), CbfConfig(), rig)
    state = np.array([0.0, 0.0, 1.0, 0.0])
    images = _rig_images(rig, 2.0, state).astype(np.float64)
    images[3] = np.nan  # The right camera delivers nothing.
    h, nearest = barrier.current(images, state)
    assert h == math.inf and math.isnan(nearest)
    with pytest.raises(ValueError, match="expects"):
        barrier.current(images[:2], state)


def test_rig_filter_system_ports_and_min_camera():
    from pydrake.systems.sensors import ImageDepth32F

    from nerfcbf_drake.safety.filter import RigCbfFilter

    model = make_model("single")
    rig = make_rig("ring4")
    system = RigCbfFilter(model, WallPredictor(-0.25, rig.camera), rig)
    names = [system.get_input_port(i).get_name() for i in range(system.num_input_ports())]
    assert names == [
        "depth_image",
        "nominal_command",
        "state_estimate",
        "tracking_ok",
        "frame_state",
        "depth_image_left",
        "depth_image_back",
        "depth_image_right",
    ]
    context = system.CreateDefaultContext()
    state = np.array([0.0, 0.0, 1.0, 0.0])
    for port, image in zip(
        ["depth_image", "depth_image_left", "depth_image_back", "depth_image_right"],
        _rig_images(rig, -0.25, state),
    ):
        value = ImageDepth32F(rig.camera.width, rig.camera.height)
        value.mutable_data[:, :, 0] = image
        system.GetInputPort(port).FixValue(context, value)
    system.get_input_port(1).FixValue(context, [-1.0, 0.0, 0.0])
    system.get_input_port(2).FixValue(context, state)
    update = system.EvalUniquePeriodicDiscreteUpdate(context)
    context.SetDiscreteState(update)
    assert system.GetOutputPort("min_camera").Eval(context)[0] == 2  # the back camera.
    assert system.GetOutputPort("command").Eval(context)[0] > -1.0  # reversing was slowed.


@pytest.mark.slow  # Builds the small synthetic map (~2 min on a loaded 2-core machine).
def test_nerf_min_range_matches_its_range_images():
    """The C kernel on unit-length rays: the minimum range of each view equals the minimum of
    the rendered z-depth image times each pixel's ray length, to the quadrature's ~1 cm (the
    march steps differ with the ray parametrisation)."""
    from box_rooms import small_box_map

    from nerfcbf_drake.nerf.predictor import NerfPredictor
    from nerfcbf_drake.safety.barrier import min_depth
    from nerfcbf_drake.sensing.camera import PinholeCameraConfig

    cam = PinholeCameraConfig(width=40, height=32, fx=20.0, fy=20.0, cx=19.95, cy=15.95)
    # The raw map (margin 0): the two kernel paths must agree. The test map's calibrated
    # margin (~0.8 m) is taken off differently by the two (see below).
    predictor = NerfPredictor(small_box_map(), cam, margin=0.0)
    rig = make_rig("ring4")
    X = rig.X_WC([[-0.5, 0.2, 1.0, 0.3], [0.4, -0.6, 0.9, 2.5]]).reshape(-1, 4, 4)
    got = predictor.predict_min_range(X)
    expected = min_depth(predictor.predict_depth(X) * range_factors(cam), cam.depth_max)
    np.testing.assert_allclose(got, expected, atol=0.015)
    assert np.all(got >= predictor.predict_min_depth(X) - 1e-3)  # range >= z-depth.
    # With the calibrated margin the range query takes off the margin times the longest ray,
    # so it is never less conservative than the margin-reduced images.
    calibrated = NerfPredictor(small_box_map(), cam)
    assert calibrated.margin > 0.0
    with_margin = min_depth(calibrated.predict_depth(X) * range_factors(cam), cam.depth_max)
    assert np.all(calibrated.predict_min_range(X) <= with_margin + 0.015)


def _crossing_reference(barrier, depth_now, state, next_states, window=2):
    """The per-candidate loop of `VisualBarrier.crosses_observed_surface`, over the rig."""
    cam, rig = barrier.camera, barrier.rig
    X_WC = rig.X_WC(np.asarray(state)[None])[0]
    delta_W = barrier.model.planar_pose(next_states)[:, :3] - X_WC[0, :3, 3]
    length = np.linalg.norm(delta_W, axis=1)
    crosses = np.zeros(len(delta_W), bool)
    observed = np.zeros(len(delta_W), bool)
    for k in range(len(rig)):
        delta_C = delta_W @ X_WC[k, :3, :3]
        ahead = delta_C[:, 2] > 1e-9
        nearest = np.nanmin(np.where(np.isinf(depth_now[k]), 10.0, depth_now[k]))
        crosses |= ahead & (delta_C[:, 2] + barrier.margin >= nearest)
        z = np.where(ahead, delta_C[:, 2], 1.0)
        x_n, y_n = delta_C[:, 0] / z, delta_C[:, 1] / z
        u = np.floor(cam.fx * x_n + cam.cx).astype(int)
        v = np.floor(cam.fy * y_n + cam.cy).astype(int)
        visible = ahead & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        observed |= visible
        for i in np.flatnonzero(visible & ~crosses):
            patch = depth_now[
                k,
                max(v[i] - window, 0) : v[i] + window + 1,
                max(u[i] - window, 0) : u[i] + window + 1,
            ]
            if np.all(np.isnan(patch)):
                crosses[i] = True
                continue
            r = np.nanmin(patch) * np.sqrt(1.0 + x_n[i] ** 2 + y_n[i] ** 2)
            crosses[i] = length[i] + barrier.margin >= r
    return crosses | ((length > 1e-6) & ~observed)


def test_vectorised_crossing_check_matches_the_per_candidate_loop():
    rng = np.random.default_rng(3)
    model = make_model("single")
    rig = make_rig("ring4")
    barrier = RigBarrier(model, WallPredictor(1.0, rig.camera), CbfConfig(), rig)
    state = np.array([0.2, -0.1, 1.0, 0.4])
    for trial in range(5):
        depth = rng.uniform(0.3, 1.5, (4,) + rig.camera.shape)
        depth[0, :, 60:] = rng.uniform(0.12, 0.2, (68, 60))  # near: front image, right half.
        depth[rng.random(depth.shape) < 0.1] = np.inf
        depth[rng.random(depth.shape) < 0.3 * trial / 4] = np.nan
        depth[1, 30:40, 50:70] = np.nan  # an all-NaN region: never certified through it.
        commands = model.clip_command(rng.normal(0.0, 1.5, (200, 3)))
        nxt = model.step(state, commands, 0.1)
        got = barrier.crosses_observed_surface(depth, state, nxt)
        np.testing.assert_array_equal(got, _crossing_reference(barrier, depth, state, nxt))
        assert 0 < got.sum() < len(got)  # Both outcomes occur.
