"""The map's learned SDF on sparse voxel blocks, trainable by `train.MapTrainer`.

`field.SdfGridField` holds its SDF as one dense parameter over the map's box. `BlockSdfField`
holds only the pool of a `blocks.BlockGrid`'s allocated blocks as its parameter (shared with
the grid: training updates the grid in place), so the optimiser's moments and the sparse
gradients' accumulators (`nerf.sparse_grad`) grow with the observed surface too. Free and
unknown blocks are constants and take no gradient: fusion found no surface within the
truncation band there (free), or nothing at all (unknown).

Reads are what training reads of the dense grid: a vertex of an allocated block its stored
value, a vertex of a free or unknown block +truncation (the dense grid's value where fusion
never wrote), points outside the grid +truncation. (The renderer reads unobserved vertices as
solid, as it does the dense grid's: `blocks.BlockGrid.query`.) So on a grid whose every block
is allocated, a training step moves the same vertices by the same steps as on the dense grid,
to float rounding (tested), and on a sparse one it differs only where the dense step would
move vertices of free blocks.

Colour lives in the blocks too: each allocated block holds the colour features of its share
of a coarser vertex grid (`color_ratio` SDF voxels per colour voxel, the power of two 2, 4 or
8 nearest `color_voxel_size / voxel_size`: 2 with the default 8 cm over 4 cm, so 4^3
colour vertices of `color_features` channels a block), decoded by the dense field's
`ColorDecoder`. Colour vertex (ci, cj, ck) sits at `origin + (ci, cj, ck) * color_ratio *
voxel_size` and belongs to the block holding SDF vertex `color_ratio * (ci, cj, ck)`, so a
colour cell crossing a block face reads the neighbour block's first layer, as the SDF does.
Colour vertices of free and unknown blocks (and past the grid) read zero features, the dense
grid's initial value, and take no gradient: colour is only read where rays meet surfaces,
which lie in allocated blocks. The colour pool is the field's own parameter (not the
grid's: renderers and tracking never read it), grown by `sync` with the grid's pool and
trained like the SDF through the sparse-gradient sink. Built with `color=False` (a map
checkpointed before colour was kept on blocks, a frozen copy), the field is geometry only:
`query_color` is a constant grey without gradient, and `MapTrainer` refuses `w_color > 0`.
Map-guided samples (`n_guided`) are refused either way: the guide renderer reads a dense
grid.
"""

import dataclasses

import numpy as np
import torch

from nerfcbf_drake.nerf import kernel, sparse_grad
from nerfcbf_drake.nerf.blocks import BLOCK, FREE, BlockGrid
from nerfcbf_drake.nerf.field import ColorDecoder, FieldConfig, sdf_to_density

_CORNERS = torch.tensor([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])


class _PoolLookup(torch.autograd.Function):
    """Trilinear lookups of a block pool by the C kernel (`kernel.block_lookup`): the
    pool's gradient goes to a sparse-gradient sink, the points' flows as usual. `layout`:
    (pool shape (C, S, side, side, side), slot table, origin, spacing, vertex shape, fill,
    outside, clamp)."""

    @staticmethod
    def forward(ctx, points, pool, layout, sink):
        shape5, slot, origin, spacing, vertices, fill, outside, clamp = layout
        want_index = ctx.needs_input_grad[1]
        out, flat, weight, jac = kernel.block_lookup(
            pool.detach().reshape(shape5).numpy(),
            slot,
            points.detach().contiguous().numpy(),
            origin,
            spacing,
            vertices,
            fill,
            outside,
            clamp,
            want_index=want_index,
            want_jac=ctx.needs_input_grad[0],
        )
        ctx.pool, ctx.sink, ctx.saved = pool, sink, (flat, weight, jac)
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad_out):
        flat, weight, jac = ctx.saved
        grad_out = grad_out.contiguous()
        if flat is not None:
            acc = ctx.sink.gradient(ctx.pool)
            acc.count = kernel.block_scatter(
                acc.grad, acc.mark, acc.touched, acc.count, flat, weight, grad_out.numpy()
            )
        grad_points = None
        if jac is not None:
            grad_points = torch.einsum("nc,nca->na", grad_out, torch.from_numpy(jac))
        return grad_points, None, None, None


def color_ratio(config: FieldConfig) -> int:
    """SDF voxels per colour voxel on blocks: the power of two in 2, 4, 8 nearest (in log
    scale) the config's `color_voxel_size / voxel_size`, so colour blocks tile SDF blocks.
    At least 2: colour is the coarser grid (FieldConfig's default ratio), also where a
    finer SDF voxel was given alone (`--voxel 0.09` keeps the 8 cm colour spacing: ratio
    0.89), which at ratio 1 would cost 8x the colour memory per block."""
    ratio = config.color_voxel_size / config.voxel_size
    return int(2 ** int(np.clip(np.round(np.log2(ratio)), 1, 3)))


class BlockSdfField(torch.nn.Module):
    """Trainable SDF on a `BlockGrid`'s pool (see module docstring).

    Args:
        grid: a CPU or GPU BlockGrid (e.g. from `block_fusion.fuse_blocks`); its pool is the
            parameter: after allocating blocks or growing the grid, call `sync`.
        config: the field's FieldConfig (voxel size and truncation must be the grid's).
        color: learn colour on the blocks (a colour pool of zeros and a fresh decoder);
            False: geometry only (see the module docstring).
    """

    def __init__(self, grid: BlockGrid, config: FieldConfig, color: bool = True):
        super().__init__()
        ratio = color_ratio(config.validate())
        # The config states the colour spacing the blocks use (exact: a whole ratio).
        config = dataclasses.replace(config, color_voxel_size=ratio * config.voxel_size)
        self.config = config
        if (
            abs(config.voxel_size - grid.voxel_size) > 1e-9
            or abs(config.truncation - grid.truncation) > 1e-9
        ):
            raise ValueError(
                f"BlockSdfField: the config's voxel {config.voxel_size} m and "
                f"truncation {config.truncation} m must be the grid's "
                f"({grid.voxel_size} m, {grid.truncation} m)"
            )
        if grid.allocated == 0:
            raise ValueError("BlockSdfField: the block grid has no allocated block to train")
        self.grid = grid
        # (1, 1, S, 8, 64): the (1, C, ...) layout of a grid parameter, over the pool's memory.
        self.sdf = torch.nn.Parameter(grid.sdf.view(1, 1, grid.allocated, BLOCK, BLOCK**2))
        self.register_buffer("origin", grid.origin.clone())
        self.has_color = bool(color)
        self.color_ratio = ratio
        self.color_side = BLOCK // self.color_ratio  # colour vertices per block edge.
        side = self.color_side
        channels = config.color_features if color else 1
        # (1, C, S, side, side^2): slot s's colour vertices, channels first (the layout the
        # sparse-gradient kernels and LazyAdam take). Zero: the dense grid's initial value.
        self.color_grid = torch.nn.Parameter(
            torch.zeros(
                1, channels, grid.allocated if color else 0, side, side * side, device=grid.device
            )
        )
        self.decoder = (
            ColorDecoder(config.color_features, config.color_hidden)
            if color
            else torch.nn.Linear(1, 1)
        ).to(grid.device)
        nx, ny, nz = grid.shape
        self._n = torch.tensor([nx, ny, nz], device=grid.device)

    @property
    def color_voxel_size(self) -> float:
        """The colour vertices' spacing (m) on these blocks (see `color_ratio`)."""
        return self.color_ratio * self.grid.voxel_size

    def sync(self) -> bool:
        """Follows the grid after fusion allocated blocks or grew its box
        (`BlockGrid.allocate`, `BlockGrid.extend`): the parameter becomes a view of the grown
        pool (same slots, the values it held), and the origin and shape the grid's. Returns
        whether the parameter changed (a trainer's optimiser then follows it,
        `train.MapTrainer`)."""
        g = self.grid
        if tuple(self._n.tolist()) != tuple(g.shape) or not torch.equal(self.origin, g.origin):
            self.origin.copy_(g.origin)
            self._n = torch.tensor(list(g.shape), device=g.device)
            self._slot_blocks = None  # Block indices moved with the origin.
        if self.sdf.data_ptr() == g.sdf.data_ptr() and self.sdf.shape[2] == g.allocated:
            return False
        self.sdf = torch.nn.Parameter(
            g.sdf.view(1, 1, g.allocated, BLOCK, BLOCK**2), requires_grad=self.sdf.requires_grad
        )
        if self.has_color and self.color_grid.shape[2] < g.allocated:
            self.color_grid = torch.nn.Parameter(
                self.color_pool(), requires_grad=self.color_grid.requires_grad
            )
        self._slot_blocks = None
        return True

    def color_pool(self) -> torch.Tensor:
        """The colour pool (detached) over every allocated block of the grid: slots
        allocated since the last `sync` come last (`BlockGrid.allocate`) and read zero."""
        pool = self.color_grid.detach()
        missing = self.grid.allocated - pool.shape[2]
        if missing <= 0:
            return pool
        return torch.cat([pool, pool.new_zeros(pool.shape[:2] + (missing,) + pool.shape[3:])], 2)

    def frozen(self) -> "BlockSdfField":
        """A geometry-only copy on a frozen snapshot of the grid (`BlockGrid.snapshot`), for
        readers that must see one consistent map while this one trains (tracking, the
        renderer, density baselines: none reads colour)."""
        return BlockSdfField(self.grid.snapshot(), self.config, color=False)

    @property
    def device(self):
        return self.sdf.device

    @property
    def grid_shape(self):
        """(nx, ny, nz) vertex counts of the virtual grid."""
        return self.grid.shape

    def bounds(self):
        lo = self.origin.cpu().double().numpy()
        return lo, lo + (self._n.cpu().numpy() - 1) * self.grid.voxel_size

    def _flat_slots(self, ijk):
        """(pool index (...,), allocated (...,)) of (..., 3) vertex indices in the grid: the
        flat index into the (S * 512) pool, and whether the vertex's block is allocated."""
        i, j, k = ijk.unbind(-1)
        slot = self.grid.slot[k // BLOCK, j // BLOCK, i // BLOCK]
        local = ((k % BLOCK) * BLOCK + (j % BLOCK)) * BLOCK + (i % BLOCK)
        has = slot >= 0
        return torch.where(has, slot * BLOCK**3 + local, torch.zeros_like(slot)), has

    def _read(self, flat, has, detach=False):
        """Values at pool indices where `has`, +truncation elsewhere; within
        `sparse_grad.collecting` (and unless `detach`), the pool's gradient goes to the sink."""
        t = self.config.truncation
        out = torch.full(flat.shape, t, dtype=self.sdf.dtype, device=self.device)
        index = flat[has]
        sink = sparse_grad.active_sink()
        if detach:
            values = self.sdf.detach().reshape(-1)[index]
        elif sink is not None and torch.is_grad_enabled() and self.sdf.requires_grad:
            values = sparse_grad.gather(self.sdf, index, sink)[:, 0]
        else:
            values = self.sdf.reshape(-1)[index]
        return out.index_put((has,), values)

    def _cell_corners(self, points):
        """The trilinear stencil of (N, 3) world points: their cells' (N, 8, 3) corner vertex
        indices, the (N, 8) corner weights (differentiable in the points) and (N,) whether
        each point lies inside the grid."""
        p = (points - self.origin) / self.grid.voxel_size
        n = self._n.to(p.dtype)
        inside = ((p >= 0) & (p <= n - 1)).all(-1)
        p = torch.minimum(p.clamp(min=0), n - 1)
        base = torch.minimum(p.detach().floor().long(), (self._n - 2).clamp(min=0))
        frac = p - base
        corners = base[:, None, :] + _CORNERS.to(self.device)[None]
        c = _CORNERS.to(self.device, p.dtype)
        w = torch.where(c[None].bool(), frac[:, None, :], 1 - frac[:, None, :]).prod(-1)
        return corners, w, inside

    # -- queries (SdfGridField's) --------------------------------------------------------
    def _kernel_pool(self, pool, detach):
        """(pool or None, sink): the pool as `_PoolLookup` takes it (detached unless its
        gradient goes to this thread's sink), or None where the C kernel cannot do the
        lookup (no kernel, not on the CPU, or a pool gradient wanted without a sink: the
        torch path's autograd gradient)."""
        if pool.device.type != "cpu" or not kernel.has_block_lookup():
            return None, None
        sink = sparse_grad.active_sink()
        wants = not detach and torch.is_grad_enabled() and pool.requires_grad
        if wants and sink is None:
            return None, None
        return (pool if wants else pool.detach()), sink

    def query_sdf(self, points, detach_pool=False):
        """Signed distance (m) at (..., 3) world points -> (...), trilinear; differentiable
        in the points, and in the pool unless `detach_pool` (tracking reads it so)."""
        pool, sink = self._kernel_pool(self.sdf, detach_pool)
        if pool is not None:
            t = self.config.truncation
            layout = (
                (1, pool.shape[2], BLOCK, BLOCK, BLOCK),
                self.grid.slot.numpy(),
                self.origin.tolist(),
                self.grid.voxel_size,
                tuple(self._n.tolist()),
                t,
                t,
                True,
            )
            out = _PoolLookup.apply(points.reshape(-1, 3).float(), pool, layout, sink)
            return out.reshape(points.shape[:-1]).to(points.dtype)
        return self._query_sdf_torch(points, detach_pool)

    def _query_sdf_torch(self, points, detach_pool=False):
        """`query_sdf` in torch ops (any device; the kernel's reference)."""
        shape = points.shape[:-1]
        corners, w, inside = self._cell_corners(points.reshape(-1, 3))
        flat, has = self._flat_slots(corners)
        values = self._read(flat.reshape(-1), has.reshape(-1), detach_pool).reshape(-1, 8)
        out = (w * values).sum(-1)
        out = torch.where(inside, out, torch.full_like(out, self.config.truncation))
        return out.reshape(shape)

    @torch.no_grad()
    def observed_weight(self, points):
        """(...) trilinear share of observed vertices around (..., 3) world points: 1 where
        all eight are observed, 0 deep in unknown space and outside the grid (as
        `FastDepthRenderer.observed_weight` reads a dense map's observed grid)."""
        shape = points.shape[:-1]
        corners, w, inside = self._cell_corners(points.reshape(-1, 3).float())
        flat, has = self._flat_slots(corners)
        i, j, k = corners.unbind(-1)
        bits = (self.grid.state[k // BLOCK, j // BLOCK, i // BLOCK] == FREE).float()
        bits[has] = self.grid.observed.reshape(-1)[flat[has]].float()
        out = torch.where(inside, (w * bits).sum(-1), torch.zeros(len(w), device=self.device))
        return out.reshape(shape)

    def query_density(self, points):
        return sdf_to_density(self.query_sdf(points), self.config.beta)

    def query_color(self, points):
        """RGB in [0, 1] at (..., 3) world points -> (..., 3): the decoded trilinear colour
        features (zero at colour vertices outside allocated blocks); a constant grey on a
        geometry-only field."""
        if not self.has_color:
            return torch.full((*points.shape[:-1], 3), 0.5, device=self.device)
        return self.decoder(self.color_features(points))

    def color_features(self, points):
        """(..., C) trilinear colour features at (..., 3) world points; within
        `sparse_grad.collecting`, the colour pool's gradient goes to the sink."""
        pool, sink = self._kernel_pool(self.color_grid, False)
        if pool is not None:
            side, channels = self.color_side, pool.shape[1]
            vertices = tuple(max(2, side * b) for b in self.grid.block_shape)
            layout = (
                (channels, pool.shape[2], side, side, side),
                self.grid.slot.numpy(),
                self.origin.tolist(),
                self.color_voxel_size,
                vertices,
                0.0,
                0.0,
                False,
            )
            out = _PoolLookup.apply(points.reshape(-1, 3).float(), pool, layout, sink)
            return out.reshape(*points.shape[:-1], channels)
        return self._color_features_torch(points)

    def _color_features_torch(self, points):
        """`color_features` in torch ops (any device; the kernel's reference)."""
        shape = points.shape[:-1]
        side, pool = self.color_side, self.color_grid
        channels = pool.shape[1]
        p = (points.reshape(-1, 3) - self.origin) / self.color_voxel_size
        base = p.detach().floor().long()
        frac = p - base
        c = _CORNERS.to(self.device)
        corners = base[:, None, :] + c[None]  # (N, 8, 3) colour vertex indices.
        w = torch.where(c[None].bool(), frac[:, None, :], 1 - frac[:, None, :]).prod(-1)
        block = torch.div(corners, side, rounding_mode="floor")
        nb = torch.tensor(self.grid.block_shape, device=self.device)
        inside = ((block >= 0) & (block < nb)).all(-1)
        b = torch.where(inside[..., None], block, torch.zeros_like(block))
        slot = torch.where(inside, self.grid.slot[b[..., 2], b[..., 1], b[..., 0]], -1)
        # Blocks allocated after the last `sync` have no colour slot yet: zero.
        has = (slot >= 0) & (slot < pool.shape[2])
        li, lj, lk = (corners - block * side).unbind(-1)
        flat = slot.clamp(min=0) * side**3 + (lk * side + lj) * side + li
        index = flat[has]
        sink = sparse_grad.active_sink()
        if sink is not None and torch.is_grad_enabled() and pool.requires_grad:
            values = sparse_grad.gather(pool, index, sink)
        else:
            values = pool.reshape(channels, -1)[:, index].t()
        out = torch.zeros((*has.shape, channels), dtype=pool.dtype, device=self.device)
        out = out.index_put((has,), values)
        return (w[..., None] * out).sum(1).reshape(*shape, channels)

    @torch.no_grad()
    def color_from_dense(self, color_grid: torch.Tensor):
        """Fills the colour pool from a dense (1, C, cz, cy, cx) colour feature grid on the
        same origin at this field's colour spacing (`SdfGridField.color_grid` where its
        `color_voxel_size` is `color_voxel_size` here): each allocated block's colour
        vertices take the dense grid's values, zero past its end."""
        if not self.has_color:
            raise ValueError("color_from_dense: this block field is geometry only")
        dense = color_grid.detach().to(self.device)
        if dense.dim() != 5 or dense.shape[1] != self.color_grid.shape[1]:
            raise ValueError(
                f"color_from_dense: expected (1, {self.color_grid.shape[1]}, "
                f"cz, cy, cx) features, got {tuple(dense.shape)}"
            )
        side = self.color_side
        blocks = self._block_of_slot()  # (S, 3) (bx, by, bz)
        r = torch.arange(side, device=self.device)
        kk, jj, ii = torch.meshgrid(r, r, r, indexing="ij")
        ijk = blocks[:, None, :] * side + torch.stack([ii, jj, kk], -1).reshape(1, -1, 3)
        cz, cy, cx = dense.shape[2:]
        inside = (ijk < torch.tensor([cx, cy, cz], device=self.device)).all(-1)
        i, j, k = ijk.clamp(min=0).unbind(-1)
        values = dense[0][:, k.clamp(max=cz - 1), j.clamp(max=cy - 1), i.clamp(max=cx - 1)]
        values = values * inside.to(values.dtype)
        self.color_grid.data.copy_(values.reshape(self.color_grid.shape))

    def random_vertex_indices(self, n, generator):
        """(n, 3) random (i, j, k) vertex indices of allocated blocks, away from the grid's
        faces (the eikonal term's central differences reach one vertex beyond)."""
        cells = torch.randint(
            0, self.grid.allocated * BLOCK**3, (n,), device=self.device, generator=generator
        )
        slot, local = cells // BLOCK**3, cells % BLOCK**3
        block = self._block_of_slot()[slot]  # (n, 3) (bx, by, bz)
        ijk = block * BLOCK + torch.stack(
            [local % BLOCK, (local // BLOCK) % BLOCK, local // BLOCK**2], -1
        )
        return torch.minimum(ijk.clamp(min=1), self._n - 2)

    def vertex_indices_near(self, points, n, reach, generator):
        """(n, 3) random (i, j, k) vertex indices within `reach` voxels (per axis) of random
        ones of the (P, 3) world `points`, away from the grid's faces."""
        pick = torch.randint(0, len(points), (n,), device=self.device, generator=generator)
        base = torch.round((points[pick] - self.origin) / self.grid.voxel_size).long()
        offset = torch.randint(-reach, reach + 1, (n, 3), device=self.device, generator=generator)
        return torch.minimum((base + offset).clamp(min=1), self._n - 2)

    def sdf_at_ijk(self, ijk):
        """SDF values at (..., 3) vertex indices (read as `query_sdf` reads vertices)."""
        flat, has = self._flat_slots(ijk)
        return self._read(flat.reshape(-1), has.reshape(-1)).reshape(ijk.shape[:-1])

    def _block_of_slot(self):
        """(S, 3) (bx, by, bz) of each pool slot."""
        if (
            getattr(self, "_slot_blocks", None) is None
            or len(self._slot_blocks) != self.grid.allocated
        ):
            index = (self.grid.slot >= 0).nonzero()  # (S, 3) (bz, by, bx)
            out = torch.empty((self.grid.allocated, 3), dtype=torch.int64, device=self.device)
            out[self.grid.slot[index[:, 0], index[:, 1], index[:, 2]]] = index.flip(-1)
            self._slot_blocks = out
        return self._slot_blocks

    def observed_fraction(self) -> float:
        """Share of the virtual grid's vertices that are observed (free blocks and the
        observed bits of allocated ones, the last blocks' overhang left out)."""
        g = self.grid
        nx, ny, nz = g.shape
        counts = [
            np.minimum(BLOCK, n - BLOCK * np.arange(nb))
            for n, nb in zip((nz, ny, nx), g.block_shape[::-1])
        ]
        real = counts[0][:, None, None] * counts[1][None, :, None] * counts[2][None, None, :]
        state = g.state.cpu().numpy()
        total = float(real[state == FREE].sum())
        if g.allocated:
            index = (g.slot >= 0).nonzero()
            slots = g.slot[index[:, 0], index[:, 1], index[:, 2]]
            b = index.cpu().numpy()
            local = np.arange(BLOCK)
            inside = (
                (local[None, :, None, None] < (nz - BLOCK * b[:, 0])[:, None, None, None])
                & (local[None, None, :, None] < (ny - BLOCK * b[:, 1])[:, None, None, None])
                & (local[None, None, None, :] < (nx - BLOCK * b[:, 2])[:, None, None, None])
            )
            total += float((g.observed[slots].cpu().numpy() & inside).sum())
        return total / float(nx * ny * nz)

    def clamp_(self):
        with torch.no_grad():
            t = self.config.truncation
            self.sdf.clamp_(-t, t)
