"""Map evaluation: the depth metrics on exactly known errors, the worst-case trajectories and
the worst-case section of `map_evaluation` (`diagrams.evaluate_map`) on maps that are exact by
construction."""

import numpy as np
import pytest
from box_rooms import small_box_scene

from nerfcbf_drake.experiments import map_evaluation
from nerfcbf_drake.nerf.accuracy import depth_metrics, min_depth_errors, signed_min_depth_stats
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.safety.predictors import GroundTruthPredictor
from nerfcbf_drake.scenes.scene import default_start_pose
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.sim.episode import worst_case_trajectories

TICK_S = 0.1


def _true_min(depth):
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.inf).min(axis=(1, 2))


def _depths(camera, n=5, seed=0):
    """Random true images in (0.3, 4) m with some +inf (beyond range) pixels."""
    rng = np.random.default_rng(seed)
    true = rng.uniform(0.3, 4.0, (n,) + camera.shape).astype(np.float32)
    true[rng.uniform(size=true.shape) < 0.1] = np.inf
    return true


def test_metrics_are_zero_on_a_perfect_prediction(camera):
    true = _depths(camera)
    m = depth_metrics(true.copy(), true, camera)
    assert m["depth_l1"] == m["depth_abs_p95"] == m["hole_fraction"] == 0.0
    assert m["min_depth_err_p95"] == m["min_depth_err_max"] == 0.0
    assert m["n_views"] == 5
    assert set(signed_min_depth_stats(true, true, camera).values()) == {0.0}


@pytest.mark.parametrize("offset", [0.05, -0.02])
def test_metrics_recover_a_constant_offset_with_its_sign(camera, offset):
    true = _depths(camera)
    pred = true + np.float32(offset)  # +inf stays +inf: no holes where the truth is valid.
    m = depth_metrics(pred, true, camera)
    assert m["depth_l1"] == pytest.approx(abs(offset), abs=1e-5)
    assert m["depth_abs_p95"] == pytest.approx(abs(offset), abs=1e-5)
    assert m["min_depth_err_p95"] == pytest.approx(abs(offset), abs=1e-5)
    assert m["hole_fraction"] == 0.0
    np.testing.assert_allclose(min_depth_errors(pred, true, camera), offset, atol=1e-5)
    signed = signed_min_depth_stats(pred, true, camera)
    assert signed["signed_min_depth_err_p5"] == pytest.approx(offset, abs=1e-5)
    assert signed["signed_min_depth_err_p95"] == pytest.approx(offset, abs=1e-5)


def test_holes_and_phantoms_have_the_unsafe_and_safe_signs(camera):
    true = _depths(camera, n=2)
    pred = true.copy()
    pred[0] = np.inf  # The map sees nothing: nearest obstacle read as depth_max (unsafe).
    pred[1, 10, 10] = 0.1  # A phantom obstacle nearer than anything real (safe side).
    err = min_depth_errors(pred, true, camera)
    t_min = _true_min(true)
    np.testing.assert_allclose(err, [camera.depth_max - t_min[0], 0.1 - t_min[1]], rtol=1e-6)
    assert err[0] > 0 > err[1]
    m = depth_metrics(pred, true, camera)
    valid = np.isfinite(true) & (true > 0)
    assert m["hole_fraction"] == pytest.approx(valid[0].sum() / valid.sum())
    # A view without a valid true pixel has no min-depth error; it is left out.
    assert len(min_depth_errors(pred, np.full_like(true, np.inf), camera)) == 0


@pytest.fixture(scope="module")
def box_runs():
    scene = small_box_scene()
    return scene, worst_case_trajectories(scene, ("single", "double"), duration=4.0)


def test_worst_case_runs_drive_from_the_start_into_the_wall_and_stop_short(box_runs):
    scene, runs = box_runs
    assert set(runs) == {"single", "double"}
    X0 = planar_poses_to_X_WC(default_start_pose(scene))[0]
    renderer = SceneRenderer(scene, cbf_camera_config())
    d_c = CbfConfig().d_c
    for name, X in runs.items():
        assert X.shape == (40, 4, 4)
        np.testing.assert_allclose(X[0], X0, atol=1e-9)
        progress = (X[:, :3, 3] - X0[:3, 3]) @ X0[:3, 2]  # along the camera's optical axis.
        assert np.all(np.diff(progress) >= -1e-9), name  # never backs away from the wall.
        true_min = _true_min(renderer.render_depth(X))
        assert np.all(true_min >= d_c - 0.02), name  # stopped short of the wall.
        assert progress[-1] > 1.0 and true_min[-1] < 0.5 * true_min[0], name  # went at it.
    # Before the filter acts (2 m from the wall) the forward policy runs at full magnitude:
    # 1 m/s for the single integrator, 1 m/s^2 from rest for the double one.
    t = TICK_S * np.arange(6)
    for name, expected in (("single", 1.0 * t), ("double", 0.5 * 1.0 * t**2)):
        X = runs[name]
        np.testing.assert_allclose((X[:6, :3, 3] - X0[:3, 3]) @ X0[:3, 2], expected, atol=1e-6)
    # The single integrator reaches the wall within 4 s and stays at the clearance d_c.
    single_min = _true_min(renderer.render_depth(runs["single"][-5:]))
    np.testing.assert_allclose(single_min, d_c, atol=0.05)


class _OffsetTruth(GroundTruthPredictor):
    """A 'map' that is Drake's true depth plus a known constant."""

    offset = 0.0

    def predict_depth(self, X_WC):
        return super().predict_depth(X_WC) + np.float32(self.offset)


@pytest.mark.parametrize("offset", [0.0, 0.05])
def test_evaluate_worst_case_on_exact_maps(monkeypatch, offset):
    scene = small_box_scene()
    monkeypatch.setattr(_OffsetTruth, "offset", offset)
    monkeypatch.setattr(
        map_evaluation, "NerfPredictor", lambda nerf_map, cam, margin=None: _OffsetTruth(scene, cam)
    )
    result = map_evaluation.evaluate_worst_case(None, scene, seconds=2.0)
    assert result["single"]["n_views"] == result["double"]["n_views"] == 20
    pooled = result["pooled"]
    assert pooled["n_views"] == 40
    for key in ("single", "double", "pooled"):
        r = result[key]
        assert r["depth_l1"] == pytest.approx(offset, abs=1e-5)
        assert r["min_depth_err_max"] == pytest.approx(offset, abs=1e-5)
        assert r["signed_min_depth_err_min"] == pytest.approx(offset, abs=1e-5)
        assert r["hole_fraction"] == 0.0
        assert 0.0 < r["true_min_depth_m"] < 2.5
    assert result["target"]["met"] == (offset <= map_evaluation.MIN_DEPTH_TARGET_M)
