"""A map commit costs what changed: the incremental skip grid equals a full rebuild, the
keyframe's observed-grid update equals a second fusion, and the staleness monitor keyframes a
stale view once (again only when its stale region grows), ignoring edge seams."""

import copy

import numpy as np
import pytest
import torch
from box_rooms import small_box_map, small_box_scene
from conftest import kernel_or_skip

from nerfcbf_drake.nerf import depth_renderer
from nerfcbf_drake.nerf.depth_renderer import BAND_BETAS, build_skip_grid, update_skip_grid
from nerfcbf_drake.nerf.map import NerfMap
from nerfcbf_drake.nerf.observed import observed_from_frames
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.slam.core import NerfSlamCore
from nerfcbf_drake.slam.health import StalenessConfig, stale_region

BAND = 0.027


def _full(sdf, cap):
    return build_skip_grid(torch.from_numpy(sdf)[None, None], BAND, cap).numpy()


def _random_sdf(rng, shape):
    """Free space (+0.2 m) with a few percent of near-surface vertices."""
    sdf = np.full(shape, 0.2, np.float32)
    near = rng.uniform(size=shape) < 0.03
    sdf[near] = rng.uniform(-0.05, 0.05, near.sum())
    return sdf


@pytest.mark.parametrize("seed", range(6))
def test_incremental_skip_grid_equals_the_rebuild_on_random_updates(seed):
    kernel_or_skip()
    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in rng.integers(6, 48, 3))
    cap = int(rng.choice([1, 2, 5, depth_renderer.SKIP_CAP]))
    sdf = _random_sdf(rng, shape)
    skip = _full(sdf, cap)
    flips = 0
    for _ in range(8):  # A chain of commits, each from the last incremental grid.
        new = sdf.copy()
        lo = [int(rng.integers(0, n)) for n in shape]
        hi = [min(n, a + int(rng.integers(1, 10))) for a, n in zip(lo, shape)]
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        # Surface appears (cells turn active) or is carved away (free space), or both.
        new[box] = rng.choice([rng.uniform(-0.05, 0.3), 0.2, -0.1])
        new[box] += rng.uniform(-0.03, 0.03, new[box].shape).astype(np.float32)
        skip_new, cells = update_skip_grid(sdf, skip, new, BAND, cap)
        np.testing.assert_array_equal(skip_new, _full(new, cap))
        assert skip_new is not skip or cells == 0
        flips += cells > 0
        np.testing.assert_array_equal(skip, _full(sdf, cap))  # The old grid is untouched.
        sdf, skip = new, skip_new
    assert flips > 0  # The chain did exercise the recomputation.


@pytest.mark.parametrize("cap", [3, 8])
def test_a_local_change_recomputes_a_local_box(cap):
    """A surface patch appearing and one carved away, far from the grid's other changes: the
    update visits only the patches' boxes widened by 2 (cap - 1), and equals the rebuild."""
    kernel_or_skip()
    rng = np.random.default_rng(cap)
    sdf = _random_sdf(rng, (40, 64, 72))
    skip = _full(sdf, cap)
    new = sdf.copy()
    new[10:13, 20:24, 30:33] = -0.01  # Surface appears.
    new[12:14, 22:25, 31:34] += 0.3  # Part of it, and whatever was there, carved away.
    skip_new, cells = update_skip_grid(sdf, skip, new, BAND, cap)
    np.testing.assert_array_equal(skip_new, _full(new, cap))
    # The cells touching a changed vertex span 5 x 6 x 5; flips lie inside.
    assert 0 < cells <= np.prod([n + 4 * (cap - 1) for n in (5, 6, 5)])
    assert cells < 0.2 * skip.size


def test_incremental_skip_grid_without_a_change_is_the_old_grid():
    kernel_or_skip()
    sdf = _random_sdf(np.random.default_rng(0), (10, 12, 14))
    skip = _full(sdf, 24)
    same, cells = update_skip_grid(sdf, skip, sdf.copy(), BAND, 24)
    assert same is skip and cells == 0
    # A change that flips no cell (free space stays free) is no work either.
    new = sdf.copy()
    new[sdf > 0.1] = 0.25
    same, cells = update_skip_grid(sdf, skip, new, BAND, 24)
    assert same is skip and cells == 0


def test_commit_updates_the_skip_grid_of_the_last_snapshot():
    """Keyframes fused into a map, commit by commit: each committed renderer's skip grid is the
    full rebuild of its snapshot, and it visited fewer cells than the grid has."""
    kernel_or_skip()
    base = small_box_map()
    nerf_map = NerfMap(
        copy.deepcopy(base.field),
        scene=base.scene,
        observed=torch.zeros(base.field.sdf.shape[2:], dtype=torch.bool),
    )
    camera = cbf_camera_config()
    core = NerfSlamCore(nerf_map, camera)
    renderer = SceneRenderer(small_box_scene(), camera)
    poses = planar_poses_to_X_WC(
        np.array([[-0.8, -0.6, 1.0, 0.6], [-0.75, -0.6, 1.0, 0.65], [0.2, 0.5, 1.1, 2.4]])
    )
    nerf_map.renderer  # The first snapshot: a full build.
    band = BAND_BETAS * nerf_map.field.config.beta
    for X in poses:
        depth, color = renderer.render_depth(X[None])[0], renderer.render_color(X[None])[0]
        core.add_keyframe(color, depth, X)
        nerf_map.commit()
        snapshot = nerf_map.renderer
        assert snapshot.skip_cells is not None  # Updated, not rebuilt.
        np.testing.assert_array_equal(
            snapshot._skip.numpy(), build_skip_grid(snapshot._sdf, band).numpy()
        )
    assert 0 < snapshot.skip_cells <= snapshot._skip.numel()


def test_keyframe_observed_grid_equals_a_second_fusion():
    """add_keyframe marks what its fusion updated; that is what `observed_from_frames` (a
    fusion into a scratch grid) marks for the same frames."""
    base = small_box_map()
    start = torch.zeros(base.field.sdf.shape[2:], dtype=torch.bool)
    start[:, :, :5] = True  # Some space observed before.
    nerf_map = NerfMap(copy.deepcopy(base.field), scene=base.scene, observed=start.clone())
    camera = cbf_camera_config()
    core = NerfSlamCore(nerf_map, camera)
    renderer = SceneRenderer(small_box_scene(), camera)
    X = planar_poses_to_X_WC(np.array([[-0.8, -0.6, 1.0, 0.6], [0.2, 0.5, 1.1, 2.4]]))
    depth, color = renderer.render_depth(X), renderer.render_color(X)
    depth[0, :10] = np.inf  # Pixels with no return give no evidence.
    for d, c, x in zip(depth, color, X):
        core.add_keyframe(c, d, x)
    expected = observed_from_frames(base.field, depth, X, camera, start)
    assert int(expected.sum()) > int(start.sum())
    np.testing.assert_array_equal(nerf_map.observed.numpy(), expected.numpy())


def test_stale_region_ignores_edge_seams_and_keeps_objects():
    config = StalenessConfig(min_pixels=40)
    differ = np.zeros((68, 120), bool)
    differ[:, 30] = True  # A one-pixel seam the height of the image (68 px).
    differ[10:60, 70:72] = True  # A two-pixel seam (100 px).
    rng = np.random.default_rng(0)
    differ[rng.integers(0, 68, 60), rng.integers(0, 120, 60)] = True  # Flying pixels.
    assert differ.sum() > 200
    assert not stale_region(differ, config).any()
    blob = np.zeros_like(differ)
    blob[40:48, 90:98] = True  # 64 px: an object.
    region = stale_region(differ | blob, config)
    np.testing.assert_array_equal(region[40:48, 90:98], True)
    assert region.sum() <= blob.sum() + 8  # The seams and flying pixels stay out.
    small = np.zeros_like(differ)
    small[5:10, 5:12] = True  # 35 px: under min_pixels.
    assert not stale_region(small, config).any()
    np.testing.assert_array_equal(stale_region(small, StalenessConfig(min_pixels=35)), small)
