"""Online mapping on a map on sparse blocks: the grid grows by whole blocks to the camera's
surroundings within the scene (`BlockGrid.extend`, `NerfMap.cover`), fusion continues there as
the dense fusion would, the trainer follows the grown pool, and renders of what the build never
covered come to match the truth."""

import numpy as np
import pytest
import torch
from test_block_fusion import CONFIG, HI, LO, T, room_frames, room_truth

from nerfcbf_drake.nerf import kernel
from nerfcbf_drake.nerf.block_field import BlockSdfField
from nerfcbf_drake.nerf.block_fusion import fuse_blocks
from nerfcbf_drake.nerf.blocks import BLOCK, FREE, BlockGrid
from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer, FastRenderConfig
from nerfcbf_drake.nerf.field import SdfGridField
from nerfcbf_drake.nerf.map import NerfMap
from nerfcbf_drake.nerf.train import TrainConfig, fuse_frames
from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
from nerfcbf_drake.slam.core import MappingConfig, NerfSlamCore

pytestmark = pytest.mark.skipif(not kernel.available(), reason="needs the compiled kernel")

SMALL_NX = 37  # vertices along x of the "build's" grid: x <= 1.8 m of the 4.1 m room.


def test_extend_reindexes_the_blocks_and_makes_the_old_overhang_unknown():
    depth, X, cam = room_frames(10)
    full = SdfGridField(LO, HI, CONFIG)
    nx, ny, nz = full.grid_shape
    assert nx % BLOCK and ny % BLOCK and nz % BLOCK  # Every axis has an overhang.
    grid = BlockGrid(full.origin, CONFIG.voxel_size, (nx, ny, nz), T)
    fuse_blocks(grid, depth, X, cam)
    # A free block in the last x layer (observed empty space reaching the grid's end).
    bx = grid.block_shape[0] - 1
    last = tuple((grid.slot[:, :, bx] < 0).nonzero()[0].tolist()) + (bx,)  # (bz, by, bx)
    grid.state[last], grid.block_weight[last] = FREE, 3.0
    sdf0, obs0 = grid.to_dense()
    n0, origin0 = grid.allocated, grid.origin.clone()
    grid.extend((1, 0, 2), (2, 1, 0))
    # The origin moved back by whole blocks; x and y grew to whole blocks, z kept its count.
    v = CONFIG.voxel_size
    np.testing.assert_allclose(grid.origin.numpy(), origin0.numpy() - [8 * v, 0, 16 * v], atol=1e-6)
    nbx, nby, nbz = -(-nx // BLOCK), -(-ny // BLOCK), -(-nz // BLOCK)
    assert grid.block_shape == (nbx + 3, nby + 1, nbz + 2)
    assert grid.shape == (8 * (nbx + 3), 8 * (nby + 1), nz + 16)
    sdf1, obs1 = grid.to_dense()
    inner = (slice(16, 16 + nz), slice(0, ny), slice(8, 8 + nx))
    assert torch.equal(obs1[inner], obs0)
    assert torch.equal(sdf1[inner][obs0], sdf0[obs0])
    assert int(obs1.sum()) == int(obs0.sum())  # Nothing outside the old grid is observed...
    # ...and renders read it solid (the old overhang included: vertices nx .. 8 nbx - 1).
    p = torch.tensor([[(nx + 1.5) * v, 1.0, 1.0], [-0.2, 1.0, 1.0], [1.0, 1.0, -0.5]])
    np.testing.assert_allclose(grid.query(p).numpy(), -T, atol=1e-6)
    # The free block was allocated: its real part stays observed free space (its weight),
    # its overhang (now real vertices) is unknown.
    assert grid.allocated == n0 + 1
    slot = grid.slot[last[0] + 2, last[1], last[2] + 1]
    keep = nx - BLOCK * (nbx - 1)
    assert (
        bool(grid.observed[slot][:, :, :keep].all()) and not grid.observed[slot][:, :, keep:].any()
    )
    assert bool((grid.sdf[slot][:, :, :keep] == T).all())
    assert bool((grid.weight[slot][:, :, :keep] == 3.0).all())
    assert bool((grid.weight[slot][:, :, keep:] == 0.0).all())


def test_fusion_after_growing_continues_as_the_dense_fusion_of_the_whole_room_would():
    """Fusion is per vertex: fusing frames into the small grid, growing it and fusing more
    holds what the dense fusion of the room holds when the first frames' fusion beyond the
    small grid is forgotten."""
    depth, X, cam = room_frames(10)
    full = SdfGridField(LO, HI, CONFIG)
    nx, ny, nz = full.grid_shape
    grid = BlockGrid(full.origin, CONFIG.voxel_size, (SMALL_NX, ny, nz), T)
    fuse_blocks(grid, depth[:5], X[:5], cam)
    grid.extend((0, 0, 0), (-(-nx // BLOCK) - grid.block_shape[0], 0, 0))
    fuse_blocks(grid, depth[5:], X[5:], cam)
    weights = fuse_frames(full, depth[:5], X[:5], cam, max_weight=64.0)
    with torch.no_grad():
        full.sdf[0, 0][:, :, SMALL_NX:] = T
    weights[:, :, SMALL_NX:] = 0.0
    weights = fuse_frames(full, depth[5:], X[5:], cam, weights=weights, max_weight=64.0)
    sdf, observed = grid.to_dense()
    assert grid.shape[0] >= nx
    sdf, observed = sdf[:, :, :nx], observed[:, :, :nx]
    seen = weights > 0
    assert bool(seen[:, :, SMALL_NX:].any())
    assert torch.equal(observed, seen)
    assert torch.equal(sdf[seen], full.sdf.detach()[0, 0][seen])


def _views_along_x(n, seed):
    """Poses in the small grid's part of the room looking +x, into the part it lacks."""
    rng = np.random.default_rng(seed)
    return planar_poses_to_X_WC(
        np.column_stack(
            [
                rng.uniform(0.5, 1.2, n),
                rng.uniform(0.7, 2.2, n),
                rng.uniform(0.5, 1.2, n),
                rng.uniform(-0.35, 0.35, n),
            ]
        )
    )


@pytest.mark.slow
def test_online_mapping_on_blocks_grows_the_map_into_what_its_build_did_not_cover():
    depth, X, cam = room_frames(12, seed=1)
    truth = FastDepthRenderer(room_truth(), FastRenderConfig())
    full = SdfGridField(LO, HI, CONFIG)
    _, ny, nz = full.grid_shape
    grid = BlockGrid(full.origin, CONFIG.voxel_size, (SMALL_NX, ny, nz), T)
    fuse_blocks(grid, depth, X, cam)  # The "build": what its frames saw of x <= 1.8 m.
    grid.drop_weights()  # As a built or loaded map holds it.
    field = BlockSdfField(grid, CONFIG)
    nerf_map = NerfMap(field, scene={"bounds_lo": LO.tolist(), "bounds_hi": HI.tolist()})
    assert nerf_map.closed_faces[0][1]  # The room goes on past the grid's +x face.
    held_out = _views_along_x(6, seed=7)
    true_depth = truth.render(held_out, cam)[0].numpy()

    def error():
        d = nerf_map.render_depth(held_out, cam)
        ok = np.isfinite(true_depth)
        return float(np.median(np.abs(d[ok] - true_depth[ok])))

    before = error()
    assert before > 0.5  # The closed face stands where the room goes on.
    core = NerfSlamCore(
        nerf_map, cam, mapping=MappingConfig(window=8, train=TrainConfig(rays_per_batch=1024))
    )
    live = _views_along_x(8, seed=3)
    live_depth = truth.render(live, cam)[0].numpy().astype(np.float32)
    n0 = grid.allocated
    for d, X_WC in zip(live_depth, live):
        core.cover(X_WC)  # As every tracked frame does (`after_tracking`).
        core.add_keyframe(np.zeros(d.shape + (3,), np.uint8), d, X_WC)
        core.map_step(iterations=5)
    # The grid grew to the room's end, the blocks of what the frames saw were allocated and
    # the trainer took the grown pool.
    assert field.bounds()[1][0] >= HI[0] - 1e-6
    assert not nerf_map.closed_faces[0][1]
    assert grid.allocated > n0 and field.sdf.shape[2] == grid.allocated
    assert core._trainer.grid_optimizers[0].params[0] is field.sdf
    after = error()
    print("median |depth error| before", before, "after", after)
    assert after < 0.03, (before, after)
    # Training moved the blocks it owns: the field is not merely the fusion.
    assert float(core.map_step(iterations=1)["depth"]) < 0.05


@pytest.mark.slow
def test_assume_free_on_blocks_opens_what_it_opens_on_the_dense_map():
    """The bootstrap's assumption (`NerfSlamCore.assume_free`) on a map on blocks marks the
    vertices it marks on the same map dense, allocating the blocks they lie in."""
    import copy

    from box_rooms import small_box_map

    from nerfcbf_drake.sensing.camera import cbf_camera_config

    base = small_box_map()
    field = copy.deepcopy(base.field)
    observed = base.observed.clone()
    c = torch.tensor([0.3, 0.2, 1.0])
    observed[(field.vertex_points() - c).norm(dim=-1) < 1.2] = False
    fc = field.config
    grid = BlockGrid.from_dense(
        field.sdf.detach()[0, 0], observed, field.origin, fc.voxel_size, fc.truncation
    )
    grid.drop_weights()
    blocks_map = NerfMap(BlockSdfField(grid, fc), scene=base.scene)
    dense_map = NerfMap(field, scene=base.scene, observed=observed.clone())
    counts = [
        NerfSlamCore(m, cbf_camera_config()).assume_free(c.numpy(), 1.0, np.radians(27.5), 0.05)
        for m in (dense_map, blocks_map)
    ]
    assert counts[0] == counts[1] > 1000
    sdf, now = grid.to_dense()
    assert torch.equal(now, dense_map.observed)
    assert torch.equal(sdf[now], field.sdf.detach()[0, 0][now])
    assert blocks_map.field.sdf.shape[2] == grid.allocated  # The field took the new blocks.
    opened = now & ~observed
    k, j, i = opened.nonzero().unbind(-1)
    slots = grid.slot[k // BLOCK, j // BLOCK, i // BLOCK]
    assert bool((grid.weight[slots, k % BLOCK, j % BLOCK, i % BLOCK] == 0).all())


@pytest.mark.slow
@pytest.mark.parametrize("mapping", ["inline", "thread"])
def test_a_block_map_drives_a_closed_loop_episode_with_online_mapping(tmp_path, mapping):
    """The whole diagram on a map on blocks with online mapping (inline and on the worker
    thread): the map is fused, refined and re-committed in the loop, and the robot, driven
    at a wall, is kept off it by ground truth."""
    from box_rooms import small_box_map, small_box_scene

    from diagrams.room1_teleop import config_from_args, parse_args
    from nerfcbf_drake.nerf.checkpoint import save_map
    from nerfcbf_drake.sim.episode import run_episode

    path = save_map(small_box_map(storage="blocks"), tmp_path / "box_blocks.pt")
    args = [
        "--headless",
        "--scene",
        str(small_box_scene().path),
        "--predictor",
        "nerf",
        "--map",
        str(path),
        "--policy",
        "forward",
        "--duration",
        "4",
        "--mapping",
        mapping,
        "--rig",
        "front",
    ]
    metrics, systems = run_episode(config_from_args(parse_args(args)))
    nerf_map = systems.slam.core.map
    assert isinstance(nerf_map.field, BlockSdfField) and systems.slam.core.keyframe_count > 0
    assert nerf_map.version > 1  # Keyframes were fused and refined, and the map re-committed.
    assert nerf_map.renderer.blocks is not None
    assert not metrics["collided"] and metrics["min_true_clearance_m"] > 0.0, metrics


def _decoded_skip(blocks):
    return blocks.skip_pool[blocks.skip_table]


def test_a_commit_rebuilds_only_what_changed_and_renders_what_a_full_rebuild_renders():
    """`RenderBlocks.from_grid(previous=...)` (each commit of a map on blocks): after
    training steps, a keyframe's fusion and the bootstrap's assumption, its SDF table and
    pool equal a full rebuild's, its skip grid reads the same, and renders are equal bit for
    bit; after the grid grows it rebuilds in full."""
    from nerfcbf_drake.sensing.camera import cbf_camera_config

    depth, X, cam = room_frames(12, seed=5)
    full = SdfGridField(LO, HI, CONFIG)
    _, ny, nz = full.grid_shape
    nx = full.grid_shape[0]
    grid = BlockGrid(full.origin, CONFIG.voxel_size, (nx, ny, nz), T)
    fuse_blocks(grid, depth[:8], X[:8], cam)
    grid.drop_weights()
    nerf_map = NerfMap(
        BlockSdfField(grid, CONFIG), scene={"bounds_lo": LO.tolist(), "bounds_hi": HI.tolist()}
    )
    core = NerfSlamCore(
        nerf_map, cbf_camera_config(), mapping=MappingConfig(train=TrainConfig(rays_per_batch=256))
    )
    color = np.zeros(depth.shape[1:] + (3,), np.uint8)
    views = _views_along_x(4, seed=9)

    def check(expect_update):
        nerf_map.commit()
        now = nerf_map.renderer
        fresh = FastDepthRenderer(
            nerf_map.field, nerf_map.render_config, None, closed_faces=nerf_map.closed_faces
        )
        a, b = now.blocks, fresh.blocks
        np.testing.assert_array_equal(a.sdf_table, b.sdf_table)
        np.testing.assert_array_equal(a.sdf_pool, b.sdf_pool)
        np.testing.assert_array_equal(_decoded_skip(a), _decoded_skip(b))
        np.testing.assert_array_equal(
            now.render(views, cam)[0].numpy(), fresh.render(views, cam)[0].numpy()
        )
        np.testing.assert_array_equal(
            now.render_min_depth(views, cam), fresh.render_min_depth(views, cam)
        )
        assert a.updated == expect_update and not b.updated
        return a

    nerf_map.commit()
    # Nothing maps online yet: the snapshot reads the live grid (one copy of the pool).
    assert nerf_map.renderer.field_view is nerf_map.field
    shape = grid.shape
    for step in range(3):  # A keyframe's fusion and training steps...
        core.add_keyframe(color, depth[8 + step], X[8 + step])
        core.map_step(iterations=2, commit=False)
        # From the first keyframe on, snapshots are frozen copies (the first fusion commits
        # one at once, built in full: its predecessor read the live grid); commits after it
        # are updates.
        check(True)
        assert nerf_map.renderer.field_view is not nerf_map.field
    core.map_step(iterations=1, commit=False)  # ...training alone...
    check(True)
    core.assume_free([1.0, 1.2, 0.8], 0.5, np.radians(30.0), 0.05)  # ...the bootstrap's...
    check(True)
    assert grid.shape == shape  # (The grid spans the room: it never grew.)
    # ...and after growing, a full rebuild.
    grid.extend((0, 0, 0), (1, 0, 0))
    nerf_map.field.sync()
    check(False)


@pytest.mark.slow
def test_a_map_built_on_first_use_with_block_storage_is_a_block_build_cached_apart(
    tmp_path, monkeypatch
):
    """`--map-storage blocks` without a map file: the first use builds on blocks, at the
    voxel a dense grid of the explored box gets (`BuildConfig.fit_voxel`), into its own cache
    file; the dense map of the scene stays another file. (The build is a stub.)"""
    from box_rooms import small_box_map, small_box_scene

    import nerfcbf_drake.nerf.build as build
    from nerfcbf_drake.cache import CACHE_ENV
    from nerfcbf_drake.sim.diagram import load_nerf_map, nerf_map_source

    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    scene = small_box_scene()
    configs = []
    built = {storage: small_box_map(storage=storage) for storage in ("dense", "blocks")}

    def fake_build(scene, config=None, seed=0, progress=True):
        configs.append(config)
        return built[config.storage]

    monkeypatch.setattr(build, "build_map", fake_build)
    blocks = load_nerf_map(scene, storage="blocks")
    assert isinstance(blocks.field, BlockSdfField)
    assert configs[-1].storage == "blocks" and configs[-1].fit_voxel
    dense_path, blocks_path = (nerf_map_source(scene, storage=s) for s in ("dense", "blocks"))
    assert blocks_path.name.endswith("_blocks.pt") and blocks_path.is_file()
    assert dense_path != blocks_path and not dense_path.is_file()
    cached = load_nerf_map(scene, storage="blocks")
    assert isinstance(cached.field, BlockSdfField) and len(configs) == 1  # Cached.
    dense = load_nerf_map(scene)
    assert isinstance(dense.field, SdfGridField) and configs[-1].storage == "dense"


def test_near_surface_eikonal_changes_only_blocks_the_batch_saw():
    """Online mapping on blocks regularises around the batch's surface points
    (`TrainConfig.eikonal_near_surface`), not at random vertices of the whole map, so a step
    changes only blocks within the frames' frusta (and none without a valid ray)."""
    from nerfcbf_drake.nerf.block_fusion import frustum_boxes
    from nerfcbf_drake.nerf.train import FrameSet, MapTrainer

    depth, X, cam = room_frames(10, seed=6)
    full = SdfGridField(LO, HI, CONFIG)
    grid = BlockGrid(full.origin, CONFIG.voxel_size, full.grid_shape, T)
    fuse_blocks(grid, depth, X, cam)
    field = BlockSdfField(grid, CONFIG)
    one = [5]
    frames = FrameSet(depth, np.zeros(depth.shape + (3,), np.uint8), X, cam)
    box = frustum_boxes(depth[one], X[one], cam, T)[0]
    changed = {}
    for near in (False, True):
        config = TrainConfig(
            w_color=0.0,
            n_guided=0,
            rays_per_batch=256,
            w_depth=0.0,
            w_sdf=0.0,
            w_free=0.0,
            w_opacity=0.0,
            w_eikonal=1.0,
            eikonal_near_surface=near,
        )
        trainer = MapTrainer(field, config, seed=1)
        before = grid.sdf.clone()
        trainer.step(frames, one)
        slots = (grid.sdf != before).flatten(1).any(1).nonzero().squeeze(1)
        with torch.no_grad():
            grid.sdf.copy_(before)
        index = (grid.slot >= 0).nonzero()  # (S, 3) (bz, by, bx)
        where = torch.empty((grid.allocated, 3), dtype=torch.int64)
        where[grid.slot[index[:, 0], index[:, 1], index[:, 2]]] = index.flip(-1)
        lo = grid.origin.numpy() + where[slots].numpy() * BLOCK * CONFIG.voxel_size
        changed[near] = (len(slots), lo)
    assert changed[True][0] > 0 and changed[False][0] > 2 * changed[True][0]
    side = BLOCK * CONFIG.voxel_size
    reach = 3 * CONFIG.voxel_size
    assert np.all(changed[True][1] + side >= box[0] - reach)
    assert np.all(changed[True][1] <= box[1] + reach)
    # No valid ray in the batch: the near-surface term is zero, nothing else moves.
    blank = FrameSet(
        np.zeros_like(depth[:1]), np.zeros((1,) + depth.shape[1:] + (3,), np.uint8), X[:1], cam
    )
    trainer = MapTrainer(
        field,
        TrainConfig(w_color=0.0, n_guided=0, rays_per_batch=64, eikonal_near_surface=True),
        seed=2,
    )
    before = grid.sdf.clone()
    terms = trainer.step(blank)
    assert terms["eikonal"] == 0.0 and torch.equal(grid.sdf, before)
