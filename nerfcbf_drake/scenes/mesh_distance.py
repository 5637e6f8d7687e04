"""Exact unsigned distance from points to a triangle mesh, in vectorised numpy.

Ground-truth clearance (how far the robot really is from the room) needs exact distances to a
triangle soup of tens of thousands of triangles, fast enough to call every control step. The
search works in three stages, each vectorised over a batch of points:

1. Triangles are binned into a uniform grid by their bounding boxes (compressed cell lists).
2. Every grid cell knows a nearby occupied "seed" cell (a multi-source flood fill done once).
   The exact distance to the seed cell's triangles gives each point an upper bound `u`.
3. The cells whose boxes lie within `u` of the point are listed. The few nearest of them are
   searched first, which tightens `u` to about the true distance; then the rest of the cells
   still within the tightened bound are searched. In both rounds triangles are culled by their
   bounding boxes and the survivors get the exact point-triangle distance. A triangle never
   visited lies entirely in cells farther than the bound, so the minimum found is exact.

Points far outside the grid (where stage 3 would visit more cells than the precomputed offset
table holds) fall back to a culled brute-force search, which is also exact.
"""

import numpy as np
import numpy.typing as npt

TARGET_TRIANGLES_PER_CELL = 2.0  # Grid sizing: mean triangle references per cell.
MAX_GRID_CELLS = 400_000  # Upper bound on the grid size, to bound memory and set-up time.
MAX_OFFSET_TABLE = 1_000_000  # Upper bound on the sorted cell-offset table (entries).
QUERY_CHUNK = 256  # Points per vectorised batch; bounds the size of the pair arrays.
NEAREST_CELLS = 4  # Occupied cells per point searched first, to tighten the upper bound.
DEGENERATE_AREA2 = 1e-30  # Squared doubled-area below which a triangle has no interior.


def _ragged_arange(starts, counts):
    """Concatenates arange(s, s + c) for each (s, c); returns (owner index, values)."""
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
    if total == 0:
        return owner, np.zeros(0, dtype=np.int64)
    first = np.cumsum(counts) - counts
    values = np.arange(total, dtype=np.int64) - np.repeat(first - starts, counts)
    return owner, values


def _segment_min(values, owner, n, fill):
    """Minimum of `values` per owner in [0, n); `owner` must be sorted ascending."""
    out = np.full(n, fill, dtype=np.float64)
    if len(values) == 0:
        return out
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    out[owner[starts]] = np.minimum.reduceat(values, starts)
    return out


class _TriangleData:
    """Per-triangle quantities that the exact distance needs, packed for one gather per pair."""

    def __init__(self, vertices, triangles):
        a = vertices[triangles[:, 0]]
        b = vertices[triangles[:, 1]]
        c = vertices[triangles[:, 2]]
        edges = np.stack([b - a, c - b, a - c], axis=1)  # (F, 3 edges, 3).
        n = np.cross(edges[:, 0], c - a)
        nn = np.einsum("ij,ij->i", n, n)
        # Inward edge normals n x e: a point projects inside iff it is on their positive side.
        inward = np.cross(n[:, None, :], edges)
        # Rows: a, b, c, e_ab, e_bc, e_ca, m_ab, m_bc, m_ca, n.
        self.packed = np.concatenate(
            [np.stack([a, b, c], axis=1), edges, inward, n[:, None, :]], axis=1
        )
        lengths2 = np.einsum("ijk,ijk->ij", edges, edges)
        with np.errstate(divide="ignore"):
            inv_lengths2 = np.where(lengths2 > 0.0, 1.0 / lengths2, 0.0)
            inv_nn = np.where(nn > DEGENERATE_AREA2, 1.0 / np.maximum(nn, DEGENERATE_AREA2), 0.0)
        self.scalars = np.concatenate([inv_lengths2, inv_nn[:, None]], axis=1)  # (F, 4).
        self.area = 0.5 * np.sqrt(nn)  # square meters.
        corners = np.stack([a, b, c], axis=1)
        self.lo = corners.min(axis=1)
        self.hi = corners.max(axis=1)

    def squared_distances(self, points, tri):
        """Exact squared distances between points[k] and triangle tri[k] (paired arrays)."""
        T = self.packed[tri]  # (M, 10, 3).
        S = self.scalars[tri]  # (M, 4).
        q = points[:, None, :] - T[:, 0:3]  # p - a, p - b, p - c.
        # Distance to each edge segment, clamped to its end points.
        t = np.einsum("mkj,mkj->mk", q, T[:, 3:6]) * S[:, 0:3]
        np.clip(t, 0.0, 1.0, out=t)
        r = q - t[:, :, None] * T[:, 3:6]
        edge2 = np.einsum("mkj,mkj->mk", r, r).min(axis=1)
        # Distance to the supporting plane, valid where the projection falls inside.
        side = np.einsum("mkj,mkj->mk", q, T[:, 6:9])
        inside = (side >= 0.0).all(axis=1) & (S[:, 3] > 0.0)
        w = np.einsum("mj,mj->m", q[:, 0], T[:, 9])
        plane2 = w * w * S[:, 3]
        return np.where(inside, plane2, edge2)

    def box_squared_distances(self, points, tri):
        """Squared distances from points[k] to the bounding box of triangle tri[k]."""
        gap = np.maximum(self.lo[tri] - points, 0.0) + np.maximum(points - self.hi[tri], 0.0)
        return np.einsum("ij,ij->i", gap, gap)


class MeshDistance:
    """Exact unsigned Euclidean distance from points to a triangle soup.

    Args:
        vertices: (V, 3) vertex positions in meters.
        triangles: (F, 3) vertex indices, F >= 1.
        cell_size: grid cell edge in meters; None picks one from the mesh's size and count.
    """

    def __init__(
        self, vertices: npt.ArrayLike, triangles: npt.ArrayLike, cell_size: float | None = None
    ) -> None:
        vertices = np.asarray(vertices, dtype=np.float64)
        triangles = np.asarray(triangles, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
        if triangles.ndim != 2 or triangles.shape[1] != 3 or len(triangles) == 0:
            raise ValueError(f"triangles must have shape (F, 3) with F >= 1, got {triangles.shape}")
        if triangles.min() < 0 or triangles.max() >= len(vertices):
            raise ValueError("triangle indices out of range of the vertex array")
        if not np.all(np.isfinite(vertices)):
            raise ValueError("vertices contain NaN or inf")
        self.vertices = vertices
        self.triangles = triangles
        self._tri = _TriangleData(vertices, triangles)
        self._build_grid(cell_size)
        self._build_seeds()
        self._build_offsets()

    # ----------------------------------------------------------------------------------------
    # Set-up.

    def _build_grid(self, cell_size):
        lo = self._tri.lo.min(axis=0)
        hi = self._tri.hi.max(axis=0)
        extent = np.maximum(hi - lo, 1e-6)
        if cell_size is None:
            # Aim for a few triangle references per cell, measured on the mesh's surface
            # (area/cell^2), since a room's volume is mostly empty.
            area = float(self._tri.area.sum())
            cell_size = np.sqrt(max(area, 1e-12) * TARGET_TRIANGLES_PER_CELL / len(self.triangles))
            cell_size = max(cell_size, float(extent.max()) / 256.0)
        cell_size = float(cell_size)
        while np.prod(np.ceil(extent / cell_size) + 1) > MAX_GRID_CELLS:
            cell_size *= 1.25
        self.cell_size = cell_size
        self._origin = lo - 0.5 * cell_size * 1e-3  # Keep the top corner strictly inside.
        self._dims = np.floor((hi - self._origin) / cell_size).astype(np.int64) + 1
        nx, ny, nz = self._dims
        self._strides = np.array([ny * nz, nz, 1], dtype=np.int64)

        # Every triangle goes into every cell its bounding box touches.
        i0 = self._cell_of(self._tri.lo, clamp=True)
        i1 = self._cell_of(self._tri.hi, clamp=True)
        span = i1 - i0 + 1
        counts = span.prod(axis=1)
        owner, local = _ragged_arange(np.zeros(len(counts), np.int64), counts)
        sy, sz = span[owner, 1], span[owner, 2]
        dx, rest = np.divmod(local, sy * sz)
        dy, dz = np.divmod(rest, sz)
        cells = (i0[owner] + np.stack([dx, dy, dz], axis=1)) @ self._strides
        order = np.argsort(cells, kind="stable")
        self._cell_tris = owner[order]
        n_cells = int(np.prod(self._dims))
        self._cell_count = np.bincount(cells, minlength=n_cells).astype(np.int64)
        self._cell_start = np.cumsum(self._cell_count) - self._cell_count

    def _build_seeds(self):
        """Finds, for every cell, a nearby occupied cell by jump flooding.

        Jump flooding propagates the nearest known occupied cell (by centre distance) with
        steps halving from half the grid size down to one, then once more at step one. It is
        approximately Euclidean, which keeps the seed bound close to the true distance.
        """
        dims = tuple(int(d) for d in self._dims)
        occupied = (self._cell_count > 0).reshape(dims)
        index = np.indices(dims, dtype=np.int32)  # (3, nx, ny, nz) cell coordinates.
        seed = np.where(occupied[None], index, -1).astype(np.int32)
        dist2 = np.where(occupied, 0, np.iinfo(np.int64).max).astype(np.int64)
        directions = [
            (i, j, k)
            for i in (-1, 0, 1)
            for j in (-1, 0, 1)
            for k in (-1, 0, 1)
            if (i, j, k) != (0, 0, 0)
        ]
        step = 1 << max(int(np.ceil(np.log2(max(dims)))) - 1, 0)
        steps = []
        while step >= 1:
            steps.append(step)
            step //= 2
        for step in steps + [1]:
            for direction in directions:
                shift = [step * d for d in direction]
                if any(abs(s_) >= d for s_, d in zip(shift, dims)):
                    continue
                src = tuple(slice(max(-s_, 0), d - max(s_, 0)) for s_, d in zip(shift, dims))
                dst = tuple(slice(max(s_, 0), d - max(-s_, 0)) for s_, d in zip(shift, dims))
                cand = seed[(slice(None),) + src]
                valid = cand[0] >= 0
                here = index[(slice(None),) + dst]
                cand2 = ((here - cand).astype(np.int64) ** 2).sum(axis=0)
                target2 = dist2[dst]
                better = valid & (cand2 < target2)
                target2[better] = cand2[better]
                target_seed = seed[(slice(None),) + dst]
                target_seed[:, better] = cand[:, better]
        self._seed = np.moveaxis(seed, 0, -1).reshape(-1, 3).astype(np.int64) @ self._strides

    def _build_offsets(self):
        """Cell offsets sorted by a lower bound on the distance between the two cells."""
        reach = self._dims - 1
        while np.prod(2 * reach + 1) > MAX_OFFSET_TABLE:
            reach = np.maximum(reach * 3 // 4, 1)
        axes = [np.arange(-r, r + 1, dtype=np.int64) for r in reach]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        gap = np.maximum(np.abs(grid) - 1, 0) * self.cell_size
        lower = np.sqrt((gap * gap).sum(axis=1))
        order = np.argsort(lower, kind="stable")
        self._offsets = grid[order]
        self._offset_lower = lower[order]
        # Beyond this radius the table may miss cells: such points use brute force.
        self._offset_reach = float(np.min(reach)) * self.cell_size

    def _cell_of(self, points, clamp):
        cell = np.floor((points - self._origin) / self.cell_size).astype(np.int64)
        return np.clip(cell, 0, self._dims - 1) if clamp else cell

    # ----------------------------------------------------------------------------------------
    # Queries.

    def distance(self, points: npt.ArrayLike) -> np.ndarray:
        """Unsigned distance from each point to the nearest triangle.

        Args:
            points: (N, 3) or (3,) positions in meters.

        Returns:
            (N,) float64 distances in meters ((1,) for a single point).
        """
        points = np.asarray(points, dtype=np.float64)
        if points.shape == (3,):
            points = points[None]
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3) or (3,), got {points.shape}")
        if not np.all(np.isfinite(points)):
            raise ValueError("points contain NaN or inf")
        out = np.empty(len(points), dtype=np.float64)
        for start in range(0, len(points), QUERY_CHUNK):
            chunk = points[start : start + QUERY_CHUNK]
            out[start : start + len(chunk)] = np.sqrt(self._squared_distance_chunk(chunk))
        return out

    def squared_distances_to_triangles(
        self, points: npt.ArrayLike, tri: npt.ArrayLike
    ) -> np.ndarray:
        """Exact squared distances between points[k] and triangle index tri[k] (paired)."""
        return self._tri.squared_distances(
            np.asarray(points, dtype=np.float64), np.asarray(tri, dtype=np.int64)
        )

    @property
    def triangle_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): each triangle's axis-aligned bounding box, (F, 3) arrays in meters."""
        return self._tri.lo, self._tri.hi

    def brute_force_distance(self, points: npt.ArrayLike) -> np.ndarray:
        """Reference answer: the distance to every triangle (slow; for tests and far points)."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        return np.sqrt(self._brute_force_squared(points))

    def _squared_distance_chunk(self, points):
        n = len(points)
        cell = self._cell_of(points, clamp=False)
        home = np.clip(cell, 0, self._dims - 1) @ self._strides

        # Stage 2: an upper bound from the seed cell's triangles.
        seed = self._seed[home]
        owner, slot = _ragged_arange(self._cell_start[seed], self._cell_count[seed])
        tri = self._cell_tris[slot]
        upper2 = _segment_min(self._tri.squared_distances(points[owner], tri), owner, n, np.inf)
        upper = np.sqrt(upper2)

        # Points whose search sphere outruns the offset table take the brute-force path.
        far = upper >= self._offset_reach
        best2 = upper2.copy()
        if far.any():
            best2[far] = self._brute_force_squared(points[far], upper2[far])
        near = np.flatnonzero(~far)
        if len(near) == 0:
            return best2

        # Stage 3: the cells within the upper bound, nearest first.
        k = np.searchsorted(self._offset_lower, upper[near], side="right")
        owner, slot = _ragged_arange(np.zeros(len(near), np.int64), k)
        owner = near[owner]
        cells = cell[owner] + self._offsets[slot]
        ok = ((cells >= 0) & (cells < self._dims)).all(axis=1)
        owner, cells = owner[ok], cells[ok]
        flat = cells @ self._strides
        ok = self._cell_count[flat] > 0
        owner, cells, flat = owner[ok], cells[ok], flat[ok]
        # Exact point-to-cell-box distance: the table's bound assumed the worst place in the cell.
        box_lo = self._origin + cells * self.cell_size
        gap = np.maximum(box_lo - points[owner], 0.0)
        gap += np.maximum(points[owner] - (box_lo + self.cell_size), 0.0)
        box2 = np.einsum("ij,ij->i", gap, gap)
        ok = box2 <= upper2[owner]
        owner, flat, box2 = owner[ok], flat[ok], box2[ok]

        # 3a: the few nearest occupied cells tighten the bound (the seed's can be loose when
        # a big empty region separates the point from a finely tessellated surface).
        order = np.lexsort((box2, owner))
        owner, flat, box2 = owner[order], flat[order], box2[order]
        first = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
        rank = np.arange(len(owner)) - np.repeat(first, np.diff(np.r_[first, len(owner)]))
        nearest = rank < NEAREST_CELLS
        best2 = np.minimum(best2, self._cells_min2(points, owner[nearest], flat[nearest], best2, n))
        # 3b: every other cell that can still hold something nearer.
        rest = ~nearest & (box2 <= best2[owner])
        return np.minimum(best2, self._cells_min2(points, owner[rest], flat[rest], best2, n))

    def _cells_min2(self, points, owner, flat, bound2, n):
        """Per point, the least squared distance to the triangles of its cells (owner sorted)."""
        pair_owner, slot = _ragged_arange(self._cell_start[flat], self._cell_count[flat])
        owner = owner[pair_owner]
        tri = self._cell_tris[slot]
        ok = self._tri.box_squared_distances(points[owner], tri) <= bound2[owner]
        owner, tri = owner[ok], tri[ok]
        return _segment_min(self._tri.squared_distances(points[owner], tri), owner, n, np.inf)

    def _brute_force_squared(self, points, upper2=None):
        """Exact squared distances by culling all triangles by their boxes, one point at a time."""
        out = np.empty(len(points), dtype=np.float64)
        all_tris = np.arange(len(self.triangles))
        for i, p in enumerate(points):
            rep = np.broadcast_to(p, (len(all_tris), 3))
            box2 = self._tri.box_squared_distances(rep, all_tris)
            # Any vertex of the nearest-box triangle bounds the answer from above.
            bound = np.min(np.sum((self._tri.packed[np.argmin(box2), 0:3] - p) ** 2, axis=1))
            if upper2 is not None:
                bound = min(bound, upper2[i])
            candidates = np.flatnonzero(box2 <= bound)
            d2 = self._tri.squared_distances(rep[: len(candidates)], candidates)
            out[i] = min(float(d2.min()) if len(d2) else np.inf, bound)
        return out
