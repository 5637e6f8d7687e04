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

`BlockSdfField` is the block storage of `map_field.MapField`: it keeps its observed bits in
the blocks, its snapshot for readers is a frozen copy of the grid (or the live one until
online mapping writes into it) with its render blocks (`BlockSnapshot`), keyframes fuse into
its blocks (`BlockKeyframeFusion`), and it grows past its build by extending the grid
(`BlockGrowth`).
"""

import dataclasses
from typing import Callable, ClassVar, Optional, Sequence

import numpy as np
import numpy.typing as npt
import torch

from nerfcbf_drake.nerf import kernel, sparse_grad
from nerfcbf_drake.nerf.block_fusion import fuse_blocks
from nerfcbf_drake.nerf.blocks import BLOCK, FREE, BlockGrid, RenderBlocks
from nerfcbf_drake.nerf.depth_renderer import BAND_BETAS, SKIP_CAP
from nerfcbf_drake.nerf.field import (
    ColorDecoder,
    FieldConfig,
    NerfMapLike,
    field_config_from,
    sdf_to_density,
)
from nerfcbf_drake.nerf.map_field import CheckpointMismatch, Config, Growth, RenderSnapshot
from nerfcbf_drake.nerf.observed import pack_observed, unpack_observed
from nerfcbf_drake.sensing.camera import PinholeCameraConfig

_CORNERS = torch.tensor([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])
# A vertex and its six neighbours (x y z offsets), in the eikonal term's order.
_NEIGHBOURS = torch.tensor(
    [[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
)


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
    """Trainable SDF on a `BlockGrid`'s pool (see module docstring; the block
    `map_field.MapField`).

    Args:
        grid: a CPU or GPU BlockGrid (e.g. from `block_fusion.fuse_blocks`); its pool is the
            parameter: after allocating blocks or growing the grid, call `sync`.
        config: the field's FieldConfig (voxel size and truncation must be the grid's).
        color: learn colour on the blocks (a colour pool of zeros and a fresh decoder);
            False: geometry only (see the module docstring).
    """

    storage: ClassVar[str] = "blocks"
    origin: torch.Tensor  # A buffer: (3,) world position of the grid's vertex (0, 0, 0).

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
        # The box the field was built for (before padding; a build or checkpoint sets it):
        # by default the grid's.
        lo = grid.origin.double().cpu().numpy()
        hi = lo + (np.asarray(grid.shape) - 1) * grid.voxel_size
        self.construct_bounds: tuple = ([float(v) for v in lo], [float(v) for v in hi])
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
        self.decoder: torch.nn.Module = (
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
            # Block indices moved with the origin.
            self._slot_blocks: Optional[torch.Tensor] = None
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
    def device(self) -> torch.device:
        return self.sdf.device

    @property
    def grid_shape(self) -> tuple:
        """(nx, ny, nz) vertex counts of the virtual grid."""
        return self.grid.shape

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = self.origin.cpu().double().numpy()
        return lo, lo + (self._n.cpu().numpy() - 1) * self.grid.voxel_size

    def _flat_slots(self, ijk: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(pool index (...,), allocated (...,)) of (..., 3) vertex indices in the grid: the
        flat index into the (S * 512) pool, and whether the vertex's block is allocated."""
        i, j, k = ijk.unbind(-1)
        slot = self.grid.slot[k // BLOCK, j // BLOCK, i // BLOCK]
        local = ((k % BLOCK) * BLOCK + (j % BLOCK)) * BLOCK + (i % BLOCK)
        has = slot >= 0
        return torch.where(has, slot * BLOCK**3 + local, torch.zeros_like(slot)), has

    def _read(self, flat: torch.Tensor, has: torch.Tensor, detach: bool = False) -> torch.Tensor:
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

    def _cell_corners(
        self, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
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
    def _kernel_pool(
        self, pool: torch.Tensor, detach: bool
    ) -> tuple[Optional[torch.Tensor], Optional[sparse_grad.GradSink]]:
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

    def query_sdf(self, points: torch.Tensor, detach_pool: bool = False) -> torch.Tensor:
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

    def _query_sdf_torch(self, points: torch.Tensor, detach_pool: bool = False) -> torch.Tensor:
        """`query_sdf` in torch ops (any device; the kernel's reference)."""
        shape = points.shape[:-1]
        corners, w, inside = self._cell_corners(points.reshape(-1, 3))
        flat, has = self._flat_slots(corners)
        values = self._read(flat.reshape(-1), has.reshape(-1), detach_pool).reshape(-1, 8)
        out = (w * values).sum(-1)
        out = torch.where(inside, out, torch.full_like(out, self.config.truncation))
        return out.reshape(shape)

    @torch.no_grad()
    def observed_weight(self, points: torch.Tensor) -> torch.Tensor:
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

    def query_density(self, points: torch.Tensor) -> torch.Tensor:
        return sdf_to_density(self.query_sdf(points), self.config.beta)

    def query_color(self, points: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1] at (..., 3) world points -> (..., 3): the decoded trilinear colour
        features (zero at colour vertices outside allocated blocks); a constant grey on a
        geometry-only field."""
        if not self.has_color:
            return torch.full((*points.shape[:-1], 3), 0.5, device=self.device)
        return self.decoder(self.color_features(points))

    def color_features(self, points: torch.Tensor) -> torch.Tensor:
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

    def _color_features_torch(self, points: torch.Tensor) -> torch.Tensor:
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
    def color_from_dense(self, color_grid: torch.Tensor) -> None:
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

    def random_vertex_indices(self, n: int, generator: torch.Generator) -> torch.Tensor:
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

    def vertex_indices_near(
        self, points: torch.Tensor, n: int, reach: int, generator: torch.Generator
    ) -> torch.Tensor:
        """(n, 3) random (i, j, k) vertex indices within `reach` voxels (per axis) of random
        ones of the (P, 3) world `points`, away from the grid's faces."""
        pick = torch.randint(0, len(points), (n,), device=self.device, generator=generator)
        base = torch.round((points[pick] - self.origin) / self.grid.voxel_size).long()
        offset = torch.randint(-reach, reach + 1, (n, 3), device=self.device, generator=generator)
        return torch.minimum((base + offset).clamp(min=1), self._n - 2)

    def sdf_at_ijk(self, ijk: torch.Tensor) -> torch.Tensor:
        """SDF values at (..., 3) vertex indices (read as `query_sdf` reads vertices)."""
        flat, has = self._flat_slots(ijk)
        return self._read(flat.reshape(-1), has.reshape(-1)).reshape(ijk.shape[:-1])

    def _block_of_slot(self) -> torch.Tensor:
        """(S, 3) (bx, by, bz) of each pool slot."""
        blocks: Optional[torch.Tensor] = getattr(self, "_slot_blocks", None)
        if blocks is None or len(blocks) != self.grid.allocated:
            index = (self.grid.slot >= 0).nonzero()  # (S, 3) (bz, by, bx)
            blocks = torch.empty((self.grid.allocated, 3), dtype=torch.int64, device=self.device)
            blocks[self.grid.slot[index[:, 0], index[:, 1], index[:, 2]]] = index.flip(-1)
            self._slot_blocks = blocks
        return blocks

    def observed_fraction(self, observed: Optional[torch.Tensor] = None) -> float:
        """Share of the virtual grid's vertices that are observed (free blocks and the
        observed bits of allocated ones, the last blocks' overhang left out); `observed`
        must be None (the bits live in the blocks)."""
        _no_mask_beside(observed)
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

    def clamp_(self) -> None:
        with torch.no_grad():
            t = self.config.truncation
            self.sdf.clamp_(-t, t)

    # -- the MapField interface ----------------------------------------------------------
    def frozen_sdf(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """The SDF of a frozen copy of the grid (`frozen`), its pool detached (`MapField`)."""
        copy = self.frozen()
        return lambda points: copy.query_sdf(points, detach_pool=True)

    def has_observed(self, observed: Optional[torch.Tensor]) -> bool:
        """Always: the observed bits live in the blocks (`observed` must be None)."""
        _no_mask_beside(observed)
        return True

    def render_snapshot(
        self,
        config: Config,
        observed: Optional[torch.Tensor],
        closed_faces: Optional[np.ndarray],
        previous: Optional[RenderSnapshot],
        freeze: bool,
        backend: Callable[[], str],
    ) -> "BlockSnapshot":
        """The block snapshot (`BlockSnapshot`); `config.storage` does not apply (a field on
        blocks renders from its blocks)."""
        del config
        _no_mask_beside(observed)
        return BlockSnapshot(self, closed_faces, previous, freeze, backend)

    def check_trainable(self, config: Config) -> None:
        """Refuses map-guided samples (their renderer reads a dense grid) and, on a
        geometry-only field, the colour loss."""
        if config.n_guided:
            raise ValueError(
                "a map on sparse blocks trains without map-guided samples (their "
                f"renderer reads a dense grid): set n_guided = 0 (got {config.n_guided})"
            )
        if config.w_color and not self.has_color:
            raise ValueError(
                "this map on sparse blocks is geometry only (no colour pool, "
                f"e.g. an older checkpoint): train it with w_color = 0 (got "
                f"{config.w_color})"
            )

    def train_config(self, config: Config, online: bool) -> Config:
        """No map-guided samples; online (keyframes) also colour only where the blocks hold
        it, and the eikonal term near the batch's surface points, so a step changes only
        blocks near what its rays saw (a commit then rebuilds only those)."""
        config = dataclasses.replace(config, n_guided=0)
        if online:
            config = dataclasses.replace(
                config,
                eikonal_near_surface=True,
                w_color=config.w_color if self.has_color else 0.0,
            )
        return config

    def eikonal_values(
        self,
        n: int,
        generator: torch.Generator,
        near: Optional[torch.Tensor] = None,
        reach: int = 3,
    ) -> torch.Tensor:
        """(7, n) SDF values of n random vertices of allocated blocks (elsewhere the field is
        constant), or within `reach` voxels of the world points `near`, and their six
        neighbours."""
        if near is None:
            ijk = self.random_vertex_indices(n, generator)
        else:
            ijk = self.vertex_indices_near(near, n, reach, generator)
        return self.sdf_at_ijk(ijk[None] + _NEIGHBOURS.to(ijk.device)[:, None])

    def grower(self, nerf_map: NerfMapLike) -> "BlockGrowth":
        return BlockGrowth(nerf_map)

    def keyframe_fusion(
        self, nerf_map: NerfMapLike, prior_weight: float, max_weight: float, fuse: bool
    ) -> "BlockKeyframeFusion":
        """Keyframes always fuse into the blocks (the observed bits live there: `fuse` is
        not an option)."""
        del fuse
        return BlockKeyframeFusion(nerf_map, prior_weight, max_weight)

    def checkpoint_state(self, observed: Optional[torch.Tensor]) -> dict:
        """The block grid's tables (slot, state, free-block weight) and pool of allocated
        blocks (SDF, observed bits packed), the colour pool and decoder where the field keeps
        colour; not the fusion weights (a loaded map resumes fusion at weight 1 per observed
        vertex, `BlockGrid.from_dense`'s convention)."""
        _no_mask_beside(observed)
        g = self.grid
        state = {
            "slot": g.slot.cpu().to(torch.int32).clone(),
            "state": g.state.cpu().clone(),
            "block_weight": g.block_weight.cpu().clone(),
            "sdf": g.sdf.detach().cpu().clone(),
        }
        if self.has_color:
            state["color_grid"] = self.color_pool().cpu().clone()
            state.update(
                {
                    f"decoder.{k}": v.detach().cpu().clone()
                    for k, v in self.decoder.state_dict().items()
                }
            )
        bits, bits_shape = pack_observed(g.observed)
        return {
            "storage": self.storage,
            "field_config": dataclasses.asdict(self.config),
            "construct_lo": self.construct_bounds[0],
            "construct_hi": self.construct_bounds[1],
            "origin": [float(v) for v in g.origin.cpu()],
            "grid_shape": list(g.shape),
            "state_dict": state,
            "observed": bits,
            "observed_shape": bits_shape,
        }

    @classmethod
    def from_checkpoint(
        cls, payload: dict, device: str
    ) -> tuple["BlockSdfField", Optional[torch.Tensor]]:
        """(field, None) of the entries `checkpoint_state` wrote, on the CPU only."""
        if torch.device(device).type != "cpu":
            raise CheckpointMismatch(
                f"a map on sparse blocks loads on the CPU only (device {device!r})"
            )
        config = field_config_from(payload["field_config"])
        state = payload["state_dict"]
        grid = BlockGrid(
            payload["origin"], config.voxel_size, payload["grid_shape"], config.truncation
        )
        slot, block_state = state["slot"].to(torch.int64), state["state"]
        sdf = state["sdf"]
        if tuple(slot.shape) != tuple(grid.slot.shape) or slot.shape != block_state.shape:
            raise CheckpointMismatch(
                f"block table shape {tuple(slot.shape)} does not match the grid's "
                f"{tuple(grid.slot.shape)}"
            )
        n = sdf.shape[0]
        used = slot[slot >= 0]
        if (
            sdf.dim() != 4
            or tuple(sdf.shape[1:]) != (BLOCK,) * 3
            or int(slot.max()) >= n
            or len(used) != n
            or len(torch.unique(used)) != n
        ):
            raise CheckpointMismatch(f"its block table and pool of {n} blocks do not agree")
        observed = unpack_observed(payload["observed"], payload["observed_shape"])
        if tuple(observed.shape) != tuple(sdf.shape):
            raise CheckpointMismatch(f"observed bits {tuple(observed.shape)} do not match the pool")
        grid.slot, grid.state = slot, block_state.to(torch.uint8)
        grid.block_weight = state["block_weight"].float()
        grid.sdf, grid.observed = sdf.float().contiguous(), observed
        grid.drop_weights()  # Made from the observed bits if fusion ever continues.
        color = "color_grid" in state
        field = cls(grid, config, color=color)
        if color:
            if tuple(state["color_grid"].shape) != tuple(field.color_grid.shape):
                raise CheckpointMismatch(
                    f"colour pool {tuple(state['color_grid'].shape)} does not match "
                    f"the block pool's {tuple(field.color_grid.shape)}"
                )
            field.color_grid.data.copy_(state["color_grid"])
            field.decoder.load_state_dict(
                {k[len("decoder.") :]: v for k, v in state.items() if k.startswith("decoder.")}
            )
        field.construct_bounds = (payload["construct_lo"], payload["construct_hi"])
        return field, None


def _no_mask_beside(observed: Optional[torch.Tensor]) -> None:
    if observed is not None:
        raise ValueError(
            "a map on sparse blocks keeps its observed bits in the blocks: pass observed=None"
        )


class BlockSnapshot:
    """A block field's snapshot for readers (`map_field.RenderSnapshot`): with `freeze`, a
    frozen copy of its block grid (`field_view`: what tracking reads while online mapping
    trains and grows the field; without, the field itself: a map nothing maps online keeps
    one copy of its pool) and its render blocks, built from that grid without a dense grid
    (`RenderBlocks.from_grid`: unobserved vertices solid as in `solid_unobserved`, the dense
    snapshot's skip grid). Only the C kernel reads them; there is no dense `field_sdf`.
    With `previous` (the last snapshot of this field) only what changed since is rebuilt
    (`RenderBlocks.from_grid`'s update: the same renders)."""

    field_sdf = sdf = skip = sdf_np = skip_np = None  # No dense copy.
    blocks: RenderBlocks

    def __init__(
        self,
        field: BlockSdfField,
        closed_faces: Optional[np.ndarray],
        previous: Optional[RenderSnapshot],
        freeze: bool,
        backend: Callable[[], str],
    ):
        if backend() != "c":
            raise ValueError(
                "a map on sparse blocks renders with the C kernel only (CPU, "
                "the compiled extension)"
            )
        self.field = field
        self.freeze = bool(freeze)
        with torch.no_grad():
            self.field_view = field.frozen() if self.freeze else field
        self.origin = self.field_view.origin.detach().clone()
        self.band = BAND_BETAS * field.config.beta
        self.skip_cells: Optional[int] = None
        before = None
        # A block field's last snapshot is one of these (`BlockSdfField.render_snapshot`).
        if (
            self.freeze
            and isinstance(previous, BlockSnapshot)
            and previous.field is field
            and previous.freeze
            and previous.blocks is not None
        ):
            before = (previous.blocks, previous.field_view.grid)
        self.blocks = RenderBlocks.from_grid(
            self.field_view.grid, self.band, SKIP_CAP, closed_faces, previous=before
        )

    @property
    def kernel_grid(self) -> tuple:
        return (self.blocks, None)

    @property
    def has_observed(self) -> bool:
        return True

    def field_sdf_at(self, points: torch.Tensor) -> torch.Tensor:
        return self.field_view.query_sdf(points, detach_pool=True)

    def observed_weight(self, points: torch.Tensor) -> torch.Tensor:
        return self.field_view.observed_weight(points)

    def cameras_in_solid(self, X_WC: np.ndarray) -> np.ndarray:
        fc = self.field.config
        grid = (X_WC[:, :3, 3] - self.origin.cpu().numpy()) / fc.voxel_size
        return self.blocks.sdf_at(grid, fc.truncation) < 0


class GridExtension:
    """A block grid's growth (`map_field.Growth`): tables re-indexed, every allocated block in
    its pool slot, so per-slot state stays as it is. The last snapshot (a frozen copy, or the
    live field before online mapping first fuses) stays consistent; the next commit, after
    fusion or training, shows the grown grid (a full render-block rebuild, kept off the
    control thread where mapping runs on its own)."""

    commit_now = False

    def carry(self, values: torch.Tensor, colour: bool = False) -> torch.Tensor:
        del colour
        return values


class BlockGrowth:
    """How a map on blocks grows past its build (`map_field.MapGrowth`): its grid extends by
    whole blocks (`BlockGrid.extend`) to the box asked for, as far as the scene's bounds
    reach; allocated blocks keep their slots and the origin moves back by whole blocks."""

    def __init__(self, nerf_map: NerfMapLike):
        self.map = nerf_map

    def _extension(
        self, lo: npt.ArrayLike, hi: npt.ArrayLike
    ) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(low, high) whole blocks (x, y, z) the grid grows by to cover lo .. hi within the
        scene's bounds, or None: it covers them (or the map has no scene bounds)."""
        scene = self.map.scene
        if "bounds_lo" not in scene:
            return None
        grid = self.map.field.grid
        v = grid.voxel_size
        lo = np.maximum(np.asarray(lo, np.float64), np.asarray(scene["bounds_lo"]))
        hi = np.minimum(np.asarray(hi, np.float64), np.asarray(scene["bounds_hi"]))
        if np.any(lo > hi):
            return None
        origin = grid.origin.cpu().double().numpy()
        nb = np.array(grid.block_shape)
        side = BLOCK * v
        tol = 1e-6
        low = np.maximum(np.ceil((origin - lo) / side - tol), 0).astype(np.int64)
        origin = origin - low * side
        top = origin + (np.array(grid.shape) + BLOCK * low - 1) * v
        # A grown axis ends on a whole block: its last vertex is 8 (blocks) - 1 voxels on.
        high = np.where(
            hi > top + tol,
            np.maximum(np.ceil(((hi - origin) / v + 1) / BLOCK - tol) - nb - low, 0),
            0,
        ).astype(np.int64)
        return (low, high) if low.any() or high.any() else None

    def needs(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        return self._extension(lo, hi) is not None

    def cover(self, lo: np.ndarray, hi: np.ndarray) -> Optional[GridExtension]:
        """Grows the grid to cover the world box lo .. hi within the scene's bounds; what it
        gains is unknown (solid to renders) until a frame observes it. The field follows
        (`BlockSdfField.sync`). None: the grid already covered the box, or the map has no
        scene bounds."""
        extension = self._extension(lo, hi)
        if extension is None:
            return None
        self.map.field.grid.extend(*extension)
        self.map.field.sync()
        return GridExtension()


class BlockKeyframeFusion:
    """Keyframe fusion into a map on blocks (`map_field.KeyframeFusion`, `nerf.block_fusion`):
    each keyframe allocates blocks where it finds surfaces and marks observed empty space
    free, with the no-return rule only for vertices nothing observed (as on a dense map); the
    field (and so its trainer) follows the grown pool. The build's weights were dropped: each
    observed vertex resumes at `prior_weight`, as on a dense map."""

    def __init__(self, nerf_map: NerfMapLike, prior_weight: float, max_weight: float):
        self.map = nerf_map
        self.prior_weight = float(prior_weight)
        self.max_weight = float(max_weight)

    def fuse(
        self,
        depth: np.ndarray,
        X_WC: np.ndarray,
        camera_config: PinholeCameraConfig,
        free_depth: float,
    ) -> None:
        field = self.map.field
        grid = field.grid
        # Readers must not see the grid change under them: from the first fusion on, every
        # snapshot is a frozen copy, and the live one is replaced by such a copy at once.
        first = not self.map.frozen_snapshots
        self.map.frozen_snapshots = True
        grid.ensure_weights(self.prior_weight)
        fuse_blocks(
            grid,
            depth[None],
            np.asarray(X_WC, np.float64)[None],
            camera_config,
            max_weight=self.max_weight,
            free_depth=free_depth,
            free_unseen_only=True,
            threads=1,
        )
        field.sync()
        if first:
            self.map.commit()

    def assume_free(self, near: torch.Tensor, start: Sequence[int]) -> int:
        """The unobserved vertices of `near` are written into their blocks (allocated if need
        be) as observed free space at weight 0."""
        field = self.map.field
        grid = field.grid
        k, j, i = near.nonzero(as_tuple=True)
        ijk = torch.stack([i + start[0], j + start[1], k + start[2]], -1)
        if not len(ijk):
            return 0
        self.map.frozen_snapshots = True
        with torch.no_grad():
            _, observed = grid.vertex_values(ijk)
            ijk = ijk[~observed]
            if not len(ijk):
                return 0
            grid.ensure_weights(self.prior_weight)
            slot = grid.allocate(ijk // BLOCK)  # Each vertex's block's slot.
            li, lj, lk = (ijk % BLOCK).unbind(-1)
            grid.sdf[slot, lk, lj, li] = grid.truncation
            grid.observed[slot, lk, lj, li] = True
            grid.weight[slot, lk, lj, li] = 0.0
            field.sync()
        return int(len(ijk))

    def follow(self, growth: Growth) -> None:
        """Nothing to carry: fusion's weights live in the pool, which growth leaves alone."""
        del growth
