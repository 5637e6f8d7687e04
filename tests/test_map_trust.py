"""The map's trust model: a calibrated min-depth margin, and unknown space as occupied."""

import copy

import numpy as np
import pytest
import torch
from box_rooms import small_box_map, small_box_scene

from nerfcbf_drake.nerf.build import build_field_config
from nerfcbf_drake.nerf.calibration import (
    calibrate_margin,
    conformal_rank,
    conformal_upper_bound,
    coverage,
    query_poses,
)
from nerfcbf_drake.nerf.checkpoint import MapCheckpointError, load_map, read_payload, save_map
from nerfcbf_drake.nerf.map import CALIBRATION_KEY, NerfMap
from nerfcbf_drake.nerf.predictor import NerfPredictor
from nerfcbf_drake.nerf.scan import point_triangle_distance
from nerfcbf_drake.nerf.train import fuse_frames
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.slam.core import NerfSlamCore


def test_marginal_conformal_bound_is_the_ceil_n_plus_1_quantile():
    scores = np.random.default_rng(0).permutation(np.arange(1.0, 101.0))
    assert conformal_upper_bound(scores, 0.1, None) == 91.0  # ceil(101 * 0.9) = 91.
    assert conformal_upper_bound(scores, 0.01, None) == 100.0  # ceil(101 * 0.99) = 100.
    assert conformal_upper_bound(scores[:50], 0.01, None) == np.inf  # 51 > 50: too few views.
    with pytest.raises(ValueError, match="delta"):
        conformal_upper_bound(scores, 0.0)
    with pytest.raises(ValueError, match="confidence"):
        conformal_upper_bound(scores, 0.1, 1.0)


def test_calibration_conditional_rank_holds_its_confidence():
    from scipy.stats import beta

    # n = 1000, delta = 1 %, 95 %: the 996th score (the marginal rule takes the 991st).
    assert conformal_rank(1000, 0.01, None) == 991
    k = conformal_rank(1000, 0.01, 0.95)
    assert k == 996
    # k is the least rank whose coverage F(s_(k)) ~ Beta(k, n + 1 - k) falls short of 1 - delta
    # with probability <= 5 %; k - 1 would not do.
    assert beta.cdf(0.99, k, 1001 - k) <= 0.05 < beta.cdf(0.99, k - 1, 1002 - k)
    assert conformal_rank(100, 0.01, 0.95) == 101  # Too few views: nothing certified.
    # By simulation: over many calibration sets of uniform scores, the realised risk
    # 1 - s_(k) exceeds delta in about 5 % of them (the marginal rank: about half).
    rng = np.random.default_rng(3)
    sets = np.sort(rng.random((4000, 1000)), axis=1)
    risk_conditional = 1.0 - sets[:, k - 1]
    risk_marginal = 1.0 - sets[:, 990]
    assert (risk_conditional > 0.01).mean() <= 0.065
    assert (risk_marginal > 0.01).mean() > 0.3


def test_query_poses_are_level_at_the_height_and_clear():
    scene = small_box_scene()
    X = query_poses(scene, 200, 1.0, seed=1, min_clearance=0.05)
    assert X.shape == (200, 4, 4)
    np.testing.assert_allclose(X[:, 2, 3], 1.0)
    assert (point_triangle_distance(X[:, :3, 3], scene.vertices, scene.triangles) >= 0.05).all()
    lo, hi = scene.bounds
    assert ((X[:, :3, 3] > lo) & (X[:, :3, 3] < hi)).all()
    assert not np.allclose(X, query_poses(scene, 200, 1.0, seed=2))


def test_calibration_bounds_fresh_views_and_travels_in_the_checkpoint(tmp_path):
    scene, base = small_box_scene(), small_box_map()
    nerf_map = NerfMap(
        base.field, scene=base.scene, metadata=dict(base.metadata), observed=base.observed
    )
    cal = calibrate_margin(nerf_map, scene, 1.0, delta=0.1, n_views=200, seed=5)
    assert cal["n_views"] == 200 and cal["delta"] == 0.1
    assert nerf_map.margin == max(cal["conformal_bound_m"], 0.0) > 0.0
    fresh = coverage(nerf_map, scene, 1.0, n_views=200, seed=6)
    # Exchangeable views: the expected violation rate is <= delta; 200 views leave sampling
    # noise (binomial sd ~ 2 %), hence the slack.
    assert fresh["violation_rate"] <= 0.1 + 0.06, fresh
    path = save_map(nerf_map, tmp_path / "calibrated.pt")
    loaded = load_map(path, scene=scene)
    assert loaded.margin == nerf_map.margin
    assert torch.equal(loaded.observed, nerf_map.observed)
    payload = read_payload(path)
    payload["metadata"][CALIBRATION_KEY]["margin_m"] = 0.0  # Someone trusting the map more.
    torch.save(payload, tmp_path / "edited.pt")
    with pytest.raises(MapCheckpointError, match="checksum"):
        load_map(tmp_path / "edited.pt")
    payload = read_payload(path)
    payload["observed"][0] ^= 0xFF  # Flipped observed bits (unknown space made free).
    torch.save(payload, tmp_path / "flipped.pt")
    with pytest.raises(MapCheckpointError, match="checksum"):
        load_map(tmp_path / "flipped.pt")


def test_predictor_takes_the_margin_off_depths_and_minima_alike():
    cam = cbf_camera_config()
    X = planar_poses_to_X_WC(
        [[-0.7, -0.4, 1.0, 0.5], [0.3, 0.5, 1.2, -2.2], [5.0, 0.0, 1.0, 0.0]]
    )  # The last one looks at nothing.
    base = small_box_map()
    raw = NerfPredictor(base, cam, margin=0.0)
    shifted = NerfPredictor(base, cam, margin=0.05)
    assert NerfPredictor(base, cam).margin == base.margin  # Default: the map's calibration.
    mins_raw, mins = raw.predict_min_depth(X), shifted.predict_min_depth(X)
    np.testing.assert_allclose(mins[:2], mins_raw[:2] - 0.05, atol=1e-6)
    assert mins[2] == cam.depth_max  # Nothing in range stays "nothing in range".
    images = shifted.predict_depth(X)
    np.testing.assert_allclose(
        mins, np.minimum(images.reshape(3, -1), cam.depth_max).min(1), atol=1e-6
    )
    with pytest.raises(ValueError, match="margin"):
        NerfPredictor(base, cam, margin=-0.01)


def _frames(renderer, xs, yaw):
    poses = [[x, y, z, yaw] for x in xs for y in (-0.8, 0.0, 0.8) for z in (0.7, 1.0, 1.3)]
    X = planar_poses_to_X_WC(poses)
    return X, renderer.render_depth(X)


def test_unobserved_space_is_an_obstacle_until_observed():
    """The box room (x in [-2, 2]) mapped only by cameras at x <= 0.5 looking towards -x:
    the part x > 0.5 was never seen. Looking +x from x = -1, the map must predict an obstacle
    where the observed space ends (~1.5 m), never the free view to the far wall (3 m); once
    frames have seen that part (online mapping keyframes), it predicts the true wall."""
    scene, cam = small_box_scene(), cbf_camera_config()
    renderer = SceneRenderer(scene, cam)
    nerf_map = NerfMap.for_scene(scene, build_field_config())
    X1, D1 = _frames(renderer, (-0.5, 0.0, 0.5), np.pi)
    fuse_frames(nerf_map.field, D1, X1, cam)
    nerf_map.observe(D1, X1, cam)
    query = planar_poses_to_X_WC([[-1.0, 0.0, 1.0, 0.0]])
    centre = (cam.height // 2, cam.width // 2)
    true = renderer.render_depth(query)[0]
    assert true[centre] == pytest.approx(3.0, abs=0.02)

    blind = copy.copy(nerf_map)  # The same field rendered as if all space were observed.
    blind.observed, blind._renderer = None, None
    assert not np.isfinite(blind.render_depth(query, cam)[0][centre])  # "free": unsafe.

    nerf_map.commit()
    depth = nerf_map.render_depth(query, cam)[0]
    assert 1.35 < depth[centre] < 1.6, depth[centre]  # The boundary at x ~ 0.5.
    predicted_min = nerf_map.render_min_depth(query, cam)[0]
    assert predicted_min <= true[true > 0].min() + 0.02  # Never nearer-is-farther.

    core = NerfSlamCore(nerf_map, cam)
    X2, D2 = _frames(renderer, (-0.5, 0.5, 1.0), 0.0)
    colors = np.zeros(D2.shape + (3,), np.uint8)
    for x, d, c in zip(X2, D2, colors):
        core.add_keyframe(c, d, x)
    nerf_map.commit()
    depth = nerf_map.render_depth(query, cam)[0]
    assert depth[centre] == pytest.approx(true[centre], abs=0.05)
