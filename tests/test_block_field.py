"""Training the map's SDF and colour on sparse voxel blocks (nerfcbf_drake/nerf/block_field.py):
reads and gradients are the dense grids', `MapTrainer` trains it as it trains the dense grid,
and the pool it updates is the block grid's."""

import dataclasses

import numpy as np
import pytest
import torch
from test_block_fusion import CONFIG, HI, LO, T, dense_fusion, room_frames

from nerfcbf_drake.nerf import kernel, sparse_grad
from nerfcbf_drake.nerf.block_field import BlockSdfField, color_ratio
from nerfcbf_drake.nerf.block_fusion import fuse_blocks
from nerfcbf_drake.nerf.blocks import ALLOCATED, BLOCK, BlockGrid
from nerfcbf_drake.nerf.field import SdfGridField
from nerfcbf_drake.nerf.train import FrameSet, MapTrainer, TrainConfig

pytestmark = pytest.mark.skipif(
    not sparse_grad.available("cpu"), reason="needs the compiled kernel"
)

TRAIN = TrainConfig(w_color=0.0, n_guided=0, w_opacity=1.0, rays_per_batch=512, eikonal_points=0)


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
    grid = BlockGrid.from_dense(
        field.sdf.detach()[0, 0],
        torch.ones_like(weights, dtype=bool),
        field.origin,
        CONFIG.voxel_size,
        T,
        weights=weights,
    )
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
    points = torch.rand(30000, 3, generator=gen) * span + torch.tensor(
        lo - 0.2, dtype=torch.float32
    )
    np.testing.assert_allclose(
        blocks.query_sdf(points).detach().numpy(),
        field.query_sdf(points).detach().numpy(),
        atol=2e-6,
    )
    # The gradient each vertex receives, through the sparse sinks of both fields.
    w = torch.randn(len(points), generator=gen)
    sinks = sparse_grad.GradSink(), sparse_grad.GradSink()
    for f, sink in zip((field, blocks), sinks):
        with sparse_grad.collecting(sink):
            (w * f.query_sdf(points)).sum().backward()
    dense_grad = torch.from_numpy(sinks[0].gradient(field.sdf).grad[0])
    pool_grad = torch.from_numpy(sinks[1].gradient(blocks.sdf).grad[0]).reshape(
        -1, BLOCK, BLOCK, BLOCK
    )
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
    trainer = MapTrainer(
        blocks, TrainConfig(w_color=0.0, n_guided=0, w_opacity=1.0, rays_per_batch=512), seed=0
    )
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
    k, j, i = torch.meshgrid(torch.arange(nz), torch.arange(ny), torch.arange(nx), indexing="ij")
    plane = i.float() * v - 0.6  # |grad| = 1: a wall at x = 0.6 m.
    for scale, expect in ((1.0, 0.0), (2.0, 1.0)):
        sdf = (scale * plane).clamp(-T, T)
        grid = BlockGrid.from_dense(sdf, torch.ones_like(sdf, dtype=bool), torch.zeros(3), v, T)
        trainer = MapTrainer(
            BlockSdfField(grid, CONFIG), TrainConfig(w_color=0.0, n_guided=0, eikonal_points=4096)
        )
        np.testing.assert_allclose(float(trainer._eikonal().detach()), expect, atol=1e-4)


def test_a_block_field_refuses_guided_samples_colour_without_a_pool_and_a_foreign_grid():
    _, _, grid, _ = fused_pair(4)
    blocks = BlockSdfField(grid, CONFIG)
    with pytest.raises(ValueError, match="map-guided samples"):
        MapTrainer(blocks, TrainConfig(n_guided=4))
    MapTrainer(blocks, TrainConfig())  # Colour is learned on blocks.
    with pytest.raises(ValueError, match="geometry only"):
        MapTrainer(BlockSdfField(grid, CONFIG, color=False), TrainConfig(w_color=0.2))
    with pytest.raises(ValueError, match="must be the grid's"):
        BlockSdfField(grid, dataclasses.replace(CONFIG, voxel_size=0.04))
    empty = BlockGrid(torch.zeros(3), CONFIG.voxel_size, (9, 9, 9), T)
    with pytest.raises(ValueError, match="no allocated block"):
        BlockSdfField(empty, CONFIG)


# -- colour on blocks --------------------------------------------------------------------
COLOR_CONFIG = dataclasses.replace(CONFIG, color_voxel_size=2 * CONFIG.voxel_size)


@pytest.mark.parametrize(
    "voxel, colour, ratio",
    [
        (0.04, 0.08, 2),
        (0.09, 0.08, 2),
        (0.04, 0.16, 4),
        (0.04, 0.3, 8),
        (0.04, 1.0, 8),
        (0.05, 0.04, 2),
    ],
)
def test_the_colour_spacing_on_blocks_is_a_power_of_two_of_the_voxel(voxel, colour, ratio):
    config = dataclasses.replace(CONFIG, voxel_size=voxel, color_voxel_size=colour)
    assert color_ratio(config) == ratio
    grid = BlockGrid(torch.zeros(3), voxel, (20, 20, 20), T)
    grid.allocate([[0, 0, 0]])
    field = BlockSdfField(grid, config)
    assert field.config.color_voxel_size == pytest.approx(ratio * voxel)  # What it uses.
    assert tuple(field.color_grid.shape) == (
        1,
        config.color_features,
        1,
        BLOCK // ratio,
        (BLOCK // ratio) ** 2,
    )


def colour_pair(seed=0):
    """A dense field with random colour features and its block field (every block
    allocated) holding the same features and decoder."""
    field, weights, _, _ = fused_pair(4)
    dense = SdfGridField(LO, HI, COLOR_CONFIG)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        dense.sdf.copy_(field.sdf)
        dense.color_grid.copy_(torch.randn(dense.color_grid.shape, generator=gen))
    blocks = BlockSdfField(every_block_allocated(field, weights), COLOR_CONFIG)
    blocks.color_from_dense(dense.color_grid)
    blocks.decoder.load_state_dict(dense.decoder.state_dict())
    return dense, blocks, gen


def test_colour_reads_and_their_pool_gradients_are_the_dense_grids():
    dense, blocks, gen = colour_pair()
    assert blocks.color_voxel_size == pytest.approx(dense.config.color_voxel_size)
    # Points whose colour cell lies inside the dense colour grid (its extent ends within a
    # colour voxel of the SDF grid's; past it the dense grid reads zero features).
    cz, cy, cx = dense.color_grid.shape[2:]
    top = (torch.tensor([cx, cy, cz]) - 1) * dense.config.color_voxel_size
    points = torch.rand(20000, 3, generator=gen) * top + dense.origin
    np.testing.assert_allclose(
        blocks.query_color(points).detach().numpy(),
        dense.query_color(points).detach().numpy(),
        atol=1e-5,
    )
    # The features' gradient (the decoder's ReLUs would flip on float rounding).
    w = torch.randn(len(points), dense.color_grid.shape[1], generator=gen)
    dense_features = dense._sample(dense.color_grid, dense.config.color_voxel_size, points, 0.0)
    sinks = sparse_grad.GradSink(), sparse_grad.GradSink()
    for features, sink in zip(
        (
            lambda: dense._sample(dense.color_grid, dense.config.color_voxel_size, points, 0.0),
            lambda: blocks.color_features(points),
        ),
        sinks,
    ):
        with sparse_grad.collecting(sink):
            (features() * w).sum().backward()
    np.testing.assert_allclose(
        blocks.color_features(points).detach().numpy(), dense_features.detach().numpy(), atol=5e-5
    )
    g_dense = sinks[0].gradient(dense.color_grid).dense()  # (C, cz*cy*cx)
    g_blocks = sinks[1].gradient(blocks.color_grid).dense()  # (C, S * side^3)
    # Each block colour vertex's gradient is its dense vertex's.
    side = blocks.color_side
    slots = blocks._block_of_slot()
    r = torch.arange(side)
    kk, jj, ii = torch.meshgrid(r, r, r, indexing="ij")
    ijk = slots[:, None, :] * side + torch.stack([ii, jj, kk], -1).reshape(1, -1, 3)
    ijk = ijk.reshape(-1, 3)
    inside = (ijk < torch.tensor([cx, cy, cz])).all(-1)
    flat = (ijk[:, 2] * cy + ijk[:, 1]) * cx + ijk[:, 0]
    np.testing.assert_allclose(
        g_blocks[:, inside.numpy()], g_dense[:, flat[inside].numpy()], atol=5e-5
    )
    assert np.abs(g_blocks[:, ~inside.numpy()]).max() == 0.0  # Nothing reaches past it.


def test_colour_outside_allocated_blocks_reads_zero_features_and_takes_no_gradient():
    # 3^3 blocks: a sphere in block (0, 0, 0) (allocated), block (2, 2, 2) never observed
    # (unknown), the rest observed empty space (free).
    v = COLOR_CONFIG.voxel_size
    ijk = torch.stack(torch.meshgrid(*[torch.arange(24)] * 3, indexing="ij"), -1).float()
    sdf = ((ijk - 3.5).norm(dim=-1) * v - 0.1).clamp(-T, T)  # (z, y, x) order; symmetric.
    observed = torch.ones_like(sdf, dtype=torch.bool)
    observed[16:, 16:, 16:] = False
    grid = BlockGrid.from_dense(sdf, observed, torch.zeros(3), v, T)
    assert grid.state[0, 0, 0] == ALLOCATED and grid.allocated == 1
    blocks = BlockSdfField(grid, COLOR_CONFIG)
    with torch.no_grad():
        blocks.color_grid.fill_(1.0)
    centre = torch.tensor([3.3, 3.3, 3.3]) * v
    points = torch.stack(
        [
            centre,
            centre + 8 * v,  # allocated, free
            centre + 16 * v,  # unknown
            torch.full((3,), -1.0),
        ]
    )  # past the grid
    sink = sparse_grad.GradSink()
    with sparse_grad.collecting(sink):
        features = blocks.color_features(points)
        features.sum().backward()
    np.testing.assert_allclose(features.detach().numpy()[0], 1.0, atol=1e-6)
    np.testing.assert_allclose(features.detach().numpy()[1:], 0.0)
    assert sink.pending(blocks.color_grid) == 8  # Only the allocated block's corners.
    # A geometry-only field reads grey, without gradient.
    grey = BlockSdfField(grid, COLOR_CONFIG, color=False).query_color(points)
    np.testing.assert_allclose(grey.numpy(), 0.5)


def test_colour_is_learned_on_blocks_and_follows_the_grown_pool():
    depth, X, cam = room_frames(6)
    grid = BlockGrid(torch.zeros(3), CONFIG.voxel_size, (83, 59, 35), T)
    fuse_blocks(grid, depth[:3], X[:3], cam)
    blocks = BlockSdfField(grid, COLOR_CONFIG)
    rgb = np.zeros(depth.shape + (3,), np.uint8)
    rgb[..., 0] = 200  # A red room.
    frames = FrameSet(depth, rgb, X, cam)
    trainer = MapTrainer(blocks, TrainConfig(n_guided=0, rays_per_batch=512, w_color=1.0))
    first = trainer.step(frames)["color"]
    for _ in range(40):
        last = trainer.step(frames)["color"]
    assert last < 0.6 * first
    # Fusion allocates more blocks: the colour pool grows with the SDF's, keeps what it
    # learned, and training goes on over the new slots.
    n0 = grid.allocated
    learned = blocks.color_grid.detach().clone()
    fuse_blocks(grid, depth[3:], X[3:], cam)
    assert grid.allocated > n0 and blocks.sync()
    assert blocks.color_grid.shape[2] == grid.allocated
    assert torch.equal(blocks.color_grid.detach()[:, :, :n0], learned)
    assert float(blocks.color_grid.detach()[:, :, n0:].abs().max()) == 0.0
    for _ in range(5):
        trainer.step(frames, [3, 4, 5])
    assert trainer.grid_optimizers[1].params[0] is blocks.color_grid
    assert float(blocks.color_grid.detach()[:, :, n0:].abs().max()) > 0.0


@pytest.mark.skipif(not kernel.has_block_lookup(), reason="needs the block lookup kernel")
def test_the_kernel_lookups_are_the_torch_ones_with_their_gradients():
    """SDF and colour reads by the C kernel against the torch reference: values, pool
    gradients (through sinks) and point gradients, at points inside, outside, at the far
    faces and in blocks without a slot, and with blocks allocated after the colour pool."""
    _, _, grid, _ = fused_pair(4)
    blocks = BlockSdfField(grid, COLOR_CONFIG)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        blocks.color_grid.normal_(generator=gen)
    extra = (grid.state != ALLOCATED).nonzero()[:3].flip(-1)  # newest slots: no colour yet.
    grid.allocate(extra)
    lo, hi = blocks.bounds()
    span = torch.tensor(hi - lo, dtype=torch.float32)
    points = torch.rand(5000, 3, generator=gen) * (span + 0.4) + torch.tensor(
        lo - 0.2, dtype=torch.float32
    )
    faces = torch.tensor(lo, dtype=torch.float32) + span * torch.tensor([1.0, 0.5, 1.0])
    far = torch.tensor([[1e9, 0.0, 0.0], [0.0, -1e9, 0.5]])  # far outside: fill, no gradient
    points = torch.cat([points, faces[None], torch.tensor(lo, dtype=torch.float32)[None], far])
    for read, reference, pool in (
        (blocks.color_features, blocks._color_features_torch, lambda: blocks.color_grid),
        (blocks.query_sdf, blocks._query_sdf_torch, lambda: blocks.sdf),
    ):
        if read == blocks.query_sdf:
            assert blocks.sync()  # The SDF reads the grown pool (the colour read it as 0).
        results = []
        for f in (read, reference):
            p = points.clone().requires_grad_(True)
            sink = sparse_grad.GradSink()
            with sparse_grad.collecting(sink):
                out = f(p)
                w = torch.randn(out.shape, generator=torch.Generator().manual_seed(5))
                (out * w).sum().backward()
            results.append((out.detach().numpy(), p.grad.numpy(), sink.gradient(pool()).dense()))
        (a, ga, pa), (b, gb, pb) = results
        np.testing.assert_allclose(a, b, atol=2e-6)
        np.testing.assert_allclose(ga, gb, atol=2e-4, rtol=1e-4)
        np.testing.assert_allclose(pa, pb, atol=2e-6)
    # Tracking's read: no pool gradient, points' only.
    p = points.clone().requires_grad_(True)
    blocks.query_sdf(p, detach_pool=True).sum().backward()
    assert p.grad is not None and blocks.sdf.grad is None


# -- rendering a field on blocks (`RenderBlocks.from_grid`) ---------------------------------


def _views(n, seed):
    from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC

    rng = np.random.default_rng(seed)
    return planar_poses_to_X_WC(
        np.column_stack(
            [
                rng.uniform(0.4, 3.7, n),
                rng.uniform(0.4, 2.5, n),
                rng.uniform(0.3, 1.4, n),
                rng.uniform(-np.pi, np.pi, n),
            ]
        )
    )


def _render_both(dense_field, observed, block_field, X, closed=None):
    from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer, FastRenderConfig
    from nerfcbf_drake.sensing.camera import cbf_camera_config

    cam = cbf_camera_config()
    config = FastRenderConfig(backend="c")
    dense = FastDepthRenderer(dense_field, config, observed, closed_faces=closed)
    blocks = FastDepthRenderer(block_field, config, closed_faces=closed)
    assert blocks.field_sdf is None and blocks.blocks is not None
    out = []
    for r in (dense, blocks):
        depth, acc = r.render(X, cam)
        out.append((depth.numpy(), acc.numpy(), r.render_min_depth(X, cam), r.cameras_in_solid(X)))
    return out


def test_a_trained_block_field_renders_the_dense_snapshot_bit_for_bit():
    field, weights, grid, frames = fused_pair()
    blocks = BlockSdfField(grid, CONFIG)
    trainer = MapTrainer(blocks, TrainConfig(w_color=0.0, n_guided=0, rays_per_batch=256), seed=0)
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
    from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC

    rng = np.random.default_rng(2)
    X = planar_poses_to_X_WC(
        np.column_stack(
            [
                rng.uniform(0.2, 1.5, 20),
                rng.uniform(0.2, 1.7, 20),
                rng.uniform(0.2, 1.3, 20),
                rng.uniform(-np.pi, np.pi, 20),
            ]
        )
    )
    closed = np.array([[True, False], [False, True], [True, True]])
    (d0, a0, m0, _), (d1, a1, m1, _) = _render_both(field, observed, blocks, X, closed)
    np.testing.assert_array_equal(d1, d0)
    np.testing.assert_array_equal(m1, m0)
    (o0, _, _, _), (o1, _, _, _) = _render_both(field, observed, blocks, X)
    np.testing.assert_array_equal(o1, o0)
    assert not np.array_equal(o1, d1)  # Closing the faces changed what the views see.


# -- a map built on blocks, saved and loaded ------------------------------------------------


@pytest.mark.slow
def test_a_block_build_maps_the_box_room_and_round_trips_through_its_checkpoint(tmp_path):
    from box_rooms import small_box_scene

    from nerfcbf_drake.nerf.accuracy import depth_metrics, heldout_poses
    from nerfcbf_drake.nerf.build import BuildConfig, build_map
    from nerfcbf_drake.nerf.checkpoint import MapCheckpointError, load_map, read_payload, save_map
    from nerfcbf_drake.sensing.camera import cbf_camera_config
    from nerfcbf_drake.sensing.drake_render import SceneRenderer

    scene = small_box_scene()
    config = BuildConfig(
        minutes=5.0,  # A bound, not the budget: 60 iterations end it (a loaded machine too).
        max_iterations=60,
        eval_every=30,
        storage="blocks",
        calibration_views=20,  # The margin is not what this test checks.
        coverage_views=0,
    )
    nerf_map = build_map(scene, config, progress=False)
    assert isinstance(nerf_map.field, BlockSdfField) and nerf_map.observed is None
    meta = nerf_map.metadata
    assert meta["storage"] == "blocks" and meta["iterations"] == 60
    assert 0.5 < meta["observed_fraction"] < 1.0
    # Judged against Drake's true depth at views the scan never took.
    cam = cbf_camera_config()
    X = heldout_poses(scene, 8, seed=11)
    m = depth_metrics(nerf_map.render_depth(X, cam), SceneRenderer(scene, cam).render_depth(X), cam)
    assert m["depth_l1"] < 0.03 and m["hole_fraction"] < 0.05, m
    # Colour is learned on the blocks: the held-out colour beats a grey map's by far.
    assert nerf_map.field.has_color
    assert meta["heldout_color_l1"] < 0.6 * meta["heldout_color_l1_grey"], meta
    path = save_map(nerf_map, tmp_path / "blocks.pt")
    loaded = load_map(path, scene=scene)
    assert isinstance(loaded.field, BlockSdfField)
    assert loaded.field.grid.weight is None  # Not saved; made again if fusion continues.
    assert meta["blocks_allocated"] == loaded.field.grid.allocated > 0
    assert meta["block_training_bytes_estimate"] > 0
    np.testing.assert_array_equal(loaded.render_depth(X, cam), nerf_map.render_depth(X, cam))
    np.testing.assert_array_equal(
        loaded.render_min_depth(X, cam), nerf_map.render_min_depth(X, cam)
    )
    np.testing.assert_array_equal(
        loaded.render_color(X[:2], cam), nerf_map.render_color(X[:2], cam)
    )
    assert loaded.calibrated_margin == nerf_map.calibrated_margin
    # Recalibrating a block map (build_room1_map --calibrate-only) keeps it on blocks.
    from diagrams.build_room1_map import _calibrate_only

    assert _calibrate_only(scene, path, tmp_path / "recalibrated.pt", config) == 0
    again = load_map(tmp_path / "recalibrated.pt", scene=scene)
    assert isinstance(again.field, BlockSdfField)
    assert again.calibrated_margin == loaded.calibrated_margin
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


def test_a_block_build_without_the_colour_loss_makes_no_colour_pool():
    from box_rooms import small_box_scene

    from nerfcbf_drake.nerf.accuracy import heldout_poses
    from nerfcbf_drake.nerf.build import BuildConfig, _fuse_block_map
    from nerfcbf_drake.nerf.field import FieldConfig
    from nerfcbf_drake.sensing.camera import cbf_camera_config
    from nerfcbf_drake.sensing.drake_render import SceneRenderer

    scene = small_box_scene()
    cam = cbf_camera_config()
    X = heldout_poses(scene, 4, seed=3)
    depths = SceneRenderer(scene, cam).render_depth(X)
    for w_color, has in ((0.2, True), (0.0, False)):
        config = BuildConfig(storage="blocks")
        config.train = dataclasses.replace(config.train, w_color=w_color)
        nerf_map = _fuse_block_map(
            scene, FieldConfig(), scene.bounds, depths, X, cam, config, 0.0, False
        )
        field = nerf_map.field
        assert field.has_color == has
        assert field.color_grid.shape[2] == (field.grid.allocated if has else 0)


def test_a_block_build_refuses_left_out_regions_and_an_unknown_storage():
    from box_rooms import small_box_scene

    from nerfcbf_drake.errors import UserError
    from nerfcbf_drake.nerf.build import BuildConfig, build_map, plan_build
    from nerfcbf_drake.nerf.scan import ExcludeBox

    scene = small_box_scene()
    config = BuildConfig(storage="blocks", minutes=0.2)
    config.scan.exclude_boxes = [ExcludeBox(center=[0.0, 0.0, 1.0], size=[0.5, 0.5, 0.5])]
    with pytest.raises(UserError, match="cannot leave regions out"):
        build_map(scene, config, progress=False)
    with pytest.raises(ValueError, match="storage must be one of dense, blocks"):
        plan_build(scene, BuildConfig(storage="voxels"), progress=False)


# -- tracking on a map on blocks (episodes with mapping off) --------------------------------


def test_tracking_on_blocks_finds_the_pose_tracking_on_the_same_dense_map_finds():
    from nerfcbf_drake.nerf.map import NerfMap
    from nerfcbf_drake.sensing.camera import cbf_camera_config
    from nerfcbf_drake.slam.core import NerfSlamCore

    field, weights, grid, _ = fused_pair(16, seed=4)
    blocks_map = NerfMap(BlockSdfField(grid, CONFIG))
    sdf, observed = grid.to_dense()
    with torch.no_grad():
        field.sdf[0, 0] = sdf
    dense_map = NerfMap(field, observed=observed)
    assert blocks_map.has_observed and isinstance(blocks_map.field, BlockSdfField)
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
    np.testing.assert_allclose(
        blocks_map.renderer.observed_weight(p).numpy(),
        dense_map.renderer.observed_weight(p).numpy(),
        atol=1e-5,
    )


def test_a_map_on_blocks_maps_online_in_every_mode_and_grows_its_grid_instead_of_a_window():
    from nerfcbf_drake.nerf.map import NerfMap
    from nerfcbf_drake.robots.dynamics import SingleIntegratorModel
    from nerfcbf_drake.sensing.camera import cbf_camera_config
    from nerfcbf_drake.slam.core import NerfSlamCore
    from nerfcbf_drake.slam.system import NerfSlam

    _, _, grid, _ = fused_pair(4)
    nerf_map = NerfMap(
        BlockSdfField(grid, CONFIG),
        scene={"bounds_lo": [-5.0, -5.0, -1.0], "bounds_hi": [9.0, 9.0, 3.0]},
    )
    assert nerf_map.closed_faces.any()
    shape = grid.shape
    core = NerfSlamCore(nerf_map, cbf_camera_config())
    model = SingleIntegratorModel()
    for mode in ("thread", "inline", "off"):
        NerfSlam(model, core, np.zeros(model.state_size), mapping=mode)
    depth, X, _ = room_frames(6, seed=2)
    version = nerf_map.version
    color = np.zeros(depth.shape[1:] + (3,), np.uint8)
    assert core.after_tracking(color, depth[5], X[5])  # The first frame is a keyframe...
    assert nerf_map.version > version  # ...fused, refined and committed inline.
    # The map grew to the camera's surroundings by extending its grid (no window moved: the
    # grid it has is the one it was built on, larger).
    assert nerf_map.growths == 1 and nerf_map.field.grid is grid
    assert all(n >= m for n, m in zip(grid.shape, shape)) and grid.shape != shape


def test_the_eikonal_vertices_near_surface_points_are_the_same_on_both_storages():
    """`MapField.eikonal_values(near=...)`: from the same generator, the dense grid and its
    blocks (every block allocated) draw the same vertices around the points, so their
    values agree; the vertices lie within the reach of a point."""
    field, weights, _, _ = fused_pair(4)
    blocks = BlockSdfField(every_block_allocated(field, weights), CONFIG)
    near = torch.tensor([[1.0, 1.2, 0.8], [2.5, 0.6, 1.1]])
    a, b = (
        f.eikonal_values(500, torch.Generator().manual_seed(3), near, 2) for f in (field, blocks)
    )
    assert a.shape == b.shape == (7, 500)
    np.testing.assert_allclose(a.detach().numpy(), b.detach().numpy(), atol=1e-6)
    # The centres (row 0) are vertices within 2 voxels (per axis) of a point.
    v = CONFIG.voxel_size
    points = field.vertex_points().reshape(-1, 3)
    sdf = field.sdf.detach().reshape(-1)
    gap = (points[:, None] - near[None]).abs().amax(-1).min(-1).values
    within = set(np.round(sdf[gap <= 2.5 * v].numpy(), 6).tolist())
    assert set(np.round(a[0].detach().numpy(), 6).tolist()) <= within
    # Without points: vertices anywhere inside (the build's rule), others than near them.
    anywhere = field.eikonal_values(500, torch.Generator().manual_seed(3))
    assert anywhere.shape == (7, 500) and not torch.equal(anywhere, a)


def test_a_map_that_may_not_grow_keeps_its_grid_and_one_that_may_grows_it():
    """`GrowthConfig.grow = False` (`--fixed-map-window`): the map does not grow, on blocks as
    on a dense map; with it, `NerfSlamCore.cover` extends a block map's grid to the
    camera's surroundings within the scene."""
    from nerfcbf_drake.nerf.map import GrowthConfig, NerfMap
    from nerfcbf_drake.sensing.camera import cbf_camera_config
    from nerfcbf_drake.slam.core import MappingConfig, NerfSlamCore

    _, _, grid, _ = fused_pair(4)
    nerf_map = NerfMap(
        BlockSdfField(grid, CONFIG),
        scene={"bounds_lo": [-5.0, -5.0, -1.0], "bounds_hi": [9.0, 9.0, 3.0]},
    )
    shape, X = grid.shape, room_frames(4)[1][0]
    fixed = NerfSlamCore(
        nerf_map, cbf_camera_config(), mapping=MappingConfig(growth=GrowthConfig(grow=False))
    )
    assert not fixed.cover(X) and grid.shape == shape and nerf_map.growths == 0
    core = NerfSlamCore(nerf_map, cbf_camera_config())
    cam = cbf_camera_config()
    before, version = nerf_map.render_depth(X[None], cam), nerf_map.version
    assert core.cover(X) and nerf_map.growths == 1 and grid.shape != shape
    lo, hi = nerf_map.field.bounds()
    reach = cbf_camera_config().depth_max + CONFIG.truncation
    want_lo = np.maximum(X[:3, 3] - reach, [-5.0, -5.0, -1.0])
    want_hi = np.minimum(X[:3, 3] + reach, [9.0, 9.0, 3.0])
    assert np.all(lo <= want_lo + 1e-6) and np.all(hi >= want_hi - 1e-6)
    assert not core.cover(X)  # Held now: nothing more to grow.
    # The last snapshot stays a consistent view of the map before it grew (no commit on the
    # control thread: the next one, after fusion or training, shows the grown grid).
    assert nerf_map.version == version
    np.testing.assert_array_equal(nerf_map.render_depth(X[None], cam), before)
    nerf_map.commit()
    assert nerf_map.renderer.origin.tolist() == nerf_map.field.origin.tolist()
