"""The connected free space a robot can reach from a start, on a grid at its height or in 3-D.

`FreeSpace` flood-fills a square grid of the plane z = start height from the start (a robot
that moves at one height), or with `volume` a cubic grid of the scene's whole height (a robot
that climbs): a cell is free when its true clearance (exact distance to the scene's mesh minus
the body radius) is at least `margin`, and reachable when a chain of face-connected free cells
(4 neighbours in the plane, 6 in the volume) joins it to the start. The fill is lazy: it
measures the distance only at the cells it reaches and at their border, so its cost grows with
the free area (volume) reached, not with the scene's bounding box. An optional `radius` stops
it that far (horizontally) from the start, which keeps a 100-metre scene as cheap as a room.

Used by the campaign's start poses (`campaign.generator`) and by the map build's exploration
scan (`nerf.scan`): one flood fill for both, the plane and the volume.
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

# Face neighbours of a cell in the plane and in the volume.
_NEIGHBOURS = {
    2: np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.int64),
    3: np.array(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.int64
    ),
}
SEED_WINDOW_CELLS = 8  # Half-width of the first window searched for a free seed cell.


class Progress(Protocol):
    """What the fill reports its measured cells to (a tqdm bar does)."""

    def update(self, n: int) -> object:
        """`n` more cells measured."""


class FreeSpace:
    """The connected free space of a scene at one height (or in 3-D), reachable from a seed.

    Args:
        scene: a `scene.Scene` (its bounds set the grid's lattice and extent).
        mesh_distance: its `MeshDistance`.
        seed_pose: where the fill starts ([x, y, z, ...]; z is the plane's height).
        margin: meters of true clearance required beyond `body_radius`.
        spacing: meters between grid cells.
        radius: meters; cells farther than this from the seed (horizontally) are not filled
            (None or inf: the whole bounding box).
        body_radius: meters; subtracted from the distance to the mesh.
        progress: optional tqdm-like object; `update(n)` per batch of measured cells.
        volume: fill the 3-D free space between the scene's lowest and highest bounds (a
            robot that climbs) instead of the plane z = seed height.

    Attributes:
        xs, ys: the grid's cell centres (the lattice lo + (k + 1/2) spacing of the scene's
            bounds, cut to the radius' square); zs: the heights, [z] for the plane.
        z: the seed's height (the plane's).
        axes: (xs, ys), or (xs, ys, zs) for a volume: one per grid index.
        reachable: (len(xs), len(ys)) bool, the filled cells ((len(xs), len(ys), len(zs))
            for a volume).
        clearance_grid: true clearance per cell (NaN where the fill never measured it).
        cells: (n, 2) indices of the reachable cells, row-major ((n, 3) for a volume).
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
        volume: bool = False,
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
        self.volume = volume
        self.zs = np.arange(lo[2] + 0.5 * spacing, hi[2], spacing) if volume else np.array([self.z])
        if len(self.zs) == 0:
            raise UserError(f"scene {scene.name}: its bounds have no height to fill")
        self.axes = (xs, ys, self.zs) if volume else (xs, ys)
        shape = tuple(len(a) for a in self.axes)
        self.clearance_grid = np.full(shape, np.nan)
        self.reachable = np.zeros(shape, dtype=bool)
        self.n_measured = 0
        self._progress = progress
        seed_point = np.asarray(seed_pose[:3], dtype=np.float64)
        seed = np.array(
            [
                int(np.clip(np.round((seed_point[k] - a[0]) / spacing), 0, len(a) - 1))
                for k, a in enumerate(self.axes)
            ]
        )
        seed = self._free_seed(seed, scene.name)
        self._fill(seed)
        self.cells = np.argwhere(self.reachable)

    @property
    def area_m2(self) -> float:
        """The reachable area (m^2; of the plane, or of the volume's horizontal cells)."""
        n = len(np.unique(self.cells[:, :2], axis=0)) if self.volume else len(self.cells)
        return n * self.spacing**2

    @property
    def volume_m3(self) -> float:
        """The reachable volume (m^3; a plane's cells count one spacing high)."""
        return len(self.cells) * self.spacing**3

    def points(self, cells: npt.ArrayLike | None = None) -> np.ndarray:
        """World points (n, 3) of grid cells (default: the reachable ones)."""
        cells = self.cells if cells is None else np.asarray(cells)
        z = self.zs[cells[:, 2]] if self.volume else np.full(len(cells), self.z)
        return np.stack([self.xs[cells[:, 0]], self.ys[cells[:, 1]], z], axis=1)

    def contains(self, p: npt.ArrayLike) -> np.ndarray:
        """Whether each point lies in a reachable cell: (n, 2) (x, y) for the plane, (n, 3)
        (x, y, z) for a volume."""
        p = np.atleast_2d(np.asarray(p, dtype=np.float64))
        index = np.stack(
            [
                np.round((p[:, k] - a[0]) / self.spacing).astype(np.int64)
                for k, a in enumerate(self.axes)
            ],
            axis=1,
        )
        inside = np.all((index >= 0) & (index < self.reachable.shape), axis=1)
        out = np.zeros(len(p), dtype=bool)
        out[inside] = self.reachable[tuple(index[inside].T)]
        return out

    def _in_radius(self, cells: np.ndarray) -> np.ndarray:
        d = np.hypot(self.xs[cells[:, 0]] - self.seed_xy[0], self.ys[cells[:, 1]] - self.seed_xy[1])
        return d <= self.radius

    def _measure(self, cells: np.ndarray) -> np.ndarray:
        """Measures the clearance of not yet measured cells; returns it (len(cells),)."""
        todo = np.isnan(self.clearance_grid[tuple(cells.T)])
        if todo.any():
            c = cells[todo]
            self.clearance_grid[tuple(c.T)] = self.mesh.distance(self.points(c)) - self.body_radius
            self.n_measured += len(c)
            if self._progress is not None:
                self._progress.update(len(c))
        return self.clearance_grid[tuple(cells.T)]

    def _free_seed(self, seed: np.ndarray, name: str) -> np.ndarray:
        """The seed cell, or the nearest free cell to it when the seed is too close to the mesh
        (a default start may sit closer than the margin)."""
        if self._measure(seed[None])[0] >= self.margin:
            return seed
        shape = np.array(self.reachable.shape)
        half = SEED_WINDOW_CELLS
        while True:
            lo, hi = np.maximum(seed - half, 0), np.minimum(seed + half + 1, shape)
            grids = np.meshgrid(*(np.arange(a, b) for a, b in zip(lo, hi)), indexing="ij")
            window = np.stack([g.ravel() for g in grids], axis=1)
            window = window[self._in_radius(window)]
            free = window[self._measure(window) >= self.margin] if len(window) else window
            covered = np.all(lo == 0) and np.all(hi == shape)
            if len(free):
                d = np.linalg.norm(free - seed, axis=1)
                # Exact nearest once the window holds the whole disc of that distance.
                if covered or d.min() <= half:
                    return free[np.argmin(d)]
            elif covered:
                where = "" if self.volume else f"at height {self.z:.3f} m "
                raise UserError(
                    f"scene {name}: no free space with {self.margin} m clearance "
                    f"{where}within the scene's bounds; choose "
                    "another start (--start X Y Z YAW)"
                )
            half *= 2

    def _fill(self, seed: np.ndarray) -> None:
        shape = np.array(self.reachable.shape)
        dim = len(shape)
        self.reachable[tuple(seed)] = True
        frontier = seed[None]
        while len(frontier):
            nb = (frontier[:, None, :] + _NEIGHBOURS[dim][None]).reshape(-1, dim)
            nb = nb[np.all((nb >= 0) & (nb < shape), axis=1)]
            nb = np.unique(nb, axis=0)
            nb = nb[~self.reachable[tuple(nb.T)]]
            nb = nb[self._in_radius(nb)]
            if not len(nb):
                break
            frontier = nb[self._measure(nb) >= self.margin]
            self.reachable[tuple(frontier.T)] = True
