"""The connected free space a robot can reach from a start, on a grid at its height.

`FreeSpace` flood-fills a square grid of the plane z = start height from the start: a cell is
free when its true clearance (exact distance to the scene's mesh minus the body radius) is at
least `margin`, and reachable when a chain of 4-connected free cells joins it to the start.
The fill is lazy: it measures the distance only at the cells it reaches and at their border,
so its cost grows with the free area reached, not with the scene's bounding box. An optional
`radius` stops it that far (in the plane) from the start, which keeps a 100-metre scene as
cheap as a room.

Used by the campaign's start poses (`campaign.generator`) and by the map build's exploration
scan (`nerf.scan`): one flood fill for both.
"""

import math
from collections.abc import Sequence
from typing import Optional, Protocol

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.scenes.mesh_distance import MeshDistance
from nerfcbf_drake.scenes.scene import Scene

_NEIGHBOURS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.int64)
SEED_WINDOW_CELLS = 8  # Half-width of the first window searched for a free seed cell.


class Progress(Protocol):
    """What the fill reports its measured cells to (a tqdm bar does)."""

    def update(self, n: int) -> object:
        """`n` more cells measured."""


class FreeSpace:
    """The connected free space of a scene at one height, reachable from a seed pose.

    Args:
        scene: a `scene.Scene` (its bounds set the grid's lattice and extent).
        mesh_distance: its `MeshDistance`.
        seed_pose: where the fill starts ([x, y, z, ...]; z is the plane's height).
        margin: meters of true clearance required beyond `body_radius`.
        spacing: meters between grid cells.
        radius: meters; cells farther than this from the seed (in the plane) are not filled
            (None or inf: the whole bounding box).
        body_radius: meters; subtracted from the distance to the mesh.
        progress: optional tqdm-like object; `update(n)` per batch of measured cells.

    Attributes:
        xs, ys: the grid's cell centres (the lattice lo + (k + 1/2) spacing of the scene's
            bounds, cut to the radius' square).
        reachable: (len(xs), len(ys)) bool, the filled cells.
        clearance_grid: true clearance per cell (NaN where the fill never measured it).
        cells: (n, 2) indices of the reachable cells, row-major.
        n_measured: how many cells the fill measured (its cost).
    """

    def __init__(
        self,
        scene: Scene,
        mesh_distance: MeshDistance,
        seed_pose: Sequence[float] | np.ndarray,
        margin: float,
        spacing: float = 0.05,
        radius: Optional[float] = None,
        body_radius: float = BODY_RADIUS,
        progress: Optional[Progress] = None,
    ) -> None:
        self.mesh = mesh_distance
        self.margin = float(margin)
        self.body_radius = float(body_radius)
        self.spacing = float(spacing)
        self.z = float(seed_pose[2])
        self.radius = math.inf if radius is None else float(radius)
        self.seed_xy = np.asarray(seed_pose[:2], dtype=np.float64)
        lo, hi = scene.bounds
        xs = np.arange(lo[0] + 0.5 * spacing, hi[0], spacing)
        ys = np.arange(lo[1] + 0.5 * spacing, hi[1], spacing)
        if math.isfinite(self.radius):
            xs = xs[np.abs(xs - self.seed_xy[0]) <= self.radius + spacing]
            ys = ys[np.abs(ys - self.seed_xy[1]) <= self.radius + spacing]
        if len(xs) == 0 or len(ys) == 0:
            raise UserError(
                f"scene {scene.name}: the free-space fill's grid is empty (start "
                f"{self.seed_xy.tolist()} outside the scene's bounds?); choose a "
                "start inside the scene (--start X Y Z YAW)"
            )
        self.xs, self.ys = xs, ys
        shape = (len(xs), len(ys))
        self.clearance_grid = np.full(shape, np.nan)
        self.reachable = np.zeros(shape, dtype=bool)
        self.n_measured = 0
        self._progress = progress
        i = int(np.clip(np.round((self.seed_xy[0] - xs[0]) / spacing), 0, len(xs) - 1))
        j = int(np.clip(np.round((self.seed_xy[1] - ys[0]) / spacing), 0, len(ys) - 1))
        seed = self._free_seed(np.array([i, j]), scene.name)
        self._fill(seed)
        self.cells = np.argwhere(self.reachable)

    @property
    def area_m2(self) -> float:
        """The reachable area (m^2)."""
        return len(self.cells) * self.spacing**2

    def points(self, cells: npt.ArrayLike | None = None) -> np.ndarray:
        """World points (n, 3) of grid cells (default: the reachable ones)."""
        cells = self.cells if cells is None else np.asarray(cells)
        return np.stack(
            [self.xs[cells[:, 0]], self.ys[cells[:, 1]], np.full(len(cells), self.z)], axis=1
        )

    def contains(self, xy: npt.ArrayLike) -> np.ndarray:
        """Whether each (x, y) (n, 2) lies in a reachable cell."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        i = np.round((xy[:, 0] - self.xs[0]) / self.spacing).astype(np.int64)
        j = np.round((xy[:, 1] - self.ys[0]) / self.spacing).astype(np.int64)
        inside = (i >= 0) & (i < len(self.xs)) & (j >= 0) & (j < len(self.ys))
        out = np.zeros(len(xy), dtype=bool)
        out[inside] = self.reachable[i[inside], j[inside]]
        return out

    def _in_radius(self, cells: np.ndarray) -> np.ndarray:
        d = np.hypot(self.xs[cells[:, 0]] - self.seed_xy[0], self.ys[cells[:, 1]] - self.seed_xy[1])
        return d <= self.radius

    def _measure(self, cells: np.ndarray) -> np.ndarray:
        """Measures the clearance of not yet measured cells; returns it (len(cells),)."""
        todo = np.isnan(self.clearance_grid[cells[:, 0], cells[:, 1]])
        if todo.any():
            c = cells[todo]
            self.clearance_grid[c[:, 0], c[:, 1]] = (
                self.mesh.distance(self.points(c)) - self.body_radius
            )
            self.n_measured += len(c)
            if self._progress is not None:
                self._progress.update(len(c))
        return self.clearance_grid[cells[:, 0], cells[:, 1]]

    def _free_seed(self, seed: np.ndarray, name: str) -> np.ndarray:
        """The seed cell, or the nearest free cell to it when the seed is too close to the mesh
        (a default start may sit closer than the margin)."""
        if self._measure(seed[None])[0] >= self.margin:
            return seed
        shape = np.array(self.reachable.shape)
        half = SEED_WINDOW_CELLS
        while True:
            lo, hi = np.maximum(seed - half, 0), np.minimum(seed + half + 1, shape)
            gi, gj = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
            window = np.stack([gi.ravel(), gj.ravel()], axis=1)
            window = window[self._in_radius(window)]
            free = window[self._measure(window) >= self.margin] if len(window) else window
            covered = np.all(lo == 0) and np.all(hi == shape)
            if len(free):
                d = np.hypot(*(free - seed).T)
                # Exact nearest once the window holds the whole disc of that distance.
                if covered or d.min() <= half:
                    return free[np.argmin(d)]
            elif covered:
                raise UserError(
                    f"scene {name}: no free space with {self.margin} m clearance "
                    f"at height {self.z:.3f} m within the scene's bounds; choose "
                    "another start (--start X Y Z YAW)"
                )
            half *= 2

    def _fill(self, seed: np.ndarray) -> None:
        shape = np.array(self.reachable.shape)
        self.reachable[seed[0], seed[1]] = True
        frontier = seed[None]
        while len(frontier):
            nb = (frontier[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 2)
            nb = nb[np.all((nb >= 0) & (nb < shape), axis=1)]
            nb = np.unique(nb, axis=0)
            nb = nb[~self.reachable[nb[:, 0], nb[:, 1]]]
            nb = nb[self._in_radius(nb)]
            if not len(nb):
                break
            frontier = nb[self._measure(nb) >= self.margin]
            self.reachable[frontier[:, 0], frontier[:, 1]] = True
