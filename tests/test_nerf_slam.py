"""Tracking recovers perturbed poses; online mapping updates and republishes the map."""

import copy

import numpy as np
from box_rooms import small_box_map, small_box_scene

from nerfcbf_drake.nerf.map import NerfMap
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.slam.core import NerfSlamCore, se3_exp_left

# Views that see at least two walls or furniture, so that every planar DoF is observable.
POSES = [
    [-0.8, -0.6, 1.0, 0.6],
    [0.2, 0.5, 1.1, 2.4],
    [-1.0, 0.7, 0.9, -0.7],
    [0.4, -0.8, 1.2, -2.6],
]


def _frames(poses):
    cam = cbf_camera_config()
    renderer = SceneRenderer(small_box_scene(), cam)
    X = planar_poses_to_X_WC(poses)
    return X, renderer.render_depth(X), renderer.render_color(X)


def _pose_error(A, B):
    cos = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return np.linalg.norm(A[:3, 3] - B[:3, 3]), np.arccos(np.clip(cos, -1, 1))


def test_se3_exp_small_and_large():
    T = se3_exp_left([0.1, 0.0, 0.0, 0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(se3_exp_left(np.zeros(6)), np.eye(4))


def test_tracking_recovers_a_perturbed_pose():
    core = NerfSlamCore(small_box_map(), cbf_camera_config())
    X, depth, color = _frames(POSES)
    rng = np.random.default_rng(3)
    for x, d, c in zip(X, depth, color):
        # 3 cm in x and y, 2 degrees of yaw (the tracked DoFs; z is held by the robot).
        xi = np.r_[rng.choice([-1, 1], 2) * 0.03, 0.0, 0.0, 0.0, rng.choice([-1, 1]) * 0.035]
        guess = se3_exp_left(xi) @ x
        estimate = core.track(c, d, guess)
        dt, dr = _pose_error(estimate, x)
        start, _ = _pose_error(guess, x)
        assert dt < 0.01 and dr < np.radians(0.5), (start, dt, np.degrees(dr))


def test_tracking_keeps_the_guess_without_depth():
    core = NerfSlamCore(small_box_map(), cbf_camera_config())
    X, _, color = _frames(POSES[:1])
    empty = np.full((68, 120), np.inf, np.float32)
    np.testing.assert_array_equal(core.track(color[0], empty, X[0]), X[0])


def test_mapping_step_updates_and_commits():
    base = small_box_map()
    nerf_map = NerfMap(copy.deepcopy(base.field), scene=base.scene)
    core = NerfSlamCore(nerf_map, cbf_camera_config())
    X, depth, color = _frames(POSES)
    assert core.map_step() is None  # No keyframes yet.
    assert core.should_add_keyframe(X[0])
    for x, d, c in zip(X, depth, color):
        core.add_keyframe(c, d, x)
    assert core.keyframe_count == 4
    before = nerf_map.field.sdf.detach().clone()
    version = nerf_map.version
    losses = core.map_step(iterations=2)
    assert set(losses) >= {"loss", "depth", "color"} and np.isfinite(losses["loss"])
    assert nerf_map.version == version + 1
    assert not np.array_equal(before.numpy(), nerf_map.field.sdf.detach().numpy())
    # Right after a keyframe at this very pose, no new one is due.
    assert not core.should_add_keyframe(X[-1])


def test_a_commit_publishes_the_new_field_to_the_predictor():
    """What the safety filter's predictor renders follows the commits, and only them."""
    from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer
    from nerfcbf_drake.nerf.predictor import NerfPredictor

    base = small_box_map()
    nerf_map = NerfMap(copy.deepcopy(base.field), scene=base.scene)
    cam = cbf_camera_config()
    predictor = NerfPredictor(nerf_map, cam)
    X = planar_poses_to_X_WC(POSES)
    before = predictor.predict_min_depth(X)
    np.testing.assert_allclose(before, base.render_min_depth(X, cam), atol=1e-6)
    with np.errstate(all="ignore"):
        nerf_map.field.sdf.data -= 0.05  # Every surface 5 cm nearer: what training might do.
    # Not committed yet: readers keep the last consistent snapshot.
    np.testing.assert_array_equal(predictor.predict_min_depth(X), before)
    nerf_map.commit()
    after = predictor.predict_min_depth(X)
    fresh = FastDepthRenderer(nerf_map.field, nerf_map.render_config).render_min_depth(X, cam)
    np.testing.assert_allclose(after, fresh, atol=1e-6)
    assert np.all(after < before - 0.02)  # The predictor sees the nearer surfaces.
    # Through the mapping step too: the predictor renders the trained field.
    core = NerfSlamCore(nerf_map, cam)
    Xk, depth, color = _frames(POSES)
    for x, d, c in zip(Xk, depth, color):
        core.add_keyframe(c, d, x)
    core.map_step(iterations=2)
    fresh = FastDepthRenderer(nerf_map.field, nerf_map.render_config).render_min_depth(X, cam)
    np.testing.assert_allclose(predictor.predict_min_depth(X), fresh, atol=1e-6)


def test_assume_free_opens_only_unobserved_space_steeply_above_or_below_and_the_body():
    """At a start the map knows nothing of, what no level camera sees (steeper than their
    covered elevation, outside the body's slab) and the body's own cells become observed
    free space at weight 0; everything observed, and the unobserved slab around the body
    beyond it, stays as it was."""
    import copy

    import torch
    from box_rooms import small_box_map

    from nerfcbf_drake.nerf.map import NerfMap

    base = small_box_map()
    field = copy.deepcopy(base.field)
    observed = base.observed.clone()
    points = field.vertex_points()
    c = torch.tensor([0.3, 0.2, 1.0])
    offset = points - c
    d = offset.norm(dim=-1)
    observed[d < 1.2] = False  # Nothing known around the start...
    slab_far = (offset[..., 2].abs() < 0.02) & (d > 0.3) & (d < 0.9)
    observed[slab_far & (offset[..., 0] > 0)] = True  # ...but part of the slab ahead.
    before_sdf = field.sdf.detach().clone()
    nerf_map = NerfMap(field, scene=base.scene, observed=observed.clone())
    core = NerfSlamCore(nerf_map, cbf_camera_config())
    n = core.assume_free(c.numpy(), 1.0, np.radians(27.5), 0.05)
    now = nerf_map.observed
    fc = field.config
    steep = (offset[..., 2].abs() >= np.sin(np.radians(27.5)) * d) & (offset[..., 2].abs() > 0.05)
    body = d <= 0.05 + np.sqrt(3.0) * fc.voxel_size
    want = (d <= 1.0) & (steep | body) & ~observed
    assert n == int(want.sum()) > 1000
    assert torch.equal(now, observed | want)
    np.testing.assert_allclose(field.sdf.detach()[0, 0][want].numpy(), fc.truncation)
    assert torch.equal(field.sdf.detach()[0, 0][~want], before_sdf[0, 0][~want])
    assert not now[slab_far & (offset[..., 0] < 0)].any()  # The unseen slab stays unknown.
