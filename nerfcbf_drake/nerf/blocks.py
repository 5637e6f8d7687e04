"""Sparse voxel blocks: a vertex grid stored as 8x8x8-vertex blocks, allocated only where the
map holds a surface.

The dense map (`field.SdfGridField`) keeps a float for every vertex of the explored box, so its
memory grows with the box's volume: mostly air, sky and the inside of walls in a large scene.
`BlockGrid` keeps the same virtual vertex grid (same origin, spacing and (i, j, k) indexing)
as a table of blocks, each in one of three states:

* **allocated**: its 512 vertices' SDF values and observed bits live in a pool slot;
* **free**: observed, and no surface within the truncation band anywhere in it: every vertex
  reads +truncation, observed (what fusion writes in empty space);
* **unknown**: never observed: every vertex reads -truncation, unobserved (the solid stand-in
  the dense renderer gives unobserved vertices, `depth_renderer.solid_unobserved`).

So memory grows with the observed surface (allocated blocks) plus one byte and one int per
block of the box for the table. Lookups (`vertex_values`, `query`) read exactly what the dense
grid with unobserved vertices made solid reads: `from_dense` then `to_dense` gives back every
observed vertex and the observed mask bit for bit, and the solid stand-in everywhere else
(tested), and `query` is differentiable in the pool, so a trainer can optimise the pool as it
does the dense grid.

Where it is used (docs/nerf_map.md, "Sparse voxel blocks"): a block build
(`build.BuildConfig.storage = "blocks"`) fuses its scan into a BlockGrid
(`nerf.block_fusion`), trains its pool (`nerf.block_field.BlockSdfField`) and renders it
through `RenderBlocks.from_grid`; `RenderBlocks.from_dense` gives the C renderer blocks of a
dense map's snapshot (`FastRenderConfig.storage = "blocks"`). A dense map's window keeps what
leaves it in `nerf.window.BlockArchive` (an unbounded lattice without a query).
"""

from dataclasses import dataclass, field
from typing import Iterator, Optional, Sequence

import numpy as np
import numpy.typing as npt
import torch
from scipy.ndimage import maximum_filter

BLOCK = 8  # vertices per block edge.
# Cells of the scratch array the skip grid of a whole box is computed in at once (1 byte
# each, plus the kernel's output); a larger box is done in tiles with halos.
SKIP_SCRATCH_CELLS = 1 << 25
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

    def __init__(
        self,
        origin: npt.ArrayLike | torch.Tensor,
        voxel_size: float,
        shape: Sequence[int],
        truncation: float,
        device: str | torch.device = "cpu",
    ):
        self.origin = torch.as_tensor(np.asarray(origin, np.float32), device=device)
        self.voxel_size = float(voxel_size)
        self.shape = tuple(int(n) for n in shape)
        self.truncation = float(truncation)
        nbx, nby, nbz = (-(-n // BLOCK) for n in self.shape)
        self.block_shape: tuple[int, ...] = (nbx, nby, nbz)
        # Table and states in (z, y, x) order, like the dense grid's (nz, ny, nx).
        self.slot = torch.full((nbz, nby, nbx), -1, dtype=torch.int64, device=device)
        self.state = torch.zeros((nbz, nby, nbx), dtype=torch.uint8, device=device)
        self.sdf = torch.zeros((0, BLOCK, BLOCK, BLOCK), dtype=torch.float32, device=device)
        self.observed = torch.zeros((0, BLOCK, BLOCK, BLOCK), dtype=torch.bool, device=device)
        # Fusion's running weights (`nerf.block_fusion`): per vertex of an allocated block,
        # and one per free block (the least of its vertices' when it was found free). None
        # once dropped (`drop_weights`: a trained or loaded map): 1 per observed vertex then,
        # made again when fusion next needs them.
        self.weight: Optional[torch.Tensor] = torch.zeros(
            (0, BLOCK, BLOCK, BLOCK), dtype=torch.float32, device=device
        )
        self.block_weight = torch.zeros((nbz, nby, nbx), dtype=torch.float32, device=device)
        self._pools: Optional[tuple[torch.Tensor, ...]] = None

    @property
    def device(self) -> torch.device:
        return self.slot.device

    @property
    def allocated(self) -> int:
        return int(self.sdf.shape[0])

    # -- building -----------------------------------------------------------------------
    @classmethod
    def from_dense(
        cls,
        sdf: npt.ArrayLike | torch.Tensor,
        observed: npt.ArrayLike | torch.Tensor,
        origin: npt.ArrayLike | torch.Tensor,
        voxel_size: float,
        truncation: float,
        weights: Optional[npt.ArrayLike | torch.Tensor] = None,
    ) -> "BlockGrid":
        """The block grid of a dense (nz, ny, nx) SDF and its observed mask (torch or numpy),
        with fusion's (nz, ny, nx) `weights` if given (else 1 per observed vertex).

        A block is allocated when it holds a vertex that reads differently from a free or an
        unknown block: an observed vertex below +truncation, or observed and unobserved
        vertices together. Vertices beyond the virtual grid (the last blocks' overhang) are
        free padding and never read.
        """
        sdf = torch.as_tensor(np.asarray(sdf, np.float32)) if not torch.is_tensor(sdf) else sdf
        observed = (
            torch.as_tensor(np.asarray(observed, bool))
            if not torch.is_tensor(observed)
            else observed.bool()
        )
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
        real = torch.nn.functional.pad(
            torch.ones((nz, ny, nx), dtype=torch.bool, device=sdf.device), pad, value=False
        )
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
        if weights is None:
            w = o.float() * real.float()
        else:
            w = (
                torch.as_tensor(np.asarray(weights, np.float32))
                if not torch.is_tensor(weights)
                else weights.detach().float()
            )
            w = torch.nn.functional.pad(w.to(sdf.device), pad, value=0.0)
        wb = w.reshape(nbz, BLOCK, nby, BLOCK, nbx, BLOCK).permute(0, 2, 4, 1, 3, 5)
        grid.weight = wb[index].contiguous().clone()
        least = torch.where(rb, wb, torch.full_like(wb, float("inf"))).flatten(3).amin(-1)
        grid.block_weight = torch.where(grid.state == FREE, least, torch.zeros_like(least))
        return grid

    def allocate(self, blocks: npt.ArrayLike | torch.Tensor) -> torch.Tensor:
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
            self.ensure_weights()
            self._reserve(n0 + n)
            assert self._pools is not None  # `_reserve` made them.
            self.sdf = self._pools[0][: n0 + n]
            self.observed = self._pools[1][: n0 + n]
            self.weight = self._pools[2][: n0 + n]
            self.sdf[n0:] = torch.where(free, self.truncation, -self.truncation).view(-1, 1, 1, 1)
            self.observed[n0:] = free.view(-1, 1, 1, 1)
            self.weight[n0:] = torch.where(free, self.block_weight[fz, fy, fx], 0.0).view(
                -1, 1, 1, 1
            )
            self.slot[fz, fy, fx] = torch.arange(n0, n0 + n, device=self.device)
            self.state[fz, fy, fx] = ALLOCATED
        return self.slot[bz, by, bx]

    def drop_weights(self) -> None:
        """Frees the per-vertex fusion weights (4 bytes a vertex of the allocated blocks):
        a map that is only trained, rendered and tracked on does not read them."""
        self.weight = None
        self._pools = None

    def ensure_weights(self, prior: float = 1.0) -> torch.Tensor:
        """The per-vertex weights, made from the observed bits (`prior` per observed vertex)
        if they were dropped."""
        if self.weight is None:
            self.weight = self.observed.float() * float(prior)
            self._pools = None
        return self.weight

    def snapshot(self) -> "BlockGrid":
        """A frozen copy of the tables and the pool (SDF, observed bits; no weights): what a
        reader (the renderer, tracking) holds while training and fusion change this grid."""
        out = BlockGrid.__new__(BlockGrid)
        out.origin = self.origin.clone()
        out.voxel_size, out.shape, out.truncation = self.voxel_size, self.shape, self.truncation
        out.block_shape = self.block_shape
        out.slot, out.state = self.slot.clone(), self.state.clone()
        out.block_weight = self.block_weight.clone()
        out.sdf, out.observed = self.sdf.detach().clone(), self.observed.clone()
        out.weight, out._pools = None, None
        return out

    def extend(self, low: npt.ArrayLike, high: npt.ArrayLike) -> None:
        """Grows the box by whole blocks: `low` (bx, by, bz) blocks before its first, `high`
        after its last (non-negative ints). The new blocks are unknown; allocated blocks keep
        their slots (the pool is untouched) and the origin moves back by 8 `low` voxels. A
        grown axis's new vertex count is a whole number of blocks, so the old last blocks'
        overhang (vertices past the old grid, never fused or read) becomes real: it is made
        unobserved (-truncation, weight 0), allocating a free last block whose real part is
        observed (it holds observed and unobserved vertices now)."""
        low = np.asarray(low, np.int64).reshape(3)
        high = np.asarray(high, np.int64).reshape(3)
        if (low < 0).any() or (high < 0).any():
            raise ValueError(f"BlockGrid.extend: block counts must be >= 0, got {low}, {high}")
        if not (low.any() or high.any()):
            return
        self._unhide_overhang(high > 0)
        nb = np.array(self.block_shape)  # (x, y, z)
        new_nb = nb + low + high
        shape = [n + BLOCK * int(lo) for n, lo in zip(self.shape, low)]
        shape = [BLOCK * int(b) if h else n for n, b, h in zip(shape, new_nb, high)]
        dev = self.device
        zyx = tuple(int(v) for v in new_nb[::-1])
        at = tuple(slice(int(a), int(a + b)) for a, b in zip(low[::-1], nb[::-1]))
        for name, fill in (("slot", -1), ("state", 0), ("block_weight", 0)):
            old = getattr(self, name)
            grown = torch.full(zyx, fill, dtype=old.dtype, device=dev)
            grown[at] = old
            setattr(self, name, grown)
        self.origin = self.origin - torch.as_tensor(
            low * BLOCK * self.voxel_size, dtype=self.origin.dtype, device=dev
        )
        self.shape = tuple(int(n) for n in shape)
        self.block_shape = tuple(int(b) for b in new_nb)

    def _unhide_overhang(self, axes):
        """Makes the last blocks' overhang along `axes` ((3,) bools, x y z) unobserved (see
        `extend`)."""
        nb = self.block_shape
        for axis in range(3):
            n = self.shape[axis]
            keep = n - BLOCK * (nb[axis] - 1)  # real vertices in the last block layer.
            if not axes[axis] or keep == BLOCK:
                continue
            dim = 2 - axis  # tables are (z, y, x)
            index = [slice(None)] * 3
            index[dim] = nb[axis] - 1
            layer = tuple(index)
            free = (self.state[layer] == FREE).nonzero()  # (m, 2) in the layer's other dims.
            if len(free):
                blocks = torch.zeros((len(free), 3), dtype=torch.int64, device=self.device)
                others = [d for d in range(3) if d != dim]
                blocks[:, axis] = nb[axis] - 1
                for col, d in zip(free.unbind(-1), others):
                    blocks[:, 2 - d] = col
                self.allocate(blocks)
            slots = self.slot[layer]
            slots = slots[slots >= 0]
            if not len(slots):
                continue
            # Pool blocks are (k, j, i): the axis's local index is dim 1 + dim.
            local = [slice(None)] * 4
            local[0] = slots
            local[1 + dim] = slice(keep, None)
            local = tuple(local)
            self.sdf.data[local] = -self.truncation
            self.observed[local] = False
            if self.weight is not None:
                self.weight[local] = 0.0

    def _reserve(self, n):
        """Pools with room for n blocks: the pool attributes are views of buffers grown by
        half again when full, so allocating block by block costs amortised O(1) copies."""
        pools = getattr(self, "_pools", None)
        if (
            pools is not None
            and pools[0].shape[0] >= n
            and all(
                b.data_ptr() == p.data_ptr()
                for b, p in zip(pools, (self.sdf, self.observed, self.weight))
            )
        ):
            return
        capacity = max(n, int(1.5 * self.allocated), 64)
        current = (self.sdf, self.observed, self.weight)
        self._pools = tuple(
            torch.empty((capacity,) + tuple(p.shape[1:]), dtype=p.dtype, device=self.device)
            for p in current
        )
        for buffer, p in zip(self._pools, current):
            buffer[: p.shape[0]] = p

    # -- reading ------------------------------------------------------------------------
    def vertex_values(
        self, ijk: npt.ArrayLike | torch.Tensor, pool: Optional[torch.Tensor] = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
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

    def query(self, points: torch.Tensor, pool: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Trilinear SDF at (..., 3) world points -> (...), reading what the dense grid with
        its unobserved vertices made solid reads (`depth_renderer.solid_unobserved`); points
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
                    value = torch.where(observed, value, torch.full_like(value, -self.truncation))
                    w = (
                        (frac[:, 0] if dx else 1 - frac[:, 0])
                        * (frac[:, 1] if dy else 1 - frac[:, 1])
                        * (frac[:, 2] if dz else 1 - frac[:, 2])
                    )
                    out = out + w * value
        out = torch.where(inside, out, torch.full_like(out, self.truncation))
        return out.reshape(shape)

    def to_dense(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(sdf, observed): the (nz, ny, nx) dense SDF (unobserved vertices at the stored value
        of their block, -truncation in unknown blocks) and its observed mask."""
        nx, ny, nz = self.shape
        nbx, nby, nbz = self.block_shape
        t = self.truncation
        fill = torch.where(self.state == FREE, t, -t).float()
        sb = fill.view(nbz, nby, nbx, 1, 1, 1).expand(nbz, nby, nbx, BLOCK, BLOCK, BLOCK).clone()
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
        per_block = BLOCK**3 * (4 + 1)  # float32 SDF + one byte per observed bit.
        nx, ny, nz = self.shape
        return BlockStats(
            blocks=blocks,
            allocated=self.allocated,
            free=int(states[FREE]),
            unknown=int(states[UNKNOWN]),
            bytes=blocks * (8 + 1) + self.allocated * per_block,
            dense_bytes=nx * ny * nz * (4 + 1),
        )


def _skip_region(block_active, own_index, own_active, cells, cap, lo, hi):
    """(hi - lo) blocks of (.., 8, 8, 8) uint8 skip values of the cell blocks lo .. hi - 1
    ((bz, by, bx)): the dense skip grid's there (`depth_renderer.build_skip_grid`: L-inf distance
    in cells to the nearest active cell, capped at `cap`), computed over the region plus a
    halo of `cap` cells (all that a capped distance depends on), so no dense grid of the
    whole box is built.

    block_active: (nbz, nby, nbx) activity of the blocks whose cells share one state;
    own_index (nbz, nby, nbx): the row of `own_active` ((K, 8, 8, 8), cell by cell) of the
    others, -1 for the former; cells: the grid's cell counts (cells past them, in the last
    blocks, do not exist and are never active)."""
    from nerfcbf_drake.nerf import kernel

    full = np.array(own_index.shape)
    halo = -(-cap // BLOCK)
    lo, hi = np.asarray(lo), np.asarray(hi)
    a, b = lo - halo, hi + halo
    a0, a1 = np.maximum(a, 0), np.minimum(b, full)
    n = b - a
    act = np.zeros((*n, BLOCK, BLOCK, BLOCK), bool)  # (bz, by, bx, 8, 8, 8)
    sub = tuple(slice(int(p), int(q)) for p, q in zip(a0, a1))
    dst = tuple(slice(int(p - o), int(q - o)) for p, q, o in zip(a0, a1, a))
    act[dst] = block_active[sub][..., None, None, None]
    idx = own_index[sub]
    have = idx >= 0
    region = act[dst]
    region[have] = own_active[idx[have]]
    act[dst] = region
    cells_grid = act.transpose(0, 3, 1, 4, 2, 5).reshape(n * BLOCK)
    # Cells past the grid's last one do not exist (those before its first were never filled).
    for axis in range(3):
        index = [slice(None)] * 3
        index[axis] = slice(max(int(cells[axis] - a[axis] * BLOCK), 0), None)
        cells_grid[tuple(index)] = False
    dist = kernel.chessboard_distance(cells_grid, cap)
    inner = dist.reshape(n[0], BLOCK, n[1], BLOCK, n[2], BLOCK).transpose(0, 2, 4, 1, 3, 5)
    e = hi - lo
    return inner[halo : halo + e[0], halo : halo + e[1], halo : halo + e[2]]


class _SkipTable:
    """The skip grid's block table and pool as they are built region by region: a block whose
    cells all hold one value takes that value's shared slot, any other a slot of its own,
    appended. Started from an earlier table and pool (`RenderBlocks.from_grid`'s update),
    the slots of the blocks rewritten stay in the pool, unreferenced."""

    def __init__(self, shape, previous=None):
        if previous is None:
            self.table = np.zeros(shape, np.int32)
            self.chunks, self.rows = [], 0
            self.constant = -np.ones(256, np.int64)  # value -> slot
        else:
            self.table = previous.skip_table.copy()
            self.chunks, self.rows = [previous.skip_pool], len(previous.skip_pool)
            self.constant = previous._skip_constant.copy()

    def put(self, lo, rows):
        """Writes the (ez, ey, ex, 8, 8, 8) rows of the blocks from `lo` ((bz, by, bx))."""
        e = rows.shape[:3]
        flat = rows.reshape(-1, BLOCK**3)
        same = (flat == flat[:, :1]).all(1)
        slots = np.empty(len(flat), np.int64)
        values = flat[same, 0]
        for v in np.unique(values):
            if self.constant[v] < 0:
                self.constant[v] = self.rows
                self.chunks.append(np.full((1, BLOCK, BLOCK, BLOCK), v, np.uint8))
                self.rows += 1
        slots[same] = self.constant[values]
        varied = np.flatnonzero(~same)
        slots[varied] = self.rows + np.arange(len(varied))
        if len(varied):
            self.chunks.append(flat[varied].reshape(-1, BLOCK, BLOCK, BLOCK).copy())
            self.rows += len(varied)
        self.table[tuple(slice(int(s), int(s) + int(n)) for s, n in zip(lo, e))] = slots.reshape(e)

    def pool(self):
        return np.concatenate(self.chunks) if len(self.chunks) != 1 else self.chunks[0]

    def compact(self):
        """Drops the pool slots no table entry reads once they outnumber the live ones."""
        live = np.unique(self.table)
        if self.rows - len(live) <= max(len(live), 64):
            return
        pool = self.pool()[live]
        self.table = np.searchsorted(live, self.table).astype(np.int32)
        self.chunks, self.rows = [pool], len(pool)
        remap = -np.ones(256, np.int64)
        shared = self.constant >= 0
        where = np.searchsorted(live, self.constant[shared])
        ok = (where < len(live)) & (live[np.minimum(where, len(live) - 1)] == self.constant[shared])
        remap[np.flatnonzero(shared)[ok]] = where[ok]
        self.constant = remap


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
        padded, shape + (side, side, side), tuple(BLOCK * v for v in s) + s, writeable=False
    )
    return shape, view.reshape(-1, side**3)


def _share_constant_blocks(rows, dtype, side):
    """(table, pool): one pool slot per distinct constant block value (shared by every block
    of that value) and one per other block, in table order; the table is int32."""
    constant = (rows == rows[:, :1]).all(axis=1)
    values, which = np.unique(rows[constant, 0], return_inverse=True)
    table = np.empty(len(rows), np.int32)
    table[constant] = which
    varied = np.flatnonzero(~constant)
    table[varied] = len(values) + np.arange(len(varied))
    pool = np.empty((len(values) + len(varied), side**3), dtype)
    pool[: len(values)] = values[:, None]
    pool[len(values) :] = rows[varied]
    return table, pool.reshape(-1, side, side, side)


def _tiles(
    lo: npt.ArrayLike, hi: npt.ArrayLike, tile: int
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(lo, hi) block ranges of `tile`-block tiles covering lo .. hi - 1."""
    lo, hi = np.asarray(lo, np.int64), np.asarray(hi, np.int64)
    for z in range(int(lo[0]), int(hi[0]), tile):
        for y in range(int(lo[1]), int(hi[1]), tile):
            for x in range(int(lo[2]), int(hi[2]), tile):
                a = np.array([z, y, x])
                yield a, np.minimum(a + tile, hi)


def _skip_tile(extent, halo) -> int:
    """Tile edge (blocks) to compute the skip grid of `extent` blocks in: all at once when
    that fits `SKIP_SCRATCH_CELLS` (no halos between tiles to pay for), else 16."""
    extent = np.asarray(extent, np.int64)
    whole = int(np.prod(extent + 2 * halo)) * BLOCK**3
    return int(extent.max()) if whole <= SKIP_SCRATCH_CELLS else 16


def _dilate(mask, r):
    """(nz, ny, nx) bool `mask` grown by r cells along each axis (an L-inf ball)."""
    return maximum_filter(mask, size=2 * r + 1, mode="constant", cval=False)


def _affected_blocks(previous, grid, closed, band, cap, slot, state):
    """(nbz, nby, nbx) bool: the blocks whose render slot can differ from `previous`'s
    ((RenderBlocks, BlockGrid) of an earlier snapshot): those whose state, slot or stored
    values (SDF, observed bits) changed, and the -x, -y, -z neighbours whose 9^3 slots reach
    their first layer. None where nothing can be reused: another grid shape or origin, slots
    that moved, other settings."""
    blocks, old = previous
    if (
        getattr(blocks, "_settings", None) != (closed.tobytes(), float(band), int(cap))
        or old.shape != grid.shape
        or not torch.equal(old.origin.cpu(), grid.origin.cpu())
    ):
        return None
    old_slot = old.slot.cpu().numpy()
    both = (old_slot >= 0) & (slot >= 0)
    if (old_slot[both] != slot[both]).any() or (old_slot[slot < 0] >= 0).any():
        return None
    changed = (old.state.cpu().numpy() != state) | ((old_slot >= 0) != (slot >= 0))
    n = old.allocated
    if n:
        new_sdf, new_obs = grid.sdf.detach().cpu().numpy()[:n], grid.observed.cpu().numpy()[:n]
        differs = (new_sdf != old.sdf.detach().cpu().numpy()).reshape(n, -1).any(1) | (
            new_obs != old.observed.cpu().numpy()
        ).reshape(n, -1).any(1)
        changed[both] |= differs[slot[both]]
    affected = changed.copy()
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                if dz or dy or dx:
                    nz_, ny_, nx_ = changed.shape
                    affected[: nz_ - dz, : ny_ - dy, : nx_ - dx] |= changed[dz:, dy:, dx:]
    return affected


def _block_constants(
    grid: BlockGrid, slot: np.ndarray, state: np.ndarray, solid: np.ndarray, closed: np.ndarray
) -> np.ndarray:
    """(nbz, nby, nbx) float32: the constant value of each block as the renderer reads it
    (`solid`: the pool with unobserved vertices at -truncation), NaN where it is not constant;
    blocks holding a vertex of a closed face's outer layer read -truncation there."""
    nx, ny, nz = grid.shape
    t = grid.truncation
    nbx, nby, nbz = grid.block_shape
    const = np.where(state == FREE, np.float32(t), np.float32(-t)).astype(np.float32)
    have = slot >= 0
    if have.any():
        flat = solid.reshape(len(solid), -1)
        same = (flat == flat[:, :1]).all(1)
        const[have] = np.where(same[slot[have]], flat[slot[have], 0], np.nan)
    on_face = np.zeros(const.shape, bool)
    for axis, (n, _nb) in enumerate(((nx, nbx), (ny, nby), (nz, nbz))):
        dim = 2 - axis  # (z, y, x) tables
        for side, b in ((0, 0), (1, (n - 1) // BLOCK)):
            if closed[axis][side]:
                index: list[slice | int] = [slice(None)] * 3
                index[dim] = b
                on_face[tuple(index)] = True
    const[on_face & ~(const == -t)] = np.nan
    return const


def _uniform_blocks(const: np.ndarray) -> np.ndarray:
    """(nbz, nby, nbx) bool: the blocks whose 9^3 render slot holds one value: constant, and so
    are their +x, +y, +z neighbours, whose first layer the slot reaches (past the grid's end:
    its own last layer, the edge copy the kernel never reads)."""

    def shifted(a: np.ndarray, dz: int, dy: int, dx: int) -> np.ndarray:
        pad = np.pad(a, ((0, dz), (0, dy), (0, dx)), mode="edge")
        return pad[dz:, dy:, dx:]

    uniform = ~np.isnan(const)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                if dz or dy or dx:
                    other = shifted(const, dz, dy, dx)
                    uniform &= other == const
    return uniform


def _sdf_table(
    const: np.ndarray, uniform: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(values, table, own, pool) of the SDF: the distinct constants of the uniform blocks,
    each one shared pool slot, then one slot per other block ((K, 3) `own` (bz, by, bx), in
    table order); the pool's own slots are left to fill."""
    values = np.unique(const[uniform])
    table = np.empty(const.shape, np.int32)
    table[uniform] = np.searchsorted(values, const[uniform])
    own = np.argwhere(~uniform)  # (K, 3) (bz, by, bx)
    table[~uniform] = len(values) + np.arange(len(own))
    pool = np.empty((len(values) + len(own), BLOCK + 1, BLOCK + 1, BLOCK + 1), np.float32)
    pool[: len(values)] = values[:, None, None, None]
    return values, table, own, pool


def _reuse_slots(
    before: "RenderBlocks",
    affected: np.ndarray,
    own: np.ndarray,
    shared: int,
    sdf_pool: np.ndarray,
    own_active: np.ndarray,
) -> Optional[np.ndarray]:
    """Copies the SDF slots and cell activities of the `own` blocks that `affected` leaves
    alone from `before` (slots past the `shared` constants of the new pool); returns the
    rows of `own` still to build, or None where an unaffected block shared a constant slot
    before (nothing can be reused)."""
    keep = ~affected[tuple(own.T)]
    old_slot = before.sdf_table[tuple(own[keep].T)].astype(np.int64)
    assert before._sdf_values is not None and before._own_active is not None
    first = len(before._sdf_values)
    if (old_slot < first).any():
        return None
    sdf_pool[shared + np.flatnonzero(keep)] = before.sdf_pool[old_slot]
    own_active[keep] = before._own_active[old_slot - first]
    return np.flatnonzero(~keep)


def _skip_blocks(
    block_active: np.ndarray,
    own: np.ndarray,
    own_active: np.ndarray,
    cells: tuple[int, int, int],
    cap: int,
    affected: Optional[np.ndarray],
    previous: Optional[tuple["RenderBlocks", BlockGrid]],
) -> "_SkipTable":
    """The skip grid's blocks over the (nz-1, ny-1, nx-1) `cells`: in full, or with `affected`
    (blocks changed since `previous`) only the cells within the cap of them, the rest kept
    from the previous table. Regions no active cell reaches within the cap read `cap`."""
    cell_blocks = np.array([-(-c // BLOCK) for c in cells])
    kz, ky, kx = (int(b) for b in cell_blocks)
    halo = -(-cap // BLOCK)
    own_index = -np.ones(block_active.shape, np.int64)
    own_index[tuple(own.T)] = np.arange(len(own))
    # Blocks within the cap of an active cell: elsewhere every cell reads `cap`.
    any_active = block_active.copy()
    any_active[tuple(own.T)] = own_active.reshape(len(own), -1).any(1)
    reach = _dilate(any_active[:kz, :ky, :kx], halo)

    def put(skip: _SkipTable, lo_: np.ndarray, hi_: np.ndarray) -> None:
        box = tuple(slice(int(p), int(q)) for p, q in zip(lo_, hi_))
        if reach[box].any():
            skip.put(lo_, _skip_region(block_active, own_index, own_active, cells, cap, lo_, hi_))
        else:
            skip.put(lo_, np.full(tuple(hi_ - lo_) + (BLOCK,) * 3, cap, np.uint8))

    if affected is None:
        skip = _SkipTable(tuple(cell_blocks))
        for lo_, hi_ in _tiles(np.zeros(3, np.int64), cell_blocks, _skip_tile(cell_blocks, halo)):
            put(skip, lo_, hi_)
        return skip
    assert previous is not None
    # Cells whose capped distance can change: within the cap of an affected block.
    skip = _SkipTable(tuple(cell_blocks), previous[0])
    near = _dilate(affected[:kz, :ky, :kx], halo)
    hit = np.argwhere(near)
    if len(hit):
        lo, hi = hit.min(0), hit.max(0) + 1
        # Tiles of 8 blocks: the affected blocks of a few keyframes lie scattered over their
        # views, and one region around all of them is mostly unchanged.
        for lo_, hi_ in _tiles(lo, hi, BLOCK):
            if near[tuple(slice(int(p), int(q)) for p, q in zip(lo_, hi_))].any():
                put(skip, lo_, hi_)
    skip.compact()
    return skip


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
    # What an update from these blocks reuses (`from_grid` sets them; None from `from_dense`):
    # the shared SDF constants, the cell activities of the other blocks, the skip pool's
    # shared slots (value -> slot) and the settings they were built with.
    _sdf_values: Optional[np.ndarray] = field(default=None, init=False, repr=False, compare=False)
    _own_active: Optional[np.ndarray] = field(default=None, init=False, repr=False, compare=False)
    _skip_constant: Optional[np.ndarray] = field(
        default=None, init=False, repr=False, compare=False
    )
    _settings: Optional[tuple] = field(default=None, init=False, repr=False, compare=False)
    updated: bool = field(default=False, init=False, compare=False)  # `from_grid`'s update.

    @classmethod
    def from_dense(cls, sdf: npt.ArrayLike, skip: npt.ArrayLike) -> "RenderBlocks":
        """The blocks of a (nz, ny, nx) float32 snapshot SDF and its (nz-1, ny-1, nx-1) uint8
        skip grid (`depth_renderer.build_skip_grid`)."""
        sdf = np.asarray(sdf, np.float32)
        skip = np.asarray(skip, np.uint8)
        if sdf.ndim != 3 or skip.shape != tuple(n - 1 for n in sdf.shape):
            raise ValueError(
                f"RenderBlocks: skip {skip.shape} must have one cell per cell of sdf {sdf.shape}"
            )
        vshape, vrows = _blocks_of(sdf, apron=1)
        cshape, crows = _blocks_of(skip)
        sdf_table, sdf_pool = _share_constant_blocks(vrows, np.float32, BLOCK + 1)
        skip_table, skip_pool = _share_constant_blocks(crows, np.uint8, BLOCK)
        return cls(
            tuple(sdf.shape),
            sdf_table.reshape(vshape),
            sdf_pool,
            skip_table.reshape(cshape),
            skip_pool,
        )

    @classmethod
    def from_grid(
        cls,
        grid: "BlockGrid",
        band: float,
        cap: int,
        closed_faces: Optional[npt.ArrayLike] = None,
        previous: Optional[tuple["RenderBlocks", "BlockGrid"]] = None,
    ) -> "RenderBlocks":
        """The render blocks of a `BlockGrid`, without a dense copy of it: what the renderer
        reads of the dense grid it stands for (unobserved vertices solid, the outermost
        vertex layer of each closed face solid, `depth_renderer.solid_unobserved` and
        `close_faces`) and its skip grid (`depth_renderer.build_skip_grid`, computed region by
        region over a halo of its cap: `_skip_region`), so renders are the dense snapshot's
        bit for bit (`tests/test_block_field.py`). Memory: the pools, one scratch region,
        and per block of the box a table entry and a flag.

        previous: (RenderBlocks, BlockGrid) of an earlier snapshot of the same grid (online
        mapping's last commit): only the blocks whose values or state changed since, and
        the neighbours whose slots reach them, are rebuilt, and the skip grid only within
        its cap of them; the rest is copied. The SDF table and pool come out equal to a full
        rebuild's, the skip grid reads the same (its pool keeps the slots it replaced until
        they outnumber the live ones; tested). A grid that grew, or other settings, rebuild
        in full.
        """
        nx, ny, nz = grid.shape
        closed = np.zeros((3, 2), bool) if closed_faces is None else np.asarray(closed_faces, bool)
        slot = grid.slot.cpu().numpy()
        state = grid.state.cpu().numpy()
        pool = grid.sdf.detach().cpu().numpy()
        observed = grid.observed.cpu().numpy()
        solid = np.where(observed, pool, np.float32(-grid.truncation)).astype(np.float32)
        const = _block_constants(grid, slot, state, solid, closed)
        uniform = _uniform_blocks(const)
        values, table, own, sdf_pool = _sdf_table(const, uniform)
        # Cell activity per block (cell blocks over the (nz-1, ny-1, nx-1) cells lie on the
        # vertex blocks): constant in uniform blocks, per cell in the others.
        block_active = np.zeros(const.shape, bool)
        block_active[uniform] = values[table[uniform]] <= band
        own_active = np.zeros((len(own), BLOCK, BLOCK, BLOCK), bool)
        affected = None
        if previous is not None:
            affected = _affected_blocks(previous, grid, closed, band, cap, slot, state)
        todo = np.arange(len(own))
        if affected is not None:
            assert previous is not None
            rest = _reuse_slots(previous[0], affected, own, len(values), sdf_pool, own_active)
            if rest is None:
                affected = None  # Unchanged but shared before: cannot be (rebuild in full).
            else:
                todo = rest
        if len(todo):
            from nerfcbf_drake.nerf import kernel

            rows, active = kernel.block_slots(
                slot, state, solid, own[todo], (nx, ny, nz), grid.truncation, band, closed, FREE
            )
            sdf_pool[len(values) + todo] = rows
            own_active[todo] = active
        skip = _skip_blocks(
            block_active, own, own_active, (nz - 1, ny - 1, nx - 1), cap, affected, previous
        )
        out = cls((nz, ny, nx), table, sdf_pool, skip.table, skip.pool())
        out._sdf_values, out._own_active, out._skip_constant = values, own_active, skip.constant
        out._settings = (closed.tobytes(), float(band), int(cap))
        out.updated = affected is not None  # Rebuilt from `previous` (else in full).
        return out

    def sdf_at(self, points: npt.ArrayLike, outside: float) -> np.ndarray:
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
            out += (
                v
                * np.where(dx, f[:, 0], 1 - f[:, 0])
                * np.where(dy, f[:, 1], 1 - f[:, 1])
                * np.where(dz, f[:, 2], 1 - f[:, 2])
            )
        return np.where(inside, out, outside)

    @property
    def kernel_blocks(self) -> tuple:
        """The `blocks` argument of the C kernel's render calls."""
        return (self.shape, self.sdf_table, self.sdf_pool, self.skip_table, self.skip_pool)

    @property
    def nbytes(self) -> int:
        return int(
            self.sdf_table.nbytes
            + self.sdf_pool.nbytes
            + self.skip_table.nbytes
            + self.skip_pool.nbytes
        )

    @property
    def dense_nbytes(self) -> int:
        """What the dense snapshot takes: float32 SDF plus the uint8 skip grid."""
        nz, ny, nx = self.shape
        return int(4 * nz * ny * nx + (nz - 1) * (ny - 1) * (nx - 1))
