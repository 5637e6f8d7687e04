"""A* on a planar occupancy grid of thresholded density: NeRF-Navigation's initialisation."""

import heapq
import math
from collections.abc import Callable, Sequence
from typing import Optional

import numpy as np
import numpy.typing as npt

Cell = tuple[int, int]  # (i, j): x index, y index.


class OccupancyGrid:
    """A planar occupancy grid at height z from thresholded density, for A*.

    Cell (i, j) covers x in [lo_x + i c, lo_x + (i+1) c), y likewise; `occupied[j, i]`.
    """

    def __init__(
        self,
        density: Callable[[np.ndarray], npt.ArrayLike],
        lo_xy: Sequence[float] | np.ndarray,
        hi_xy: Sequence[float] | np.ndarray,
        z: float,
        cell: float,
        threshold: float,
        inflate: float,
    ) -> None:
        self.cell = float(cell)
        self.lo = np.asarray(lo_xy, dtype=np.float64)
        nx = int(np.ceil((hi_xy[0] - lo_xy[0]) / cell))
        ny = int(np.ceil((hi_xy[1] - lo_xy[1]) / cell))
        xs = self.lo[0] + (np.arange(nx) + 0.5) * cell
        ys = self.lo[1] + (np.arange(ny) + 0.5) * cell
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        pts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], axis=1)
        self.sigma = np.asarray(density(pts), dtype=np.float64).reshape(ny, nx)
        occupied = self.sigma > threshold
        r = int(np.ceil(inflate / cell))
        if r > 0:
            grown = occupied.copy()
            for dj in range(-r, r + 1):
                for di in range(-r, r + 1):
                    if di * di + dj * dj > r * r:
                        continue
                    src = occupied[max(-dj, 0) : ny - max(dj, 0), max(-di, 0) : nx - max(di, 0)]
                    grown[max(dj, 0) : ny - max(-dj, 0), max(di, 0) : nx - max(-di, 0)] |= src
            occupied = grown
        self.occupied = occupied

    @property
    def shape(self) -> tuple[int, ...]:
        """(ny, nx) cells."""
        return self.occupied.shape

    def cell_of(self, xy: Sequence[float] | np.ndarray) -> Cell:
        """The cell holding planar point `xy` (clamped to the grid)."""
        i = int(np.floor((xy[0] - self.lo[0]) / self.cell))
        j = int(np.floor((xy[1] - self.lo[1]) / self.cell))
        ny, nx = self.shape
        return min(max(i, 0), nx - 1), min(max(j, 0), ny - 1)

    def centre(self, cell: Cell) -> np.ndarray:
        """World xy of the cell's centre."""
        return self.lo + (np.asarray(cell, dtype=np.float64) + 0.5) * self.cell

    def free(self, cell: Cell) -> bool:
        """Whether the cell is not occupied."""
        return not self.occupied[cell[1], cell[0]]


_NEIGHBOURS = [
    (di, dj, math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)
]


def astar(grid: OccupancyGrid, start: Cell, goal: Cell) -> list[Cell]:
    """8-connected A* over free cells of `grid` from cell `start` to cell `goal`.

    If `goal` is occupied or unreachable, plans to the reachable free cell nearest to it.
    Returns the list of cells (start first), or [start] when the start is boxed in.
    """
    ny, nx = grid.shape
    g_cost = {start: 0.0}
    parent: dict[Cell, Optional[Cell]] = {start: None}
    gx, gy = goal
    heap = [(math.hypot(start[0] - gx, start[1] - gy), 0.0, start)]
    best = start
    best_h = math.hypot(start[0] - gx, start[1] - gy)
    closed: set[Cell] = set()
    while heap:
        _, g, cell = heapq.heappop(heap)
        if cell in closed:
            continue
        closed.add(cell)
        h = math.hypot(cell[0] - gx, cell[1] - gy)
        if h < best_h:
            best, best_h = cell, h
        if cell == goal:
            break
        for di, dj, step in _NEIGHBOURS:
            nb = (cell[0] + di, cell[1] + dj)
            if not (0 <= nb[0] < nx and 0 <= nb[1] < ny) or not grid.free(nb):
                continue
            ng = g + step
            if ng < g_cost.get(nb, math.inf):
                g_cost[nb] = ng
                parent[nb] = cell
                heapq.heappush(heap, (ng + math.hypot(nb[0] - gx, nb[1] - gy), ng, nb))
    path: list[Cell] = []
    node: Optional[Cell] = best
    while node is not None:
        path.append(node)
        node = parent[node]
    return path[::-1]
