"""TSDF fusion into sparse voxel blocks (nerfcbf_drake/nerf/block_fusion.py): bit for bit what
the dense grid's fusion holds at every observed vertex, whatever the tile size, with memory
only where the frames saw something."""

import numpy as np
import pytest
import torch

from nerfcbf_drake.nerf import kernel
from nerfcbf_drake.nerf.block_fusion import frustum_boxes, fuse_blocks
from nerfcbf_drake.nerf.blocks import ALLOCATED, BLOCK, FREE, UNKNOWN, BlockGrid
from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer, FastRenderConfig
from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField
from nerfcbf_drake.nerf.train import fuse_frames
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC

pytestmark = pytest.mark.skipif(not kernel.available(), reason="needs the compiled kernel")

T = 0.12
LO, HI = np.array([0.0, 0.0, 0.0]), np.array([4.1, 2.9, 1.7])
CONFIG = FieldConfig(voxel_size=0.05, padding=0.0, truncation=T)


def room_truth():
    """A dense field of the analytic room (walls, floor, ceiling, a sphere and a pillar)."""
    truth = SdfGridField(LO, HI, CONFIG)
    with torch.no_grad():
        p = truth.vertex_points()
        # Walls 0.2 m inside the grid, so that there is matter behind them.
        walls = torch.minimum(
            (p - torch.tensor(LO + 0.2, dtype=torch.float32)).amin(-1),
            (torch.tensor(HI - 0.2, dtype=torch.float32) - p).amin(-1),
        )
        sphere = (p - torch.tensor([1.2, 1.5, 0.6])).norm(dim=-1) - 0.4
        pillar = (p[..., :2] - torch.tensor([3.0, 0.8])).norm(dim=-1) - 0.15
        truth.sdf[0, 0] = torch.minimum(torch.minimum(walls, sphere), pillar).clamp(-T, T)
    return truth


def room_frames(n=10, seed=0):
    """Depth frames of the analytic room (`room_truth`) rendered from a dense field of it,
    with blank, dropped-out and no-return pixels."""
    truth = room_truth()
    rng = np.random.default_rng(seed)
    X = planar_poses_to_X_WC(
        np.column_stack(
            [
                rng.uniform(0.4, 3.7, n),
                rng.uniform(0.4, 2.5, n),
                rng.uniform(0.3, 1.4, n),
                rng.uniform(-np.pi, np.pi, n),
            ]
        )
    )
    cam = cbf_camera_config()
    depth, _ = FastDepthRenderer(truth, FastRenderConfig()).render(X, cam)
    depth = depth.numpy().astype(np.float32)
    depth[0, :12] = np.inf  # Rows with no return (free up to free_depth where asked).
    depth[1, :, :9] = 0.0  # Dropped-out columns.
    depth[2, 20:30] = np.nan
    depth[3] = np.inf  # A frame that saw nothing at all.
    return depth, X, cam


def dense_fusion(depth, X, cam, **kw):
    field = SdfGridField(LO, HI, CONFIG)
    weights = fuse_frames(field, depth, X, cam, max_weight=64.0, **kw)
    return field, weights


@pytest.mark.parametrize("tile", [1, 2, 16])
@pytest.mark.parametrize("free_depth", [0.0, 2.5])
def test_block_fusion_holds_the_dense_fusion_bit_for_bit_at_every_observed_vertex(tile, free_depth):
    depth, X, cam = room_frames()
    field, weights = dense_fusion(depth, X, cam, free_depth=free_depth)
    nx, ny, nz = field.grid_shape
    grid = BlockGrid(field.origin, CONFIG.voxel_size, (nx, ny, nz), T)
    stats = fuse_blocks(grid, depth, X, cam, max_weight=64.0, free_depth=free_depth, tile=tile)
    sdf, observed = grid.to_dense()
    seen = weights > 0
    assert int(seen.sum()) > 0.2 * seen.numel()
    assert torch.equal(observed, seen)
    assert torch.equal(sdf[seen], field.sdf.detach()[0, 0][seen])
    # The weights too, and the same block states as the dense result cut into blocks.
    reference = BlockGrid.from_dense(
        field.sdf.detach()[0, 0], seen, field.origin, CONFIG.voxel_size, T, weights=weights
    )
    assert torch.equal(grid.state, reference.state)
    assert grid.allocated == reference.allocated == stats.new_blocks
    for bz, by, bx in (grid.state == ALLOCATED).nonzero().tolist():
        assert torch.equal(
            grid.weight[grid.slot[bz, by, bx]], reference.weight[reference.slot[bz, by, bx]]
        )
    free = grid.state == FREE
    torch.testing.assert_close(
        grid.block_weight[free], reference.block_weight[free], rtol=0, atol=0
    )
    assert stats.frames == len(depth) and stats.tiles >= 1
    assert (grid.state == UNKNOWN).any() and free.any()  # Unseen corners; open air.
    assert stats.calls >= len(depth) - 1  # The blank frame (no free_depth) reaches nothing.


def test_fusing_in_two_calls_continues_exactly_where_blocks_are_allocated():
    depth, X, cam = room_frames(12, seed=3)
    field, weights = dense_fusion(depth, X, cam)
    nx, ny, nz = field.grid_shape
    grid = BlockGrid(field.origin, CONFIG.voxel_size, (nx, ny, nz), T)
    fuse_blocks(grid, depth[:6], X[:6], cam, tile=2)
    fuse_blocks(grid, depth[6:], X[6:], cam, tile=2)
    sdf, observed = grid.to_dense()
    assert torch.equal(observed, weights > 0)
    # A block found free after the first call resumes from its least weight, so only the
    # vertices of allocated blocks are promised exact; they hold the surfaces.
    allocated = grid.state == ALLOCATED
    mask = allocated.repeat_interleave(BLOCK, 0).repeat_interleave(BLOCK, 1).repeat_interleave(
        BLOCK, 2
    )[:nz, :ny, :nx] & (weights > 0)
    assert int(mask.sum()) > 0
    assert torch.equal(sdf[mask], field.sdf.detach()[0, 0][mask])
    np.testing.assert_allclose(
        sdf[weights > 0].numpy(), field.sdf.detach()[0, 0][weights > 0].numpy(), atol=T
    )


def test_block_fusion_allocates_only_near_what_the_frames_saw():
    depth, X, cam = room_frames()
    nx, ny, nz = SdfGridField(LO, HI, CONFIG).grid_shape
    grid = BlockGrid(torch.zeros(3), CONFIG.voxel_size, (nx, ny, nz), T)
    fuse_blocks(grid, depth, X, cam)
    stats = grid.stats()
    assert 0 < stats.allocated < 0.8 * stats.blocks
    # Every allocated block holds an observed vertex within the truncation band, or lies on
    # the edge of what was observed.
    for bz, by, bx in (grid.state == ALLOCATED).nonzero().tolist():
        s = grid.slot[bz, by, bx]
        o = grid.observed[s]
        assert ((grid.sdf[s] < T) & o).any() or not o.all()


def test_frustum_boxes_contain_what_fusion_changes_and_blank_frames_are_empty():
    depth, X, cam = room_frames()
    boxes = frustum_boxes(depth, X, cam, T)
    assert np.all(boxes[3, 0] > boxes[3, 1])  # All +inf, no free_depth: nothing.
    field = SdfGridField(LO, HI, CONFIG)
    points = field.vertex_points().reshape(-1, 3).numpy()
    for n in (0, 5):
        weights = fuse_frames(field, depth[n : n + 1], X[n : n + 1], cam)
        changed = points[(weights.reshape(-1) > 0).numpy()]
        assert len(changed)
        assert np.all(changed >= boxes[n, 0] - 1e-9) and np.all(changed <= boxes[n, 1] + 1e-9)
        field = SdfGridField(LO, HI, CONFIG)


def test_bad_arguments_are_one_line_errors():
    depth, X, cam = room_frames(4)
    grid = BlockGrid(torch.zeros(3), CONFIG.voxel_size, (10, 10, 10), T)
    with pytest.raises(ValueError, match="4 depth images but 3 poses"):
        fuse_blocks(grid, depth, X[:3], cam)
    with pytest.raises(ValueError, match="tile and threads must be >= 1"):
        fuse_blocks(grid, depth, X, cam, tile=0)
    sdf = np.zeros((8, 8, 8), np.float32)
    with pytest.raises(ValueError, match=r"offset\[1\] = -1 is out of range"):
        kernel.fuse_depth(
            sdf,
            sdf.copy(),
            depth[0],
            X[0],
            origin=(0, 0, 0),
            voxel_size=0.05,
            truncation=T,
            max_weight=64.0,
            fx=cam.fx,
            fy=cam.fy,
            cx=cam.cx,
            cy=cam.cy,
            depth_min=cam.depth_min,
            offset=(0, -1, 0),
            full=(8, 8, 8),
        )


def test_dropped_weights_come_back_as_one_per_observed_vertex_when_fusion_continues():
    depth, X, cam = room_frames(8, seed=2)
    nx, ny, nz = SdfGridField(LO, HI, CONFIG).grid_shape
    grid = BlockGrid(torch.zeros(3), CONFIG.voxel_size, (nx, ny, nz), T)
    fuse_blocks(grid, depth[:4], X[:4], cam)
    observed = grid.observed.clone()
    grid.drop_weights()
    assert grid.weight is None
    torch.testing.assert_close(grid.ensure_weights(), observed.float())
    grid.drop_weights()
    fuse_blocks(grid, depth[4:], X[4:], cam)  # Continues from 1 per observed vertex.
    assert grid.weight is not None and grid.weight.shape == grid.sdf.shape
    before = grid.weight[: len(observed)]  # The blocks the first call allocated.
    assert bool((before[observed] >= 1.0).all())  # 1, plus what the second call added.
    assert bool((grid.weight[~grid.observed] == 0.0).all())
