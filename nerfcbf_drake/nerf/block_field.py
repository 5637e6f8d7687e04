"""The map's learned SDF on sparse voxel blocks, trainable by `train.MapTrainer` (issue "Maps
that scale with the world", step 1).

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

Geometry only: the field has no colour grid (`query_color` is a constant grey, without
gradient), so train it with `TrainConfig.w_color = 0` and without map-guided samples
(`n_guided = 0`: the guide renderer reads a dense grid); `MapTrainer` refuses otherwise.
"""

import numpy as np
import torch

from nerfcbf_drake.nerf import sparse_grad
from nerfcbf_drake.nerf.blocks import BLOCK, FREE, BlockGrid
from nerfcbf_drake.nerf.field import FieldConfig, sdf_to_density

_CORNERS = torch.tensor([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])


class BlockSdfField(torch.nn.Module):
    """Trainable SDF on a `BlockGrid`'s pool (see module docstring).

    Args:
        grid: a CPU or GPU BlockGrid (e.g. from `block_fusion.fuse_blocks`); its pool is the
            parameter: after allocating blocks or growing the grid, call `sync`.
        config: the field's FieldConfig (voxel size and truncation must be the grid's).
    """

    def __init__(self, grid: BlockGrid, config: FieldConfig):
        super().__init__()
        self.config = config.validate()
        if abs(config.voxel_size - grid.voxel_size) > 1e-9 or abs(
                config.truncation - grid.truncation) > 1e-9:
            raise ValueError(f"BlockSdfField: the config's voxel {config.voxel_size} m and "
                             f"truncation {config.truncation} m must be the grid's "
                             f"({grid.voxel_size} m, {grid.truncation} m)")
        if grid.allocated == 0:
            raise ValueError("BlockSdfField: the block grid has no allocated block to train")
        self.grid = grid
        # (1, 1, S, 8, 64): the (1, C, ...) layout of a grid parameter, over the pool's memory.
        self.sdf = torch.nn.Parameter(grid.sdf.view(1, 1, grid.allocated, BLOCK, BLOCK ** 2))
        self.register_buffer("origin", grid.origin.clone())
        self.color_grid = torch.nn.Parameter(torch.zeros(1, 1, 1, 1, 1, device=grid.device))
        self.decoder = torch.nn.Linear(1, 1).to(grid.device)  # Colour is not learned here.
        nx, ny, nz = grid.shape
        self._n = torch.tensor([nx, ny, nz], device=grid.device)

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
        self.sdf = torch.nn.Parameter(g.sdf.view(1, 1, g.allocated, BLOCK, BLOCK ** 2),
                                      requires_grad=self.sdf.requires_grad)
        self._slot_blocks = None
        return True

    def frozen(self) -> "BlockSdfField":
        """A copy on a frozen snapshot of the grid (`BlockGrid.snapshot`), for readers that
        must see one consistent map while this one trains (tracking, the renderer)."""
        return BlockSdfField(self.grid.snapshot(), self.config)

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
        return torch.where(has, slot * BLOCK ** 3 + local, torch.zeros_like(slot)), has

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
    def query_sdf(self, points, detach_pool=False):
        """Signed distance (m) at (..., 3) world points -> (...), trilinear; differentiable
        in the points, and in the pool unless `detach_pool` (tracking reads it so)."""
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
        """A constant grey (no colour is learned on blocks)."""
        return torch.full((*points.shape[:-1], 3), 0.5, device=self.device)

    def random_vertex_indices(self, n, generator):
        """(n, 3) random (i, j, k) vertex indices of allocated blocks, away from the grid's
        faces (the eikonal term's central differences reach one vertex beyond)."""
        cells = torch.randint(0, self.grid.allocated * BLOCK ** 3, (n,), device=self.device,
                              generator=generator)
        slot, local = cells // BLOCK ** 3, cells % BLOCK ** 3
        block = self._block_of_slot()[slot]  # (n, 3) (bx, by, bz)
        ijk = block * BLOCK + torch.stack([local % BLOCK, (local // BLOCK) % BLOCK,
                                           local // BLOCK ** 2], -1)
        return torch.minimum(ijk.clamp(min=1), self._n - 2)

    def vertex_indices_near(self, points, n, reach, generator):
        """(n, 3) random (i, j, k) vertex indices within `reach` voxels (per axis) of random
        ones of the (P, 3) world `points`, away from the grid's faces."""
        pick = torch.randint(0, len(points), (n,), device=self.device, generator=generator)
        base = torch.round((points[pick] - self.origin) / self.grid.voxel_size).long()
        offset = torch.randint(-reach, reach + 1, (n, 3), device=self.device,
                               generator=generator)
        return torch.minimum((base + offset).clamp(min=1), self._n - 2)

    def sdf_at_ijk(self, ijk):
        """SDF values at (..., 3) vertex indices (read as `query_sdf` reads vertices)."""
        flat, has = self._flat_slots(ijk)
        return self._read(flat.reshape(-1), has.reshape(-1)).reshape(ijk.shape[:-1])

    def _block_of_slot(self):
        """(S, 3) (bx, by, bz) of each pool slot."""
        if getattr(self, "_slot_blocks", None) is None or len(self._slot_blocks) != \
                self.grid.allocated:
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
        counts = [np.minimum(BLOCK, n - BLOCK * np.arange(nb)) for n, nb in
                  zip((nz, ny, nx), g.block_shape[::-1])]
        real = counts[0][:, None, None] * counts[1][None, :, None] * counts[2][None, None, :]
        state = g.state.cpu().numpy()
        total = float(real[state == FREE].sum())
        if g.allocated:
            index = (g.slot >= 0).nonzero()
            slots = g.slot[index[:, 0], index[:, 1], index[:, 2]]
            b = index.cpu().numpy()
            local = np.arange(BLOCK)
            inside = ((local[None, :, None, None] < (nz - BLOCK * b[:, 0])[:, None, None, None])
                      & (local[None, None, :, None] < (ny - BLOCK * b[:, 1])[:, None, None, None])
                      & (local[None, None, None, :] < (nx - BLOCK * b[:, 2])[:, None, None, None]))
            total += float((g.observed[slots].cpu().numpy() & inside).sum())
        return total / float(nx * ny * nz)

    def clamp_(self):
        with torch.no_grad():
            t = self.config.truncation
            self.sdf.clamp_(-t, t)
