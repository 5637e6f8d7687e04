"""Sparse voxel blocks: a vertex grid stored as 8x8x8-vertex blocks, allocated only where the
map holds a surface (issue "Maps that scale with the world", step 1).

The dense map (`field.SdfGridField`) keeps a float for every vertex of the explored box, so its
memory grows with the box's volume: mostly air, sky and the inside of walls in a large scene.
`BlockGrid` keeps the same virtual vertex grid (same origin, spacing and (i, j, k) indexing)
as a table of blocks, each in one of three states:

* **allocated**: its 512 vertices' SDF values and observed bits live in a pool slot;
* **free**: observed, and no surface within the truncation band anywhere in it: every vertex
  reads +truncation, observed (what fusion writes in empty space);
* **unknown**: never observed: every vertex reads -truncation, unobserved (the solid stand-in
  the dense renderer gives unobserved vertices, `fast_render.solid_unobserved`).

So memory grows with the observed surface (allocated blocks) plus one byte and one int per
block of the box for the table. Lookups (`vertex_values`, `query`) read exactly what the dense
grid with unobserved vertices made solid reads: `from_dense` then `to_dense` gives back every
observed vertex and the observed mask bit for bit, and the solid stand-in everywhere else
(tested), and `query` is differentiable in the pool, so a trainer can optimise the pool as it
does the dense grid.

Not yet wired in: the C renderer and min-depth query, fusion and training still use a dense
grid, the map's window (docs/nerf_map.md, "Sparse voxel blocks"); what leaves that window is
kept in `nerf.window.BlockArchive`, an unbounded lattice without a differentiable query. This
fixed-box storage, differentiable in its pool, is what the renderer and trainer would read.
"""

from dataclasses import dataclass

import numpy as np
import torch

BLOCK = 8  # vertices per block edge.
UNKNOWN, FREE, ALLOCATED = 0, 1, 2  # block states.


@dataclass
class BlockStats:
    """What a block grid holds (counts) and what it takes (bytes)."""

    blocks: int  # blocks of the box (table size).
    allocated: int
    free: int
    unknown: int
    bytes: int  # table + states + pool (SDF float32 + observed bits as bytes).
    dense_bytes: int  # the same grid dense: SDF float32 + observed bool per vertex.


class BlockGrid:
    """An (nx, ny, nz)-vertex grid at `origin + (i, j, k) * voxel_size`, stored in blocks.

    Args:
        origin: (3,) world position of vertex (0, 0, 0).
        voxel_size: vertex spacing (m).
        shape: (nx, ny, nz) vertex counts of the virtual grid.
        truncation: the SDF's clamp (m): free blocks read +truncation, unknown ones -truncation.
        device: torch device of the pool and tables.
    """

    def __init__(self, origin, voxel_size, shape, truncation, device="cpu"):
        self.origin = torch.as_tensor(np.asarray(origin, np.float32), device=device)
        self.voxel_size = float(voxel_size)
        self.shape = tuple(int(n) for n in shape)
        self.truncation = float(truncation)
        nbx, nby, nbz = (-(-n // BLOCK) for n in self.shape)
        self.block_shape = (nbx, nby, nbz)
        # Table and states in (z, y, x) order, like the dense grid's (nz, ny, nx).
        self.slot = torch.full((nbz, nby, nbx), -1, dtype=torch.int64, device=device)
        self.state = torch.zeros((nbz, nby, nbx), dtype=torch.uint8, device=device)
        self.sdf = torch.zeros((0, BLOCK, BLOCK, BLOCK), dtype=torch.float32, device=device)
        self.observed = torch.zeros((0, BLOCK, BLOCK, BLOCK), dtype=torch.bool, device=device)

    @property
    def device(self):
        return self.slot.device

    @property
    def allocated(self) -> int:
        return int(self.sdf.shape[0])

    # -- building -----------------------------------------------------------------------
    @classmethod
    def from_dense(cls, sdf, observed, origin, voxel_size, truncation):
        """The block grid of a dense (nz, ny, nx) SDF and its observed mask (torch or numpy).

        A block is allocated when it holds a vertex that reads differently from a free or an
        unknown block: an observed vertex below +truncation, or observed and unobserved
        vertices together. Vertices beyond the virtual grid (the last blocks' overhang) are
        free padding and never read.
        """
        sdf = torch.as_tensor(np.asarray(sdf, np.float32)) if not torch.is_tensor(sdf) else sdf
        observed = (torch.as_tensor(np.asarray(observed, bool)) if not torch.is_tensor(observed)
                    else observed.bool())
        nz, ny, nx = sdf.shape
        grid = cls(origin, voxel_size, (nx, ny, nz), truncation, device=sdf.device)
        nbx, nby, nbz = grid.block_shape
        t = grid.truncation
        pad = (0, nbx * BLOCK - nx, 0, nby * BLOCK - ny, 0, nbz * BLOCK - nz)
        # Padding reads as an observed free vertex, so it never forces an allocation.
        s = torch.nn.functional.pad(sdf.detach().float(), pad, value=t)
        o = torch.nn.functional.pad(observed.float(), pad, value=1.0).bool()
        # (nbz, nby, nbx, 8, 8, 8) views of the blocks.
        sb = s.reshape(nbz, BLOCK, nby, BLOCK, nbx, BLOCK).permute(0, 2, 4, 1, 3, 5)
        ob = o.reshape(nbz, BLOCK, nby, BLOCK, nbx, BLOCK).permute(0, 2, 4, 1, 3, 5)
        # Unobserved vertices in a real block (not padding) are what make it unknown.
        real = torch.nn.functional.pad(torch.ones((nz, ny, nx), dtype=torch.bool,
                                                  device=sdf.device), pad, value=False)
        rb = real.reshape(nbz, BLOCK, nby, BLOCK, nbx, BLOCK).permute(0, 2, 4, 1, 3, 5)
        any_obs = (ob & rb).flatten(3).any(-1)
        any_unobs = (~ob & rb).flatten(3).any(-1)
        near = (ob & (sb < t)).flatten(3).any(-1)
        alloc = near | (any_obs & any_unobs)
        grid.state[any_obs & ~alloc] = FREE
        grid.state[alloc] = ALLOCATED
        index = alloc.nonzero(as_tuple=True)
        grid.slot[index] = torch.arange(len(index[0]), device=sdf.device)
        grid.sdf = sb[index].contiguous().clone()
        grid.observed = ob[index].contiguous().clone()
        return grid

    def allocate(self, blocks) -> torch.Tensor:
        """Allocates the (n, 3) (bx, by, bz) blocks not allocated yet (their vertices start as
        their state read: +truncation observed if free, -truncation unobserved if unknown);
        returns the slots of all n blocks."""
        blocks = torch.as_tensor(blocks, dtype=torch.int64, device=self.device).reshape(-1, 3)
        bx, by, bz = blocks.unbind(-1)
        new = self.slot[bz, by, bx] < 0
        if new.any():
            fresh = torch.unique(blocks[new], dim=0)
            fx, fy, fz = fresh.unbind(-1)
            free = self.state[fz, fy, fx] == FREE
            n0, n = self.allocated, len(fresh)
            value = torch.where(free, self.truncation, -self.truncation).float()
            self.sdf = torch.cat([self.sdf, value.view(-1, 1, 1, 1).expand(
                n, BLOCK, BLOCK, BLOCK).clone()])
            self.observed = torch.cat([self.observed, free.view(-1, 1, 1, 1).expand(
                n, BLOCK, BLOCK, BLOCK).clone()])
            self.slot[fz, fy, fx] = torch.arange(n0, n0 + n, device=self.device)
            self.state[fz, fy, fx] = ALLOCATED
        return self.slot[bz, by, bx]

    # -- reading ------------------------------------------------------------------------
    def vertex_values(self, ijk, pool=None):
        """SDF values and observed bits of (..., 3) integer vertex indices (i, j, k) inside
        the virtual grid; `pool` replaces `self.sdf` (a differentiable copy, e.g.)."""
        pool = self.sdf if pool is None else pool
        ijk = torch.as_tensor(ijk, dtype=torch.int64, device=self.device)
        i, j, k = ijk.unbind(-1)
        bi, bj, bk = i // BLOCK, j // BLOCK, k // BLOCK
        slot = self.slot[bk, bj, bi]
        state = self.state[bk, bj, bi]
        has = slot >= 0
        s = slot.clamp(min=0)
        li, lj, lk = i % BLOCK, j % BLOCK, k % BLOCK
        if pool.shape[0]:
            stored = pool[s, lk, lj, li]
            stored_obs = self.observed[s, lk, lj, li]
        else:
            stored = torch.zeros(slot.shape, device=self.device)
            stored_obs = torch.zeros(slot.shape, dtype=torch.bool, device=self.device)
        t = self.truncation
        empty = torch.where(state == FREE, t, -t).to(stored.dtype)
        values = torch.where(has, stored, empty)
        observed = torch.where(has, stored_obs, state == FREE)
        return values, observed

    def query(self, points, pool=None):
        """Trilinear SDF at (..., 3) world points -> (...), reading what the dense grid with
        its unobserved vertices made solid reads (`fast_render.solid_unobserved`); points
        outside the grid read +truncation (as `SdfGridField.query_sdf`). Differentiable in
        `pool` (default `self.sdf`)."""
        shape = points.shape[:-1]
        p = (points.reshape(-1, 3).to(self.device) - self.origin) / self.voxel_size
        n = torch.tensor(self.shape, device=self.device)
        inside = ((p >= 0) & (p <= (n - 1))).all(-1)
        p = torch.minimum(p.clamp(min=0), (n - 1).to(p.dtype))
        base = torch.minimum(p.floor().long(), (n - 2).clamp(min=0))
        frac = p - base
        out = torch.zeros(p.shape[0], device=self.device)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    corner = base + torch.tensor([dx, dy, dz], device=self.device)
                    value, observed = self.vertex_values(corner, pool)
                    value = torch.where(observed, value, torch.full_like(value,
                                                                         -self.truncation))
                    w = ((frac[:, 0] if dx else 1 - frac[:, 0]) *
                         (frac[:, 1] if dy else 1 - frac[:, 1]) *
                         (frac[:, 2] if dz else 1 - frac[:, 2]))
                    out = out + w * value
        out = torch.where(inside, out, torch.full_like(out, self.truncation))
        return out.reshape(shape)

    def to_dense(self):
        """(sdf, observed): the (nz, ny, nx) dense SDF (unobserved vertices at the stored value
        of their block, -truncation in unknown blocks) and its observed mask."""
        nx, ny, nz = self.shape
        nbx, nby, nbz = self.block_shape
        t = self.truncation
        fill = torch.where(self.state == FREE, t, -t).float()
        sb = fill.view(nbz, nby, nbx, 1, 1, 1).expand(nbz, nby, nbx, BLOCK, BLOCK,
                                                       BLOCK).clone()
        ob = (self.state == FREE).view(nbz, nby, nbx, 1, 1, 1).expand_as(sb).clone()
        index = (self.slot >= 0).nonzero(as_tuple=True)
        sb[index] = self.sdf[self.slot[index]]
        ob[index] = self.observed[self.slot[index]]
        sdf = sb.permute(0, 3, 1, 4, 2, 5).reshape(nbz * BLOCK, nby * BLOCK, nbx * BLOCK)
        obs = ob.permute(0, 3, 1, 4, 2, 5).reshape(nbz * BLOCK, nby * BLOCK, nbx * BLOCK)
        return sdf[:nz, :ny, :nx].contiguous(), obs[:nz, :ny, :nx].contiguous()

    def stats(self) -> BlockStats:
        states = torch.bincount(self.state.flatten().long(), minlength=3)
        blocks = int(self.state.numel())
        per_block = BLOCK ** 3 * (4 + 1)  # float32 SDF + one byte per observed bit.
        nx, ny, nz = self.shape
        return BlockStats(blocks=blocks, allocated=self.allocated, free=int(states[FREE]),
                          unknown=int(states[UNKNOWN]),
                          bytes=blocks * (8 + 1) + self.allocated * per_block,
                          dense_bytes=nx * ny * nz * (4 + 1))


def _blocks_of(grid, apron=0):
    """(table shape, (n_blocks, (8 + apron)^3) rows) of a 3-D numpy grid cut into 8^3
    blocks, each with the first `apron` layers of its + neighbours. Beyond its last vertex
    the grid is padded with copies of its last layer: the kernel never reads padding (it
    clamps to the grid), and a copy keeps a constant block constant."""
    shape = tuple(-(-n // BLOCK) for n in grid.shape)
    pad = [(0, b * BLOCK + apron - n) for b, n in zip(shape, grid.shape)]
    padded = np.ascontiguousarray(np.pad(grid, pad, mode="edge"))
    side = BLOCK + apron
    s = padded.strides
    view = np.lib.stride_tricks.as_strided(
        padded, shape + (side, side, side), tuple(BLOCK * v for v in s) + s, writeable=False)
    return shape, view.reshape(-1, side ** 3)


def _share_constant_blocks(rows, dtype, side):
    """(table, pool): one pool slot per distinct constant block value (shared by every block
    of that value) and one per other block, in table order; the table is int32."""
    constant = (rows == rows[:, :1]).all(axis=1)
    values, which = np.unique(rows[constant, 0], return_inverse=True)
    table = np.empty(len(rows), np.int32)
    table[constant] = which
    varied = np.flatnonzero(~constant)
    table[varied] = len(values) + np.arange(len(varied))
    pool = np.empty((len(values) + len(varied), side ** 3), dtype)
    pool[:len(values)] = values[:, None]
    pool[len(values):] = rows[varied]
    return table, pool.reshape(-1, side, side, side)


@dataclass
class RenderBlocks:
    """What the C renderer and min-depth query read in place of a dense snapshot
    (`FastRenderConfig.storage = "blocks"`): the snapshot's vertex SDF and its skip grid, each
    as a table of 8^3 blocks into a pool. An SDF pool slot holds 9^3 values, its block's and
    the first vertex layer of its +x, +y and +z neighbours, so a cell's 8 corners are always
    in one slot (one table fetch per sample, then the dense grid's 8 loads; without the
    layer, a cell on a block's far face, 1 in 3, reads up to 8 blocks: measured 1.33x the
    dense time for whole images). Every block whose values are all equal (free space at
    +truncation, solid or unknown space at -truncation, open space far from any surface in
    the skip grid) shares one pool slot with all others of its value, so the pools hold the
    blocks near surfaces only, and reads are exactly the dense grid's (`from_dense`; tested
    bit for bit).
    """

    shape: tuple  # (nz, ny, nx) vertices of the virtual grid.
    sdf_table: np.ndarray  # (ceil(nz/8), ceil(ny/8), ceil(nx/8)) int32 slots.
    sdf_pool: np.ndarray  # (n, 9, 9, 9) float32, (k, j, i) from the block's first vertex.
    skip_table: np.ndarray  # the same over the (nz-1, ny-1, nx-1) cells.
    skip_pool: np.ndarray  # (m, 8, 8, 8) uint8.

    @classmethod
    def from_dense(cls, sdf, skip) -> "RenderBlocks":
        """The blocks of a (nz, ny, nx) float32 snapshot SDF and its (nz-1, ny-1, nx-1) uint8
        skip grid (`fast_render.build_skip_grid`)."""
        sdf = np.asarray(sdf, np.float32)
        skip = np.asarray(skip, np.uint8)
        if sdf.ndim != 3 or skip.shape != tuple(n - 1 for n in sdf.shape):
            raise ValueError(f"RenderBlocks: skip {skip.shape} must have one cell per cell of "
                             f"sdf {sdf.shape}")
        vshape, vrows = _blocks_of(sdf, apron=1)
        cshape, crows = _blocks_of(skip)
        sdf_table, sdf_pool = _share_constant_blocks(vrows, np.float32, BLOCK + 1)
        skip_table, skip_pool = _share_constant_blocks(crows, np.uint8, BLOCK)
        return cls(tuple(sdf.shape), sdf_table.reshape(vshape), sdf_pool,
                   skip_table.reshape(cshape), skip_pool)

    def sdf_at(self, points, outside) -> np.ndarray:
        """Trilinear SDF at (n, 3) grid coordinates (x, y, z in voxels from vertex (0, 0, 0))
        as the kernel reads it; `outside` beyond the grid."""
        p = np.atleast_2d(np.asarray(points, np.float64))
        nz, ny, nx = self.shape
        hi = np.array([nx - 1, ny - 1, nz - 1], np.float64)
        inside = np.all((p >= 0) & (p <= hi), axis=1)
        p = np.clip(p, 0, hi)
        base = np.minimum(np.floor(p).astype(np.int64), (hi - 1).astype(np.int64))
        f = p - base
        i, j, k = base.T
        slot = self.sdf_table[k >> 3, j >> 3, i >> 3]
        li, lj, lk = i & 7, j & 7, k & 7
        out = np.zeros(len(p))
        for a in range(8):
            dx, dy, dz = a & 1, a >> 1 & 1, a >> 2
            v = self.sdf_pool[slot, lk + dz, lj + dy, li + dx].astype(np.float64)
            out += v * np.where(dx, f[:, 0], 1 - f[:, 0]) * np.where(dy, f[:, 1], 1 - f[:, 1]) \
                * np.where(dz, f[:, 2], 1 - f[:, 2])
        return np.where(inside, out, outside)

    @property
    def kernel_blocks(self) -> tuple:
        """The `blocks` argument of the C kernel's render calls."""
        return (self.shape, self.sdf_table, self.sdf_pool, self.skip_table, self.skip_pool)

    @property
    def nbytes(self) -> int:
        return int(self.sdf_table.nbytes + self.sdf_pool.nbytes + self.skip_table.nbytes
                   + self.skip_pool.nbytes)

    @property
    def dense_nbytes(self) -> int:
        """What the dense snapshot takes: float32 SDF plus the uint8 skip grid."""
        nz, ny, nx = self.shape
        return int(4 * nz * ny * nx + (nz - 1) * (ny - 1) * (nx - 1))
