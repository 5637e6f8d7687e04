"""Sparse voxel blocks (nerfcbf_drake/nerf/blocks.py): the block grid of a dense map reads
what the dense grid reads (vertices, trilinear queries and their gradients), allocates only
near surfaces, and grows by allocation."""

import numpy as np
import pytest
import torch

from nerfcbf_drake.nerf.blocks import ALLOCATED, BLOCK, FREE, UNKNOWN, BlockGrid
from nerfcbf_drake.nerf.depth_renderer import solid_unobserved
from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField

T = 0.12


def sphere_room_field():
    """A small dense map: a sphere of radius 0.5 m in a 2.3 x 1.9 x 1.5 m box, observed
    everywhere except a slab (x > 1.6 m) never seen, like the map of a partial scan."""
    field = SdfGridField(
        [0.0, 0.0, 0.0], [2.3, 1.9, 1.5], FieldConfig(voxel_size=0.05, padding=0.0, truncation=T)
    )
    with torch.no_grad():
        pts = field.vertex_points()
        d = (pts - torch.tensor([0.9, 0.9, 0.7])).norm(dim=-1) - 0.5
        field.sdf[0, 0] = d.clamp(-T, T)
    observed = pts[..., 0] <= 1.6
    return field, observed


def test_a_dense_map_round_trips_and_only_blocks_near_surfaces_or_the_unknown_edge_allocate():
    field, observed = sphere_room_field()
    sdf = field.sdf.detach()[0, 0]
    grid = BlockGrid.from_dense(sdf, observed, field.origin, 0.05, T)
    nx, ny, nz = field.grid_shape
    assert grid.shape == (nx, ny, nz)
    dense, obs = grid.to_dense()
    assert torch.equal(obs, observed)
    assert torch.equal(dense[observed], sdf[observed])  # Observed vertices: bit for bit.
    # Unobserved vertices read the solid stand-in, as the dense renderer makes them.
    assert torch.equal(
        torch.where(obs, dense, torch.full_like(dense, -T)),
        solid_unobserved(field.sdf.detach(), observed, T)[0, 0],
    )
    # Per block: allocated iff it holds an observed vertex below +truncation, or both
    # observed and unobserved vertices; free iff observed free only; unknown iff unobserved.
    nbx, nby, nbz = grid.block_shape
    for bz in range(nbz):
        for by in range(nby):
            for bx in range(nbx):
                sl = (
                    slice(BLOCK * bz, BLOCK * bz + BLOCK),
                    slice(BLOCK * by, BLOCK * by + BLOCK),
                    slice(BLOCK * bx, BLOCK * bx + BLOCK),
                )
                o, s = observed[sl], sdf[sl]
                expect = (
                    ALLOCATED
                    if (o & (s < T)).any() or (o.any() and (~o).any())
                    else FREE
                    if o.all()
                    else UNKNOWN
                )
                assert grid.state[bz, by, bx] == expect, (bx, by, bz)
    stats = grid.stats()
    assert stats.allocated == int((grid.state == ALLOCATED).sum()) > 0
    assert stats.free > 0 and stats.unknown > 0
    assert stats.allocated + stats.free + stats.unknown == stats.blocks
    assert stats.bytes < stats.dense_bytes


def test_queries_and_their_gradients_match_the_dense_grid():
    field, observed = sphere_room_field()
    grid = BlockGrid.from_dense(field.sdf.detach()[0, 0], observed, field.origin, 0.05, T)
    gen = torch.Generator().manual_seed(0)
    lo, hi = field.bounds()
    # Points inside, on vertices and cell faces, and outside the grid.
    pts = torch.rand(20000, 3, generator=gen) * torch.tensor(
        hi - lo + 0.4, dtype=torch.float32
    ) + torch.tensor(lo - 0.2, dtype=torch.float32)
    pts[:500] = field.vertex_points().reshape(-1, 3)[
        torch.randint(0, observed.numel(), (500,), generator=gen)
    ]
    solid = solid_unobserved(field.sdf.detach(), observed, T).requires_grad_(True)
    dense = field.query_sdf_from(solid, pts)
    pool = grid.sdf.clone().requires_grad_(True)
    sparse = grid.query(pts, pool=pool)
    np.testing.assert_allclose(sparse.detach().numpy(), dense.detach().numpy(), atol=2e-6)
    # Gradients: the same weights land on the same vertices.
    w = torch.randn(len(pts), generator=gen)
    (w * dense).sum().backward()
    (w * sparse).sum().backward()
    dense_from_pool = BlockGrid.from_dense(
        solid.grad[0, 0], torch.ones_like(observed), field.origin, 0.05, 1e9
    )
    grad_dense, _ = dense_from_pool.to_dense()
    g = torch.zeros_like(grad_dense)
    index = (grid.slot >= 0).nonzero(as_tuple=True)
    blocks = torch.stack([index[2], index[1], index[0]], -1)
    for (bx, by, bz), slot in zip(blocks.tolist(), grid.slot[index].tolist()):
        g[
            BLOCK * bz : BLOCK * bz + BLOCK,
            BLOCK * by : BLOCK * by + BLOCK,
            BLOCK * bx : BLOCK * bx + BLOCK,
        ] = pool.grad[slot][
            : g.shape[0] - BLOCK * bz, : g.shape[1] - BLOCK * by, : g.shape[2] - BLOCK * bx
        ]
    # Only observed vertices of allocated blocks carry a gradient in the pool (unobserved
    # ones read the solid stand-in, as in the dense renderer).
    allocated = torch.zeros_like(observed)
    for bx, by, bz in blocks.tolist():
        allocated[
            BLOCK * bz : BLOCK * bz + BLOCK,
            BLOCK * by : BLOCK * by + BLOCK,
            BLOCK * bx : BLOCK * bx + BLOCK,
        ] = True
    mask = allocated & observed
    np.testing.assert_allclose(g[mask].numpy(), grad_dense[mask].numpy(), rtol=1e-5, atol=1e-5)
    assert torch.count_nonzero(g[~mask]) == 0


def test_allocation_grows_the_pool_with_the_blocks_state():
    grid = BlockGrid([0.0, 0.0, 0.0], 0.04, (40, 30, 20), T)
    assert grid.allocated == 0
    assert grid.query(torch.tensor([[0.5, 0.5, 0.4]])).item() == pytest.approx(-T)  # Unknown.
    grid.state[0, 0, 1] = FREE
    slots = grid.allocate([[1, 0, 0], [0, 0, 0], [1, 0, 0]])
    assert grid.allocated == 2 and slots[0] == slots[2] != slots[1]
    values, observed = grid.vertex_values(torch.tensor([[9, 1, 1], [1, 1, 1]]))
    assert values.tolist() == [pytest.approx(T), pytest.approx(-T)]
    assert observed.tolist() == [True, False]  # A free block starts observed, unknown not.
    grid.sdf[slots[0], 1, 1, 1] = 0.01
    assert grid.vertex_values(torch.tensor([[9, 1, 1]]))[0].item() == pytest.approx(0.01)
    assert grid.allocate([[1, 0, 0]]).tolist() == [slots[0].item()]  # Already there.
    assert grid.allocated == 2
    assert grid.stats().bytes == grid.stats().blocks * 9 + 2 * BLOCK**3 * 5


# ---------------------------------------------------------------------------------------------
# The C renderer and min-depth query on block storage (`RenderBlocks`).


def _block_and_dense_renderers(field, observed, closed_faces=None):
    from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer, FastRenderConfig

    dense = FastDepthRenderer(
        field, FastRenderConfig(backend="c"), observed, closed_faces=closed_faces
    )
    blocks = FastDepthRenderer(
        field, FastRenderConfig(backend="c", storage="blocks"), observed, closed_faces=closed_faces
    )
    return dense, blocks


def _poses_around(rng, n, lo, hi):
    from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC

    return planar_poses_to_X_WC(
        np.column_stack(
            [
                rng.uniform(lo[0], hi[0], n),
                rng.uniform(lo[1], hi[1], n),
                rng.uniform(lo[2], hi[2], n),
                rng.uniform(-np.pi, np.pi, n),
            ]
        )
    )


@pytest.mark.parametrize("isa", ["avx2", "scalar"])
def test_block_storage_renders_the_dense_grids_depths_bit_for_bit(isa):
    """Depth, opacity, minimum depth and camera-in-solid from the blocks equal the dense
    snapshot's exactly (the same float reads in the same order), on a grid whose sizes are
    not multiples of 8, with an unobserved slab and a closed face; both kernels."""
    from nerfcbf_drake.nerf import kernel
    from nerfcbf_drake.sensing.camera import cbf_camera_config

    if not kernel.available() or (isa == "avx2" and not kernel.simd_available()):
        pytest.skip("kernel (or its AVX2 build) not available")
    field, observed = sphere_room_field()
    assert any(n % BLOCK for n in field.grid_shape)
    closed = np.zeros((3, 2), bool)
    closed[1, 1] = True  # +y: the scene goes on there.
    dense, blocks = _block_and_dense_renderers(field, observed, closed)
    assert blocks.blocks is not None and blocks._sdf_np is None  # No dense copy kept.
    cam = cbf_camera_config()
    poses = _poses_around(np.random.default_rng(1), 24, (0.1, 0.1, 0.2), (2.2, 1.8, 1.3))
    for r in (dense, blocks):
        r.config.tile = 4
    settings = dense.march_settings(cam)
    rays = dense._rays(cam, "cpu").numpy()
    a = kernel.render_depth(
        dense._sdf_np, dense._skip_np, settings, poses, rays, image_shape=cam.shape, tile=4, isa=isa
    )
    b = kernel.render_depth(
        blocks.blocks, None, settings, poses, rays, image_shape=cam.shape, tile=4, isa=isa
    )
    assert np.isfinite(a[0]).mean() > 0.3  # The views see the sphere and the walls.
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    ma = kernel.render_min_depth(
        dense._sdf_np,
        dense._skip_np,
        settings,
        poses,
        rays,
        1,
        cam.shape,
        4,
        cam.depth_min,
        cam.depth_max,
        0.5,
        isa=isa,
        group=2,
    )
    mb = kernel.render_min_depth(
        blocks.blocks,
        None,
        settings,
        poses,
        rays,
        1,
        cam.shape,
        4,
        cam.depth_min,
        cam.depth_max,
        0.5,
        isa=isa,
        group=2,
    )
    np.testing.assert_array_equal(ma[0], mb[0])
    np.testing.assert_array_equal(ma[1], mb[1])  # The same rays rendered, too.
    np.testing.assert_array_equal(
        dense.render_min_depth(poses, cam), blocks.render_min_depth(poses, cam)
    )
    inside = _poses_around(np.random.default_rng(2), 200, (-0.1, -0.1, 0.0), (2.4, 2.0, 1.6))
    np.testing.assert_array_equal(dense.cameras_in_solid(inside), blocks.cameras_in_solid(inside))
    assert blocks.cameras_in_solid(inside).any() and not blocks.cameras_in_solid(inside).all()


def test_block_storage_shares_constant_blocks_and_holds_less_than_dense_in_open_space():
    """A sphere in a large free box: the free blocks share one slot, so the SDF pool holds the
    blocks near the sphere (plus the constant ones) and the storage is a fraction of dense."""
    from nerfcbf_drake.nerf.blocks import RenderBlocks
    from nerfcbf_drake.nerf.depth_renderer import BAND_BETAS, build_skip_grid

    field = SdfGridField(
        [0.0, 0.0, 0.0], [4.0, 4.0, 4.0], FieldConfig(voxel_size=0.05, padding=0.0, truncation=T)
    )
    with torch.no_grad():
        d = (field.vertex_points() - 2.0).norm(dim=-1) - 0.3
        field.sdf[0, 0] = d.clamp(-T, T)
    sdf = field.sdf.detach()
    skip = build_skip_grid(sdf, BAND_BETAS * field.config.beta)
    rb = RenderBlocks.from_dense(sdf[0, 0].numpy(), skip.numpy())
    nb = rb.sdf_table.size
    # Blocks the sphere's shell (r 0.18 .. 0.42 m, 8 blocks of 0.4 m across) can touch.
    assert rb.sdf_pool.shape[0] < 0.1 * nb
    assert rb.nbytes < 0.25 * rb.dense_nbytes
    pool = rb.sdf_pool.reshape(len(rb.sdf_pool), -1)
    constant = np.flatnonzero(pool.min(axis=1) == pool.max(axis=1))
    assert len(constant) <= 2  # One slot for +T (free), one for -T (inside the sphere).
    free = rb.sdf_table[0, 0, 0]
    np.testing.assert_array_equal(rb.sdf_pool[free], np.float32(T))
    assert (rb.sdf_table == free).mean() > 0.9  # Shared by every free block.


def test_bad_block_tables_are_refused_not_read():
    """A slot past the pool, or a pool of the wrong block shape, is a ValueError from the
    kernel, never a read out of bounds."""
    from nerfcbf_drake.nerf import kernel
    from nerfcbf_drake.nerf.blocks import RenderBlocks
    from nerfcbf_drake.sensing.camera import cbf_camera_config

    if not kernel.available():
        pytest.skip("kernel not available")
    field, observed = sphere_room_field()
    _, r = _block_and_dense_renderers(field, observed)
    cam = cbf_camera_config()
    args = (
        r.march_settings(cam),
        _poses_around(np.random.default_rng(3), 1, (1, 1, 1), (1, 1, 1)),
        r._rays(cam, "cpu").numpy(),
    )
    bad = RenderBlocks(
        r.blocks.shape,
        r.blocks.sdf_table.copy(),
        r.blocks.sdf_pool,
        r.blocks.skip_table,
        r.blocks.skip_pool,
    )
    bad.sdf_table[0, 0, 0] = len(bad.sdf_pool)
    with pytest.raises(ValueError, match="sdf_table entry 0 is .* not a slot"):
        kernel.render_depth(bad, None, *args, image_shape=cam.shape)
    flat = RenderBlocks(
        r.blocks.shape,
        r.blocks.sdf_table,
        r.blocks.sdf_pool[:, :8, :8, :8].copy(),
        r.blocks.skip_table,
        r.blocks.skip_pool,
    )
    with pytest.raises(ValueError, match="sdf_pool"):
        kernel.render_depth(flat, None, *args, image_shape=cam.shape)
    with pytest.raises(ValueError, match="storage must be one of dense, blocks"):
        from nerfcbf_drake.nerf.depth_renderer import FastRenderConfig

        FastRenderConfig(storage="hashed")


def test_block_slots_refuses_a_table_past_its_pool_and_blocks_outside_it():
    """The C kernel that builds a block grid's render slots (`kernel.block_slots`) checks
    what it reads: a slot past the pool or a block outside the table is a ValueError."""
    from nerfcbf_drake.nerf import kernel

    if not kernel.available():
        pytest.skip("needs the compiled kernel")
    slot = np.full((2, 2, 2), -1, np.int64)
    state = np.zeros((2, 2, 2), np.uint8)
    solid = np.zeros((1, 8, 8, 8), np.float32)
    slot[0, 0, 0] = 0
    rows, active = kernel.block_slots(
        slot, state, solid, [[0, 0, 0]], (12, 12, 12), 0.1, 0.0, np.zeros((3, 2), bool), 1
    )
    assert rows.shape == (1, 9, 9, 9) and active.shape == (1, 8, 8, 8)
    np.testing.assert_array_equal(rows[0, :8, :8, :8], 0.0)
    np.testing.assert_array_equal(
        rows[0, 8], np.float32(-0.1)
    )  # The unknown +z neighbour's first layer.
    slot[1, 1, 1] = 5
    with pytest.raises(ValueError, match="past the pool"):
        kernel.block_slots(
            slot, state, solid, [[1, 1, 1]], (12, 12, 12), 0.1, 0.0, np.zeros((3, 2), bool), 1
        )
    with pytest.raises(ValueError, match="outside the table"):
        kernel.block_slots(
            slot, state, solid, [[2, 0, 0]], (12, 12, 12), 0.1, 0.0, np.zeros((3, 2), bool), 1
        )
