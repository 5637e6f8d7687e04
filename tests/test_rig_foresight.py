"""Rig foresight with a shared bound: the kernel's grouped, bounded min-depth search, the NeRF
predictor's group query and `RigBarrier.predict` equal the unshared per-camera queries exactly
(Room1's shipped map and the small box test map, both kernel builds)."""

import numpy as np
import pytest
from conftest import kernel_or_skip

from nerfcbf_drake.nerf import kernel
from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.safety.barrier import OBSERVATION_SLACK
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.safety.rig_barrier import RigBarrier
from nerfcbf_drake.sensing.rig import make_rig

RIG = make_rig("ring4-tall")


def _room1_map():
    from nerfcbf_drake.assets import room1_map_path
    from nerfcbf_drake.nerf import load_map

    return load_map(room1_map_path())


def _box_map():
    from box_rooms import small_box_map

    return small_box_map()


MAPS = {"room1": _room1_map, "box": _box_map}
_LOADED = {}


def _map(name):
    if name not in _LOADED:
        _LOADED[name] = MAPS[name]()
    return _LOADED[name]


def _random_rig_poses(nerf_map, n, seed):
    """(n, K, 4, 4) rig poses at random planar poses inside the map's bounds."""
    lo, hi = (np.asarray(b, float) for b in nerf_map.renderer.field.bounds())
    rng = np.random.default_rng(seed)
    poses = np.c_[
        rng.uniform(lo[0] + 0.2, hi[0] - 0.2, n),
        rng.uniform(lo[1] + 0.2, hi[1] - 0.2, n),
        rng.uniform(0.4, 1.4, n),
        rng.uniform(-np.pi, np.pi, n),
    ]
    return RIG.X_WC(poses)


def _isa(request_isa, monkeypatch):
    kernel_or_skip()
    if request_isa == "avx2":
        if not kernel.simd_available():
            pytest.skip("no AVX2/FMA on this CPU")
        monkeypatch.delenv("NERFCBF_SCALAR_KERNEL", raising=False)
    else:
        monkeypatch.setenv("NERFCBF_SCALAR_KERNEL", "1")


@pytest.mark.parametrize(
    "map_name", ["room1", pytest.param("box", marks=pytest.mark.slow)]
)  # box: builds the test map.
@pytest.mark.parametrize("isa", ["avx2", "scalar"])
def test_grouped_bounded_search_equals_the_per_camera_minima(map_name, isa, monkeypatch):
    """One branch and bound over a candidate's four cameras, started from a bound, returns
    exactly min(bound, the least of the four per-camera minima), for range and z-depth, with
    bounds below, at and above the minimum, beyond depth_max and +inf; and renders fewer rays
    than the four separate searches."""
    _isa(isa, monkeypatch)
    nerf_map = _map(map_name)
    renderer, cam = nerf_map.renderer, RIG.camera
    X = _random_rig_poses(nerf_map, 24, seed=5).reshape(-1, 4, 4)
    rng = np.random.default_rng(7)
    for query in (renderer.render_min_range, renderer.render_min_depth):
        per_camera = query(X, cam).reshape(-1, 4)
        expected = per_camera.min(axis=1)
        np.testing.assert_array_equal(query(X, cam, group=4), expected)
        bound = (expected * rng.uniform(0.3, 1.7, len(expected))).astype(np.float32)
        bound[:3] = expected[:3]  # Ties.
        bound[3], bound[4], bound[5] = np.inf, cam.depth_max * 2, 0.0
        got = query(X, cam, group=4, bound=bound)
        np.testing.assert_array_equal(got, np.minimum(expected, bound.astype(np.float64)))
        assert np.any(bound < expected) and np.any(bound > expected)
    # The rays rendered: fewer with the shared search (these random poses include views
    # that see nothing in range, where only a bound prunes).
    args = (
        renderer._sdf_np,
        renderer._skip_np,
        renderer.march_settings(cam),
        X,
        renderer._unit_rays(cam),
        1,
        cam.shape,
        renderer.config.tile,
        cam.depth_min,
        cam.depth_max,
        0.5,
    )
    _, alone = kernel.render_min_depth(*args, bundles=renderer._bundles(cam))
    _, shared = kernel.render_min_depth(*args, bundles=renderer._bundles(cam), group=4)
    assert shared.sum() < alone.reshape(-1, 4).sum(), (shared.sum(), alone.sum())


@pytest.mark.parametrize("isa", ["avx2", "scalar"])
def test_nerf_group_query_equals_the_unshared_query_with_the_margin(isa, monkeypatch):
    """The predictor adds its calibrated margin to the bound: min(upper, group minimum of
    the margin-reduced minima), exactly, whatever the upper bounds."""
    from nerfcbf_drake.nerf.predictor import NerfPredictor

    _isa(isa, monkeypatch)
    predictor = NerfPredictor(_map("room1"), RIG.camera)
    assert predictor.margin > 0.0  # The shipped map is calibrated.
    X = _random_rig_poses(predictor.map, 16, seed=11).reshape(-1, 4, 4)
    for use_range, query in (
        (True, predictor.predict_min_range),
        (False, predictor.predict_min_depth),
    ):
        expected = query(X).reshape(-1, 4).min(axis=1)
        rng = np.random.default_rng(2)
        upper = expected + rng.uniform(-0.5, 0.5, len(expected))
        upper[:2] = expected[:2]
        upper[2], upper[3] = np.inf, np.nan
        got = predictor.predict_group_min(X, 4, use_range, upper)
        np.testing.assert_array_equal(got, np.minimum(expected, upper))
        np.testing.assert_array_equal(predictor.predict_group_min(X, 4, use_range), expected)


def _unshared_predict(barrier, state, next_states, depth_now):
    """`RigBarrier.predict` as it was before the shared bound: every camera of every candidate
    predicted on its own, then capped, then the crossing check."""
    mins = barrier.predict_minima(next_states)
    mins = np.minimum(
        mins, barrier.observed_bound(depth_now, state, next_states) + OBSERVATION_SLACK
    )
    h = barrier._h(mins.min(axis=1), next_states)
    return np.where(barrier.crosses_observed_surface(depth_now, state, next_states), np.inf, h)


@pytest.mark.parametrize("predictor_name", ["nerf", "ground-truth"])
def test_rig_barrier_predict_equals_the_unshared_prediction(predictor_name):
    """Room1, states near the walls and in the open, candidates of every kind: the barrier
    with the shared bound, the skipped crossing candidates and the per-image terms computed
    once (one barrier through changing images and states) gives the same h, bit for bit."""
    kernel_or_skip()
    from nerfcbf_drake.registry import PREDICTORS
    from nerfcbf_drake.scenes.scene import default_start_pose, load_scene

    scene = load_scene(None)
    predictor = PREDICTORS.create(
        predictor_name, scene, RIG.camera, _map("room1") if predictor_name == "nerf" else None
    )
    rng = np.random.default_rng(4)
    start = np.asarray(default_start_pose(scene), dtype=float)
    heading = np.array([np.cos(start[3]), np.sin(start[3]), 0.0, 0.0])
    truth = PREDICTORS.create("ground-truth", scene, RIG.camera)
    front = truth.predict_depth(RIG.X_WC(start[None])[0])[0]
    wall = float(front[front.shape[0] // 2, front.shape[1] // 2])  # Straight ahead.
    checked = refused = 0
    for dynamics in ("single", "double"):
        model = make_model(dynamics)
        barrier = RigBarrier(model, predictor, CbfConfig(), RIG)
        for distance in (0.0, wall - 0.6, wall - 0.2):
            pose = start + distance * heading + np.r_[0.0, 0.0, 0.0, rng.uniform(-1, 1)]
            state = pose if dynamics == "single" else np.r_[pose, rng.normal(0, 0.5, 2)]
            depth_now = predictor.predict_depth(RIG.X_WC(model.planar_pose(state[None]))[0])
            n = 12 if predictor_name == "nerf" else 5
            commands = model.clip_command(rng.normal(0.0, 1.5, (n, model.command_size)))
            next_states = model.step(state, commands, 0.1)
            got = barrier.predict(state, next_states, depth_now)
            again = barrier.predict(state, next_states[::-1], depth_now)  # Terms reused.
            # The reference on a fresh barrier: nothing cached from another image or state.
            fresh = RigBarrier(model, predictor, CbfConfig(), RIG)
            expected = _unshared_predict(fresh, state, next_states, depth_now)
            np.testing.assert_array_equal(got, expected)
            np.testing.assert_array_equal(again, expected[::-1])
            np.testing.assert_array_equal(
                barrier.predict(state, next_states),
                barrier._h(barrier.predict_minima(next_states).min(axis=1), next_states),
            )
            checked += np.isfinite(got).sum()
            refused += np.isinf(got).sum()
    assert checked > 0 and refused > 0  # Both branches ran.


def test_group_query_errors():
    kernel_or_skip()
    nerf_map = _map("room1")
    renderer, cam = nerf_map.renderer, RIG.camera
    X = _random_rig_poses(nerf_map, 2, seed=1).reshape(-1, 4, 4)
    with pytest.raises(ValueError, match="groups of 3"):
        renderer.render_min_range(X, cam, group=3)
    with pytest.raises(ValueError, match="one per group"):
        kernel.render_min_depth(
            renderer._sdf_np,
            renderer._skip_np,
            renderer.march_settings(cam),
            X,
            renderer._unit_rays(cam),
            1,
            cam.shape,
            4,
            cam.depth_min,
            cam.depth_max,
            0.5,
            group=4,
            bound=np.ones(3, np.float32),
        )
    with pytest.raises(ValueError, match="NaN"):
        renderer.render_min_range(X, cam, group=4, bound=np.array([1.0, np.nan]))


def test_an_extension_built_before_groups_gives_the_same_minima(monkeypatch):
    """A checkout whose compiled kernel predates pose groups (not rebuilt after a pull): the
    grouped, bounded query falls back to per-pose searches with one WARNING, same numbers."""
    kernel_or_skip()
    nerf_map = _map("room1")
    renderer, cam = nerf_map.renderer, RIG.camera
    X = _random_rig_poses(nerf_map, 6, seed=9).reshape(-1, 4, 4)
    bound = np.array([0.5, np.inf, 1.0, 0.05, 3.0, 2.0], np.float32)
    expected = renderer.render_min_range(X, cam, group=4, bound=bound)
    real = kernel._nskernel

    class OldExtension:
        def __getattr__(self, name):
            return getattr(real, name)

        @staticmethod
        def render_min_depth(*args, **kw):
            """render_min_depth(sdf, ..., isa=None)"""
            if "group" in kw or "bound" in kw:
                raise TypeError("'group' is an invalid keyword argument")
            return real.render_min_depth(*args, **kw)

    warnings = []

    class Log:
        @staticmethod
        def warning(message, *args):
            warnings.append(message % args)

    monkeypatch.setattr(kernel, "_nskernel", OldExtension())
    monkeypatch.setattr(kernel, "_warned_groups", False)
    monkeypatch.setattr(kernel, "_log", Log())
    got = renderer.render_min_range(X, cam, group=4, bound=bound)
    np.testing.assert_array_equal(renderer.render_min_range(X, cam, group=4, bound=bound), got)
    np.testing.assert_array_equal(got, expected)
    assert len(warnings) == 1 and "predates pose groups" in warnings[0], warnings
    np.testing.assert_array_equal(
        renderer.render_min_range(X, cam),  # Plain calls still work.
        renderer.render_min_range(X, cam, group=1),
    )
