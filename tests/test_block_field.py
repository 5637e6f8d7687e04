"""Training the map's SDF on sparse voxel blocks (nerfcbf_drake/nerf/block_field.py): reads and
gradients are the dense grid's, `MapTrainer` trains it as it trains the dense grid, and the
pool it updates is the block grid's."""

import numpy as np
import pytest
import torch

from nerfcbf_drake.nerf import sparse_grad
from nerfcbf_drake.nerf.block_field import BlockSdfField
from nerfcbf_drake.nerf.block_fusion import fuse_blocks
from nerfcbf_drake.nerf.blocks import ALLOCATED, BLOCK, BlockGrid
from nerfcbf_drake.nerf.train import FrameSet, MapTrainer, TrainConfig

from test_block_fusion import CONFIG, T, dense_fusion, room_frames

pytestmark = pytest.mark.skipif(not sparse_grad.available("cpu"),
                                reason="needs the compiled kernel")

TRAIN = TrainConfig(w_color=0.0, n_guided=0, w_opacity=1.0, rays_per_batch=512,
                    eikonal_points=0)


def fused_pair(n=10, seed=0):
    """The dense field fused from the room's frames, its block grid fused from the same
    frames, and the frames."""
    depth, X, cam = room_frames(n, seed)
    field, weights = dense_fusion(depth, X, cam)
    nx, ny, nz = field.grid_shape
    grid = BlockGrid(field.origin, CONFIG.voxel_size, (nx, ny, nz), T)
    fuse_blocks(grid, depth, X, cam)
    frames = FrameSet(depth, np.zeros(depth.shape + (3,), np.uint8), X, cam)
    return field, weights, grid, frames


def every_block_allocated(field, weights):
    """A block grid of the dense field with every block allocated (all vertices observed, so
    its stored values are the dense grid's everywhere)."""
    grid = BlockGrid.from_dense(field.sdf.detach()[0, 0], torch.ones_like(weights, dtype=bool),
                                field.origin, CONFIG.voxel_size, T, weights=weights)
    nbx, nby, nbz = grid.block_shape
    grid.allocate(torch.cartesian_prod(torch.arange(nbx), torch.arange(nby), torch.arange(nbz)))
    assert bool((grid.state == ALLOCATED).all())
    return grid


def test_reads_and_their_pool_gradients_are_the_dense_grids():
    field, weights, _, _ = fused_pair()
    grid = every_block_allocated(field, weights)
    blocks = BlockSdfField(grid, CONFIG)
    gen = torch.Generator().manual_seed(1)
    lo, hi = field.bounds()
    span = torch.tensor(hi - lo + 0.4, dtype=torch.float32)
    points = torch.rand(30000, 3, generator=gen) * span + torch.tensor(lo - 0.2,
                                                                       dtype=torch.float32)
    np.testing.assert_allclose(blocks.query_sdf(points).detach().numpy(),
                               field.query_sdf(points).detach().numpy(), atol=2e-6)
    # The gradient each vertex receives, through the sparse sinks of both fields.
    w = torch.randn(len(points), generator=gen)
    sinks = sparse_grad.GradSink(), sparse_grad.GradSink()
    for f, sink in zip((field, blocks), sinks):
        with sparse_grad.collecting(sink):
            (w * f.query_sdf(points)).sum().backward()
    dense_grad = torch.from_numpy(sinks[0].gradient(field.sdf).grad[0])
    pool_grad = torch.from_numpy(sinks[1].gradient(blocks.sdf).grad[0]).reshape(
        -1, BLOCK, BLOCK, BLOCK)
    grid.sdf.copy_(pool_grad)  # The pool's layout: read the gradient back as a grid.
    got, _ = grid.to_dense()
    assert float(dense_grad.abs().sum()) > 0
    np.testing.assert_allclose(got.numpy(), dense_grad.numpy(), atol=1e-4, rtol=1e-4)


def test_training_on_every_block_allocated_follows_the_dense_training():
    field, weights, _, frames = fused_pair()
    grid = every_block_allocated(field, weights)
    blocks = BlockSdfField(grid, CONFIG)
    dense_trainer = MapTrainer(field, TRAIN, seed=0, seeded_ray_samples=True)
    block_trainer = MapTrainer(blocks, TRAIN, seed=0, seeded_ray_samples=True)
    for _ in range(20):
        a, b = dense_trainer.step(frames), block_trainer.step(frames)
        np.testing.assert_allclose(b["loss"], a["loss"], rtol=2e-3)
    dense = field.sdf.detach()[0, 0]
    trained, _ = grid.to_dense()  # Trained in place: the grid holds the field's pool.
    diff = (trained - dense).abs()
    moved = (dense != every_block_allocated(*fused_pair()[:2]).to_dense()[0]).float().mean()
    assert float(moved) > 0.01  # Training changed the map...
    # ...and the two agree but for rounding that Adam's normalised steps amplify at
    # vertices of near-zero gradient.
    assert float(torch.quantile(diff.flatten()[::7], 0.99)) < 1e-3
    assert float(diff.max()) < 0.02


def test_training_on_the_fused_blocks_lowers_the_loss_and_moves_only_allocated_blocks():
    field, weights, grid, frames = fused_pair()
    free_or_unknown = grid.state != ALLOCATED
    assert bool(free_or_unknown.any())
    before = grid.sdf.clone()
    table = grid.slot.clone()
    blocks = BlockSdfField(grid, CONFIG)
    trainer = MapTrainer(blocks, TrainConfig(w_color=0.0, n_guided=0, w_opacity=1.0,
                                             rays_per_batch=512), seed=0)
    first = [trainer.step(frames)["loss"] for _ in range(5)]
    for _ in range(60):
        trainer.step(frames)
    last = [trainer.step(frames)["loss"] for _ in range(5)]
    assert np.mean(last) < np.mean(first)
    assert torch.equal(grid.slot, table)  # Nothing allocated or moved.
    assert not torch.equal(grid.sdf, before)
    assert float(grid.sdf.abs().max()) <= T  # Kept in the truncation band.


def test_the_eikonal_term_on_blocks_is_zero_on_a_distance_field_and_counts_a_steeper_one():
    nx = ny = nz = 24
    v = CONFIG.voxel_size
    k, j, i = torch.meshgrid(torch.arange(nz), torch.arange(ny), torch.arange(nx),
                             indexing="ij")
    plane = (i.float() * v - 0.6)  # |grad| = 1: a wall at x = 0.6 m.
    for scale, expect in ((1.0, 0.0), (2.0, 1.0)):
        sdf = (scale * plane).clamp(-T, T)
        grid = BlockGrid.from_dense(sdf, torch.ones_like(sdf, dtype=bool), torch.zeros(3), v, T)
        trainer = MapTrainer(BlockSdfField(grid, CONFIG),
                             TrainConfig(w_color=0.0, n_guided=0, eikonal_points=4096))
        np.testing.assert_allclose(float(trainer._eikonal().detach()), expect, atol=1e-4)


def test_a_block_field_refuses_colour_guided_samples_and_a_foreign_grid():
    _, _, grid, _ = fused_pair(4)
    blocks = BlockSdfField(grid, CONFIG)
    with pytest.raises(ValueError, match="learns geometry only"):
        MapTrainer(blocks, TrainConfig())
    import dataclasses
    with pytest.raises(ValueError, match="must be the grid's"):
        BlockSdfField(grid, dataclasses.replace(CONFIG, voxel_size=0.04))
    empty = BlockGrid(torch.zeros(3), CONFIG.voxel_size, (9, 9, 9), T)
    with pytest.raises(ValueError, match="no allocated block"):
        BlockSdfField(empty, CONFIG)


# -- rendering a field on blocks (`RenderBlocks.from_grid`) ---------------------------------

def _views(n, seed):
    from nerfcbf_drake.camera import planar_poses_to_X_WC
    rng = np.random.default_rng(seed)
    return planar_poses_to_X_WC(np.column_stack([
        rng.uniform(0.4, 3.7, n), rng.uniform(0.4, 2.5, n), rng.uniform(0.3, 1.4, n),
        rng.uniform(-np.pi, np.pi, n)]))


def _render_both(dense_field, observed, block_field, X, closed=None):
    from nerfcbf_drake.camera import cbf_camera_config
    from nerfcbf_drake.nerf.fast_render import FastDepthRenderer, FastRenderConfig
    cam = cbf_camera_config()
    config = FastRenderConfig(backend="c")
    dense = FastDepthRenderer(dense_field, config, observed, closed_faces=closed)
    blocks = FastDepthRenderer(block_field, config, closed_faces=closed)
    assert blocks.field_sdf is None and blocks.blocks is not None
    out = []
    for r in (dense, blocks):
        depth, acc = r.render(X, cam)
        out.append((depth.numpy(), acc.numpy(), r.render_min_depth(X, cam),
                    r.cameras_in_solid(X)))
    return out


def test_a_trained_block_field_renders_the_dense_snapshot_bit_for_bit():
    field, weights, grid, frames = fused_pair()
    blocks = BlockSdfField(grid, CONFIG)
    trainer = MapTrainer(blocks, TrainConfig(w_color=0.0, n_guided=0, rays_per_batch=256),
                         seed=0)
    for _ in range(10):
        trainer.step(frames)
    # The dense grid holding what the blocks hold (unobserved vertices as the blocks store
    # them; the renderer makes them solid in both).
    sdf, observed = grid.to_dense()
    with torch.no_grad():
        field.sdf[0, 0] = sdf
    X = _views(30, seed=5)
    (d0, a0, m0, s0), (d1, a1, m1, s1) = _render_both(field, observed, blocks, X)
    assert np.isfinite(d0).mean() > 0.5
    np.testing.assert_array_equal(d1, d0)
    np.testing.assert_array_equal(a1, a0)
    np.testing.assert_array_equal(m1, m0)
    np.testing.assert_array_equal(s1, s0)


def test_closed_faces_render_as_walls_on_blocks_as_on_the_dense_grid():
    from test_blocks import sphere_room_field
    field, observed = sphere_room_field()  # Open: no walls, a slab never observed.
    sdf = field.sdf.detach()[0, 0]
    grid = BlockGrid.from_dense(sdf, observed, field.origin, 0.05, T)
    config = type(CONFIG)(voxel_size=0.05, padding=0.0, truncation=T)
    blocks = BlockSdfField(grid, config)
    from nerfcbf_drake.camera import planar_poses_to_X_WC
    rng = np.random.default_rng(2)
    X = planar_poses_to_X_WC(np.column_stack([rng.uniform(0.2, 1.5, 20),
                                              rng.uniform(0.2, 1.7, 20),
                                              rng.uniform(0.2, 1.3, 20),
                                              rng.uniform(-np.pi, np.pi, 20)]))
    closed = np.array([[True, False], [False, True], [True, True]])
    (d0, a0, m0, _), (d1, a1, m1, _) = _render_both(field, observed, blocks, X, closed)
    np.testing.assert_array_equal(d1, d0)
    np.testing.assert_array_equal(m1, m0)
    (o0, _, _, _), (o1, _, _, _) = _render_both(field, observed, blocks, X)
    np.testing.assert_array_equal(o1, o0)
    assert not np.array_equal(o1, d1)  # Closing the faces changed what the views see.


# -- a map built on blocks, saved and loaded ------------------------------------------------

def test_a_block_build_maps_the_box_room_and_round_trips_through_its_checkpoint(tmp_path):
    from nerfcbf_drake.camera import cbf_camera_config
    from nerfcbf_drake.nerf.build import BuildConfig, build_map
    from nerfcbf_drake.nerf.checkpoint import MapCheckpointError, load_map, read_payload, \
        save_map
    from nerfcbf_drake.nerf.evaluation import depth_metrics, heldout_poses
    from nerfcbf_drake.nerf.synthetic import small_box_scene
    from nerfcbf_drake.rendering import SceneRenderer
    scene = small_box_scene()
    config = BuildConfig(minutes=1.0, max_iterations=60, eval_every=30, storage="blocks",
                         calibration_views=60, coverage_views=0)
    nerf_map = build_map(scene, config, progress=False)
    assert isinstance(nerf_map.field, BlockSdfField) and nerf_map.observed is None
    meta = nerf_map.metadata
    assert meta["storage"] == "blocks" and meta["iterations"] == 60
    assert 0.5 < meta["observed_fraction"] < 1.0
    # Judged against Drake's true depth at views the scan never took.
    cam = cbf_camera_config()
    X = heldout_poses(scene, 8, seed=11)
    m = depth_metrics(nerf_map.render_depth(X, cam), SceneRenderer(scene, cam).render_depth(X),
                      cam)
    assert m["depth_l1"] < 0.03 and m["hole_fraction"] < 0.05, m
    path = save_map(nerf_map, tmp_path / "blocks.pt")
    loaded = load_map(path, scene=scene)
    assert isinstance(loaded.field, BlockSdfField)
    assert loaded.field.grid.weight is None  # Not saved; made again if fusion continues.
    assert meta["blocks_allocated"] == loaded.field.grid.allocated > 0
    assert meta["block_training_bytes_estimate"] > 0
    np.testing.assert_array_equal(loaded.render_depth(X, cam), nerf_map.render_depth(X, cam))
    np.testing.assert_array_equal(loaded.render_min_depth(X, cam),
                                  nerf_map.render_min_depth(X, cam))
    assert loaded.calibrated_margin == nerf_map.calibrated_margin
    # Recalibrating a block map (build_room1_map --calibrate-only) keeps it on blocks.
    from diagrams.build_room1_map import _calibrate_only
    assert _calibrate_only(scene, path, tmp_path / "recalibrated.pt", config) == 0
    again = load_map(tmp_path / "recalibrated.pt", scene=scene)
    assert again.on_blocks and again.calibrated_margin == loaded.calibrated_margin
    np.testing.assert_array_equal(again.render_depth(X, cam), loaded.render_depth(X, cam))
    # A tampered pool is refused, as a dense checkpoint's tensors are.
    import gzip
    import io
    payload = read_payload(path)
    payload["state_dict"]["sdf"][0, 0, 0, 0] += 0.01
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    (tmp_path / "bad.pt").write_bytes(gzip.compress(buffer.getvalue()))
    with pytest.raises(MapCheckpointError, match="checksum mismatch"):
        load_map(tmp_path / "bad.pt", scene=scene)


def test_a_block_build_refuses_left_out_regions_and_an_unknown_storage():
    from nerfcbf_drake.errors import UserError
    from nerfcbf_drake.nerf.build import BuildConfig, build_map, plan_build
    from nerfcbf_drake.nerf.scan import ExcludeBox
    from nerfcbf_drake.nerf.synthetic import small_box_scene
    scene = small_box_scene()
    config = BuildConfig(storage="blocks", minutes=0.2)
    config.scan.exclude_boxes = [ExcludeBox(center=[0.0, 0.0, 1.0], size=[0.5, 0.5, 0.5])]
    with pytest.raises(UserError, match="cannot leave regions out"):
        build_map(scene, config, progress=False)
    with pytest.raises(ValueError, match="storage must be one of dense, blocks"):
        plan_build(scene, BuildConfig(storage="voxels"), progress=False)


# -- tracking on a map on blocks (episodes with mapping off) --------------------------------

def test_tracking_on_blocks_finds_the_pose_tracking_on_the_same_dense_map_finds():
    from nerfcbf_drake.camera import cbf_camera_config
    from nerfcbf_drake.nerf.map import NerfMap
    from nerfcbf_drake.nerf.slam import NerfSlamCore
    field, weights, grid, _ = fused_pair(16, seed=4)
    blocks_map = NerfMap(BlockSdfField(grid, CONFIG))
    sdf, observed = grid.to_dense()
    with torch.no_grad():
        field.sdf[0, 0] = sdf
    dense_map = NerfMap(field, observed=observed)
    assert blocks_map.has_observed and blocks_map.on_blocks and not dense_map.on_blocks
    depth, X, _ = room_frames(16, seed=4)
    cam = cbf_camera_config()
    rng = np.random.default_rng(0)
    errors = []
    for n in range(4, 10):
        guess = X[n].copy()
        guess[:3, 3] += rng.normal(0, 0.03, 3) * [1, 1, 0]
        poses = []
        for nerf_map in (dense_map, blocks_map):
            core = NerfSlamCore(nerf_map, cam, seed=n)
            poses.append(core.track(None, depth[n], guess))
            fit = core.last_fit
            assert fit["points"] > 0
        errors.append(np.linalg.norm(poses[1][:3, 3] - X[n][:3, 3]))
        np.testing.assert_allclose(poses[1], poses[0], atol=2e-4)
    assert np.median(errors) < 0.02  # ...and it finds the true pose, not merely the same.
    # Unexplored pixels and observed weights read the blocks' observed bits.
    w_dense = dense_map.renderer.observed_weight(torch.rand(500, 3) * 4)
    w_blocks = blocks_map.renderer.observed_weight(torch.rand(500, 3) * 4)
    assert w_dense.shape == w_blocks.shape
    p = torch.rand(2000, 3) * torch.tensor([4.1, 2.9, 1.7])
    np.testing.assert_allclose(blocks_map.renderer.observed_weight(p).numpy(),
                               dense_map.renderer.observed_weight(p).numpy(), atol=1e-5)


def test_a_map_on_blocks_maps_online_in_every_mode_and_moves_no_window():
    from nerfcbf_drake.camera import cbf_camera_config
    from nerfcbf_drake.dynamics import SingleIntegratorModel
    from nerfcbf_drake.nerf.map import NerfMap
    from nerfcbf_drake.nerf.slam import NerfSlamCore
    from nerfcbf_drake.nerf_slam import NerfSlam
    _, _, grid, _ = fused_pair(4)
    nerf_map = NerfMap(BlockSdfField(grid, CONFIG),
                       scene={"bounds_lo": [-5.0, -5.0, -1.0], "bounds_hi": [9.0, 9.0, 3.0]})
    assert nerf_map.closed_faces.any() and nerf_map.window_offset([2.0, 1.0, 1.0], 10.0) is None
    core = NerfSlamCore(nerf_map, cbf_camera_config())
    model = SingleIntegratorModel()
    for mode in ("thread", "inline", "off"):
        NerfSlam(model, core, np.zeros(model.state_size), mapping=mode)
    depth, X, _ = room_frames(6, seed=2)
    version = nerf_map.version
    color = np.zeros(depth.shape[1:] + (3,), np.uint8)
    assert core.after_tracking(color, depth[5], X[5])  # The first frame is a keyframe...
    assert nerf_map.version > version  # ...fused, refined and committed inline.
