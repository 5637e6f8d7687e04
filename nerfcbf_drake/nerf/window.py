"""How a dense map grows past its build: a window that follows the robot over sparse blocks.

A map built for a large scene covers the box its scan explored (`build.explored_bounds`), cut
out of the scene. Two things follow for a robot that drives on past it:

* **Beyond the box nothing is known, and unknown is occupied.** The grid faces behind which
  the scene goes on are *closed* (`closed_faces`): the renderer and the min-depth query read
  their outermost vertex layer as solid (`depth_renderer.close_faces`), so a ray that reaches one
  stops there as at a wall, where it used to leave the grid into "free" space.
* **The window moves.** When the box the robot needs (`NerfMap.cover`: by default the
  camera's range plus one truncation around it, `map.GrowthConfig.reach`) reaches past a
  closed face, the dense grid -- SDF, observed mask,
  colour features -- is re-centred on it, by whole blocks (`MapWindow.move`). What leaves the
  window is kept in `BlockArchive`s: 8x8x8-vertex blocks of an unbounded lattice anchored at
  the build's grid, stored only where something is known and not empty (a block that is all
  observed free space is one set entry; unknown space is nothing; colour is kept only near
  surfaces). What enters is read back
  from them: mapped space as it was left, space never observed as unknown (unobserved, so
  solid to the renderer) until the live frames observe it -- online mapping then fuses and
  carves it as it does inside the build's box. So the map grows with the robot's drive, in
  memory that grows with what it observed, and the renderer, tracker and trainer work on a
  dense grid of the build's size as before.

The caller (`NerfSlamCore.cover`) carries the fusion weights and the optimiser's moments
along (`WindowMove.carry`, `MapTrainer.follow_growth`) and commits. The renderer snapshots the
origin with the SDF (`FastDepthRenderer.origin`), so a snapshot taken before a move stays
consistent. A checkpoint saved after a move holds the window only.
"""

import logging
import time
from dataclasses import dataclass
from typing import Any, Optional, Protocol, Sequence

import numpy as np
import numpy.typing as npt
import torch


class WindowedMap(Protocol):
    """What a window reads of the `map.NerfMap` it moves (the map imports this module
    through its field, so the window names the map by this Protocol, not by import)."""

    field: Any  # The dense `field.SdfGridField` (which imports this module too).
    scene: dict
    observed: Optional[torch.Tensor]

    @property
    def closed_faces(self) -> Optional[np.ndarray]: ...


BLOCK = 8  # vertices per block edge.
FREE_TOLERANCE = 0.01  # share of the truncation below it that an archived free block may read.
LOGGER = logging.getLogger(__name__)


@dataclass
class WindowMove:
    """What a window move did (a dense map's `map_field.Growth`): the offsets (x, y, z
    vertices) of the SDF and colour grids, and the (nz, ny, nx) bool tensor of the SDF
    vertices that entered."""

    offset: np.ndarray
    colour_offset: np.ndarray
    entered: torch.Tensor
    commit_now: bool = True  # Renders must see the moved window at once.

    def carry(self, values: torch.Tensor, colour: bool = False) -> torch.Tensor:
        """A (1, C, nz, ny, nx) tensor on the SDF (or `colour`: the colour) grid's vertices
        moved with the window; what entered reads 0."""
        return shift_channels(values, self.colour_offset if colour else self.offset, 0.0)


def closed_faces(
    grid_lo: npt.ArrayLike, grid_hi: npt.ArrayLike, scene_lo: npt.ArrayLike, scene_hi: npt.ArrayLike
) -> np.ndarray:
    """(3, 2) bools [axis][low, high]: the grid faces behind which the scene goes on (its
    bounds reach past them). A grid that spans the scene (a room's map: its bounds plus
    padding) has none."""
    grid_lo, grid_hi = np.asarray(grid_lo, np.float64), np.asarray(grid_hi, np.float64)
    scene_lo, scene_hi = np.asarray(scene_lo, np.float64), np.asarray(scene_hi, np.float64)
    tolerance = 1e-6
    return np.stack([scene_lo < grid_lo - tolerance, scene_hi > grid_hi + tolerance], axis=1)


class BlockArchive:
    """C-channel vertex values of an unbounded (z, y, x) lattice, kept in 8^3 blocks.

    A block is *stored* (values and known bits) when it holds something known that is not
    `fill` (a surface, a mix of observed and unobserved vertices), *free* (one set entry) when
    all of it is known and within `tolerance` below `fill` (it comes back at `fill`), and
    absent when nothing in it is known."""

    def __init__(self, channels: int, fill: float, tolerance: float = 0.0):
        self.channels = int(channels)
        self.fill = np.float32(fill)
        self.tolerance = float(tolerance)
        # (bz, by, bx) -> (values (C, 8, 8, 8) float32, known (8, 8, 8) bool)
        self.blocks: dict[tuple, tuple] = {}
        self.free: set[tuple] = set()

    @property
    def nbytes(self) -> int:
        """Bytes the stored blocks take (values and known bits), plus the keys' tuples."""
        per_block = BLOCK**3 * (4 * self.channels + 1)
        return len(self.blocks) * per_block + (len(self.blocks) + len(self.free)) * 3 * 8

    def _aligned(self, shape: npt.ArrayLike, start: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        start = np.asarray(start, np.int64)
        shape = np.asarray(shape, np.int64)
        b0 = np.floor_divide(start, BLOCK)
        b1 = np.floor_divide(start + shape - 1, BLOCK)
        return b0, b1 - b0 + 1

    def _load_aligned(self, b0: np.ndarray, nb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(values (C, nbz*8, ...), known) of whole blocks b0 .. b0 + nb - 1."""
        nbz, nby, nbx = (int(n) for n in nb)
        values = np.full((self.channels, nbz, BLOCK, nby, BLOCK, nbx, BLOCK), self.fill, np.float32)
        known = np.zeros((nbz, BLOCK, nby, BLOCK, nbx, BLOCK), bool)
        lo, hi = b0, b0 + nb
        # Walk whichever is smaller: the region's blocks or the archive's.
        if len(self.blocks) + len(self.free) < nbz * nby * nbx:
            candidates = list(self.blocks) + list(self.free)
        else:
            candidates = [
                (int(b0[0]) + z, int(b0[1]) + y, int(b0[2]) + x)
                for z in range(nbz)
                for y in range(nby)
                for x in range(nbx)
            ]
        for key in candidates:
            if not (
                lo[0] <= key[0] < hi[0] and lo[1] <= key[1] < hi[1] and lo[2] <= key[2] < hi[2]
            ):
                continue
            z, y, x = key[0] - lo[0], key[1] - lo[1], key[2] - lo[2]
            block = self.blocks.get(key)
            if block is not None:
                values[:, z, :, y, :, x, :] = block[0]
                known[z, :, y, :, x, :] = block[1]
            elif key in self.free:
                known[z, :, y, :, x, :] = True
        n = tuple(int(v) * BLOCK for v in nb)
        return values.reshape(self.channels, *n), known.reshape(n)

    def load(self, shape: Sequence[int], start: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(values (C, nz, ny, nx) float32, known (nz, ny, nx) bool) of the lattice region of
        `shape` (nz, ny, nx) whose first vertex is `start` (k, j, i): `fill` and unknown
        where the archive holds nothing."""
        b0, nb = self._aligned(shape, start)
        values, known = self._load_aligned(b0, nb)
        offset = np.asarray(start, np.int64) - b0 * BLOCK
        region = tuple(slice(int(o), int(o) + int(n)) for o, n in zip(offset, shape))
        return values[(slice(None),) + region].copy(), known[region].copy()

    def store(self, values: npt.ArrayLike, known: npt.ArrayLike, start: npt.ArrayLike) -> None:
        """Keeps a region (values (C, nz, ny, nx), known (nz, ny, nx)) whose first vertex is
        `start` (k, j, i); it replaces what the archive held there."""
        values = np.asarray(values, np.float32)
        known = np.asarray(known, bool)
        shape = known.shape
        b0, nb = self._aligned(shape, start)
        # Whole blocks: what the archive holds around the region, the region written over it.
        av, ak = self._load_aligned(b0, nb)
        offset = np.asarray(start, np.int64) - b0 * BLOCK
        region = tuple(slice(int(o), int(o) + int(n)) for o, n in zip(offset, shape))
        av[(slice(None),) + region] = values
        ak[region] = known
        nbz, nby, nbx = (int(n) for n in nb)
        vb = av.reshape(self.channels, nbz, BLOCK, nby, BLOCK, nbx, BLOCK)
        kb = ak.reshape(nbz, BLOCK, nby, BLOCK, nbx, BLOCK)
        k_flat = kb.transpose(0, 2, 4, 1, 3, 5).reshape(nbz, nby, nbx, -1)
        at_fill = (
            ((vb >= self.fill - self.tolerance) & (vb <= self.fill))
            .transpose(1, 3, 5, 0, 2, 4, 6)
            .reshape(nbz, nby, nbx, -1)
            .all(-1)
        )
        any_known, all_known = k_flat.any(-1), k_flat.all(-1)
        free = np.asarray(all_known & at_fill)
        for z, y, x in zip(*np.nonzero(any_known)):
            key = (int(b0[0] + z), int(b0[1] + y), int(b0[2] + x))
            if free[z, y, x]:
                self.free.add(key)
                self.blocks.pop(key, None)
            else:
                self.free.discard(key)
                self.blocks[key] = (vb[:, z, :, y, :, x, :].copy(), kb[z, :, y, :, x, :].copy())


def _color_scale(field_config: Any) -> float:
    """SDF voxels per colour voxel edge of the dense grids (float): colour voxel size / SDF
    voxel size, as the config states it (a block field rounds it, `block_field.color_ratio`)."""
    return field_config.color_voxel_size / field_config.voxel_size


def shift_grid(grid: torch.Tensor, offset: Sequence[int] | np.ndarray, fill: float) -> torch.Tensor:
    """A (nz, ny, nx) tensor moved with the window by `offset` (x, y, z) vertices: entry v of
    the result is entry v + offset of `grid`, `fill` where that lies outside it."""
    out = torch.full_like(grid, fill)
    src, dst = [], []
    for a, dim in ((2, 0), (1, 1), (0, 2)):
        n, o = grid.shape[dim], int(offset[a])
        src.append(slice(max(0, o), min(n, n + o)))
        dst.append(slice(max(0, -o), min(n, n - o)))
    if all(s.stop > s.start for s in src):
        out[dst[0], dst[1], dst[2]] = grid[src[0], src[1], src[2]]
    return out


def move_step(field_config: Any) -> int:
    """SDF vertices per window move step: whole blocks, and a whole number of colour voxels
    where one exists within four blocks (so the colour grid moves exactly with the SDF)."""
    for blocks in range(1, 5):
        colour = blocks * BLOCK / _color_scale(field_config)
        if abs(colour - round(colour)) < 1e-6:
            return blocks * BLOCK
    return BLOCK


class MapWindow:
    """Moves a `NerfMap`'s dense grids over an unbounded lattice kept in `BlockArchive`s (a
    dense map's `map_field.MapGrowth`)."""

    def __init__(self, nerf_map: WindowedMap):
        self.map = nerf_map
        field = nerf_map.field
        fc = field.config
        self.origin0 = field.origin.detach().cpu().numpy().astype(np.float64)
        self.start = np.zeros(3, np.int64)  # (i, j, k) lattice index of the window's vertex 0.
        self.step = move_step(fc)
        # Free space a trained map holds within a hair of +truncation (a millimetre at 12 cm)
        # is stored as free: half the hall's observed blocks more than at exactly +truncation.
        self.sdf_archive = BlockArchive(1, fc.truncation, FREE_TOLERANCE * fc.truncation)
        self.color_archive = BlockArchive(field.color_grid.shape[1], 0.0)
        self.moves = 0

    # -- where the window is ---------------------------------------------------------------
    def _color_start(self, start: np.ndarray) -> np.ndarray:
        return np.round(start / _color_scale(self.map.field.config)).astype(np.int64)

    def cover(self, lo: npt.ArrayLike, hi: npt.ArrayLike) -> WindowMove | None:
        """Moves the window so that it holds the world box lo .. hi (`NerfMap.cover`) where
        the box reaches past a closed face: re-centred on the box's centre along those axes
        (`target_offset`, the reach being the box's half-width). Returns the `WindowMove`, or
        None where it stays (no closed face, or the box is held)."""
        offset = self._cover_offset(lo, hi)
        return None if offset is None else self.move(offset)

    def needs(self, lo: npt.ArrayLike, hi: npt.ArrayLike) -> bool:
        """Whether `cover` would move the window (reads only the grid's bounds)."""
        return self._cover_offset(lo, hi) is not None

    def _cover_offset(self, lo: npt.ArrayLike, hi: npt.ArrayLike) -> Optional[np.ndarray]:
        closed = self.map.closed_faces
        if closed is None or not closed.any():
            return None
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        offset = self.target_offset(0.5 * (lo + hi), 0.5 * (hi - lo))
        return offset if offset.any() else None

    def target_offset(self, position: npt.ArrayLike, reach: npt.ArrayLike) -> np.ndarray:
        """(3,) int vertex offset (x, y, z) that re-centres the window on `position` along the
        axes where it is within `reach` (m, one or per axis; at most half the window less a
        step) of a closed face or outside the grid, staying within the scene's bounds (plus
        padding) where the window fits; zeros: stay."""
        nerf_map = self.map
        field = nerf_map.field
        fc = field.config
        scene = nerf_map.scene or {}
        if "bounds_lo" not in scene:
            return np.zeros(3, np.int64)
        lo, hi = field.bounds()
        closed = nerf_map.closed_faces
        assert closed is not None  # A map with its scene's bounds has its closed faces.
        p = np.asarray(position, np.float64)[:3]
        reach = np.broadcast_to(np.asarray(reach, np.float64), (3,))
        offset = np.zeros(3, np.int64)
        s_lo = np.asarray(scene["bounds_lo"], np.float64) - fc.padding
        s_hi = np.asarray(scene["bounds_hi"], np.float64) + fc.padding
        for a in range(3):
            extent = hi[a] - lo[a]
            # A window narrower than twice the reach keeps the robot within a step of its
            # centre instead (it cannot keep the face out of range; the robot sees it).
            r = min(reach[a], 0.5 * extent - self.step * fc.voxel_size)
            near = (
                (closed[a, 0] and p[a] - lo[a] < r)
                or (closed[a, 1] and hi[a] - p[a] < r)
                or not lo[a] <= p[a] <= hi[a]
            )
            if not near:
                continue
            want = p[a] - 0.5 * extent
            if extent < s_hi[a] - s_lo[a]:
                want = min(max(want, s_lo[a]), s_hi[a] - extent)
            steps = np.round((want - lo[a]) / (self.step * fc.voxel_size))
            offset[a] = int(steps) * self.step
        return offset

    def _colour_kept(self, sdf: torch.Tensor, colour_shape: Sequence[int]) -> torch.Tensor:
        """(cz, cy, cx) bool: the colour vertices worth archiving, those within a colour voxel
        of an observed SDF vertex inside the truncation band (colour is read at surfaces;
        elsewhere its features are training noise, and the archive drops them)."""
        fc = self.map.field.config
        observed = self.map.observed
        assert observed is not None  # `move` gives a map without one its all-observed mask.
        near = (sdf.abs() < fc.truncation) & observed.to(sdf.device)
        ratio = _color_scale(fc)
        r = int(np.ceil(ratio - 1e-6))
        # Per axis (separable): colour vertex c keeps if an SDF vertex within a colour voxel
        # of its nearest one, round(c * ratio) +- r, is near a surface.
        for dim, c in zip((2, 1, 0), colour_shape[::-1]):
            n = near.shape[dim]
            centre = torch.round(torch.arange(c, device=sdf.device) * ratio).long()
            near = torch.stack(
                [
                    near.index_select(dim, torch.clamp(centre + d, 0, n - 1))
                    for d in range(-r, r + 1)
                ]
            ).any(0)
        return near

    # -- moving ----------------------------------------------------------------------------
    @torch.no_grad()
    def move(self, offset: npt.ArrayLike) -> WindowMove:
        """Shifts the window by `offset` (x, y, z) SDF vertices (multiples of `step`): what
        leaves it goes into the archives, what enters comes out of them, the rest moves in
        memory. Updates the field's SDF, colour grid and origin and the map's observed mask
        in place (the caller commits). Returns the `WindowMove`."""
        t0 = time.perf_counter()
        field = self.map.field
        fc = field.config
        offset = np.asarray(offset, np.int64)
        if np.any(offset % self.step):
            raise ValueError(
                f"window offset {offset.tolist()} is not a multiple of {self.step} vertices"
            )
        device = field.device
        if self.map.observed is None:
            # Every vertex of a map without an observed grid counts as observed.
            self.map.observed = torch.ones(field.sdf.shape[2:], dtype=torch.bool, device=device)
        old, new = self.start, self.start + offset
        sdf, observed = _move_grid(
            self.sdf_archive, field.sdf.detach()[0], self.map.observed, old, offset
        )
        colour_offset = self._color_start(new) - self._color_start(old)
        colour = field.color_grid.detach()[0]
        colour, _ = _move_grid(
            self.color_archive,
            colour,
            self._colour_kept(field.sdf.detach()[0, 0], colour.shape[1:]),
            self._color_start(old),
            colour_offset,
        )
        field.sdf.data.copy_(sdf[None])
        field.color_grid.data.copy_(colour[None])
        field.origin.copy_(torch.as_tensor(self.origin0 + new * fc.voxel_size, dtype=torch.float32))
        self.map.observed = observed
        self.start = new
        entered = torch.ones(observed.shape, dtype=torch.bool, device=device)
        entered[_overlap(observed.shape, offset)] = False
        self.moves += 1
        seconds = time.perf_counter() - t0
        lo, hi = field.bounds()
        LOGGER.info(
            "map window moved by %s m to %s .. %s (archive: %d blocks stored, %d free; %.2f s)",
            np.round(offset * fc.voxel_size, 2).tolist(),
            np.round(lo, 2).tolist(),
            np.round(hi, 2).tolist(),
            len(self.sdf_archive.blocks),
            len(self.sdf_archive.free),
            seconds,
        )
        return WindowMove(offset, colour_offset, entered)


def shift_channels(
    grid: torch.Tensor, offset: Sequence[int] | np.ndarray, fill: float
) -> torch.Tensor:
    """A (1, C, nz, ny, nx) tensor moved by `offset` as `shift_grid` moves each channel."""
    return torch.stack([shift_grid(g, offset, fill) for g in grid[0]])[None]


def _overlap(shape: Sequence[int], offset: npt.ArrayLike) -> tuple[slice, ...]:
    """Index (z, y, x slices) of the vertices of a window of `shape` (nz, ny, nx) that the
    window moved by `offset` (x, y, z) still holds, in the moved window's coordinates."""
    out = []
    for n, o in zip(shape, np.asarray(offset)[::-1]):
        lo, hi = max(0, -int(o)), min(int(n), int(n) - int(o))
        out.append(slice(lo, max(lo, hi)))
    return tuple(out)


def _slabs(shape: Sequence[int], offset: npt.ArrayLike) -> list[tuple[slice, ...]]:
    """Boxes (z, y, x slices) that together cover the vertices of a window of `shape` not in
    the window moved by `offset` (x, y, z), in the first window's coordinates."""
    remaining = [slice(0, int(n)) for n in shape]
    out = []
    for dim, o in enumerate(np.asarray(offset)[::-1].tolist()):
        n = int(shape[dim])
        if o > 0:
            cut = min(o, n)
            out.append(tuple(remaining[:dim] + [slice(0, cut)] + remaining[dim + 1 :]))
            remaining[dim] = slice(cut, n)
        elif o < 0:
            cut = max(n + o, 0)
            out.append(tuple(remaining[:dim] + [slice(cut, n)] + remaining[dim + 1 :]))
            remaining[dim] = slice(0, cut)
    return [box for box in out if all(s.stop > s.start for s in box)]


def _move_grid(
    archive: BlockArchive,
    values: torch.Tensor,
    known: torch.Tensor,
    start: np.ndarray,
    offset: np.ndarray,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Moves a (C, nz, ny, nx) grid and its (nz, ny, nx) known mask, whose vertex 0 is the
    lattice index `start` (x, y, z), by `offset`: stores what leaves in `archive`, loads what
    enters from it. Returns the moved (values, known) on the grid's device."""
    shape = tuple(known.shape)
    device = values.device
    for box in _slabs(shape, offset):
        lo = np.array([b.start for b in box], np.int64)
        archive.store(
            values[(slice(None),) + box].cpu().numpy(),
            known[box].cpu().numpy(),
            np.asarray(start)[::-1] + lo,
        )
    moved = shift_channels(values[None], offset, float(archive.fill))[0]
    moved_known = shift_grid(known, offset, False)
    new_start = np.asarray(start)[::-1] + np.asarray(offset)[::-1]
    for box in _slabs(shape, -np.asarray(offset)):
        lo = np.array([b.start for b in box], np.int64)
        v, k = archive.load(tuple(b.stop - b.start for b in box), new_start + lo)
        moved[(slice(None),) + box] = torch.from_numpy(v).to(device)
        moved_known[box] = torch.from_numpy(k).to(device)
    return moved, moved_known
