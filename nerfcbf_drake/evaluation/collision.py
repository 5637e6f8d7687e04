"""Swept-path collision: the one definition of "the robot collided" that every metric uses.

The robot is a sphere of radius `plants.BODY_RADIUS` around its logged position. Between two
consecutive logged states it is taken to move along the straight segment joining them, and it
*collides* when the sphere swept along any such segment (a capsule) touches the room mesh:
the distance from some segment to the mesh is <= the radius. Checking only the logged ticks
would miss a fast robot that tunnels through a thin wall or pole between two ticks.

The segment-to-mesh distance is exact (up to floating point):

  * a cheap Lipschitz bound first: the distance to the mesh is 1-Lipschitz, so on a segment of
    length L whose end points are d_a and d_b from the mesh, every point is at least
    (d_a + d_b - L) / 2 away. Segments whose bound already clears the threshold are done;
  * the rest get the exact segment-triangle distance against every triangle whose bounding box
    lies near the segment's: zero if the segment crosses the triangle, else the least of the
    end points' point-triangle distances and the segment's distances to the three edges (for
    two disjoint convex sets one of the nearest points lies on a boundary feature).

A robot whose body is several spheres (the quadrotor's hub and rotors) is checked the same way,
each sphere along the path of its centre through the body poses sampled at 100 Hz by a
ground-truth system (`swept_body_check`; `metrics.BodyTrajectory`): its plant moves
continuously, not only at the ticks.

The plants move along arcs when they turn (constant body velocity and yaw rate over a step);
the chord differs from the arc by its sagitta, L * yaw_rate * dt / 8 (5 mm at 2 m/s and
2 rad/s over 0.1 s), well inside the body's radius; the definition here is the chord.
"""

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.scenes.mesh_distance import MeshDistance
from nerfcbf_drake.scenes.scene import Scene

PAIR_CHUNK = 20_000  # (segment, triangle) pairs per vectorised batch.
PARALLEL_EPS = 1e-12  # Relative threshold below which two directions count as parallel.


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...j,...j->...", a, b)


def segment_segment_distances(
    p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray
) -> np.ndarray:
    """Exact distances between paired segments p0[k]p1[k] and q0[k]q1[k] (Ericson 5.1.9).

    Degenerate segments (points) are handled; all arrays are (M, 3).
    """
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = _dot(d1, d1), _dot(d2, d2), _dot(d2, r)
    c, b = _dot(d1, r), _dot(d1, d2)
    denom = a * e - b * b
    scale = np.maximum(a * e, 1e-300)
    safe_a = np.where(a > 0.0, a, 1.0)
    safe_e = np.where(e > 0.0, e, 1.0)
    # Closest point of the infinite lines, clamped to the first segment (0 when parallel).
    s = np.where(
        denom > PARALLEL_EPS * scale, (b * f - c * e) / np.where(denom != 0, denom, 1.0), 0.0
    )
    s = np.clip(s, 0.0, 1.0)
    t = np.where(e > 0.0, (b * s + f) / safe_e, 0.0)
    # Clamp t and recompute s for the clamped t.
    low, high = t < 0.0, t > 1.0
    t = np.clip(t, 0.0, 1.0)
    s = np.where(low, np.clip(-c / safe_a, 0.0, 1.0), s)
    s = np.where(high, np.clip((b - c) / safe_a, 0.0, 1.0), s)
    s = np.where(a > 0.0, s, 0.0)
    diff = (p0 + s[:, None] * d1) - (q0 + t[:, None] * d2)
    return np.sqrt(_dot(diff, diff))


def _segments_cross_triangles(
    p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """True where segment p0p1 passes through the interior of triangle abc (paired, (M, 3))."""
    n = np.cross(b - a, c - a)
    sa, sb = _dot(n, p0 - a), _dot(n, p1 - a)
    straddle = (sa * sb <= 0.0) & (sa != sb)
    t = np.where(straddle, sa / np.where(sa != sb, sa - sb, 1.0), 0.0)
    x = p0 + t[:, None] * (p1 - p0)
    inside = np.ones(len(p0), dtype=bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= _dot(np.cross(v - u, x - u), n) >= 0.0
    return straddle & inside & (_dot(n, n) > 0.0)


def segment_triangle_distances(
    mesh: MeshDistance, p0: np.ndarray, p1: np.ndarray, tri: np.ndarray
) -> np.ndarray:
    """Exact distances between segments p0[k]p1[k] and triangles tri[k] of `mesh` (paired)."""
    verts = mesh.vertices[mesh.triangles[tri]]  # (M, 3, 3).
    a, b, c = verts[:, 0], verts[:, 1], verts[:, 2]
    best2 = np.minimum(
        mesh.squared_distances_to_triangles(p0, tri), mesh.squared_distances_to_triangles(p1, tri)
    )
    best = np.sqrt(best2)
    for u, v in ((a, b), (b, c), (c, a)):
        best = np.minimum(best, segment_segment_distances(p0, p1, u, v))
    return np.where(_segments_cross_triangles(p0, p1, a, b, c), 0.0, best)


def segment_mesh_distances(
    mesh: MeshDistance, p0: npt.ArrayLike, p1: npt.ArrayLike, cutoff: npt.ArrayLike = np.inf
) -> np.ndarray:
    """Distance from each segment p0[k]p1[k] to `mesh`, exact where it is below `cutoff`.

    A segment farther than `cutoff` gets some value >= `cutoff` (an upper bound from its ends).
    Args:
        mesh: a `MeshDistance`.
        p0, p1: (K, 3) segment end points, meters.
        cutoff: scalar or (K,); meters.
    """
    p0 = np.atleast_2d(np.asarray(p0, dtype=np.float64))
    p1 = np.atleast_2d(np.asarray(p1, dtype=np.float64))
    d0, d1 = mesh.distance(p0), mesh.distance(p1)
    end = np.minimum(d0, d1)
    out = end.copy()
    length = np.linalg.norm(p1 - p0, axis=1)
    lower = 0.5 * (d0 + d1 - length)  # The Lipschitz bound on the segment's distance.
    cutoff = np.broadcast_to(np.asarray(cutoff, dtype=np.float64), end.shape)
    todo = np.flatnonzero((lower < np.minimum(cutoff, end)) & (length > 0.0))
    if len(todo) == 0:
        return out
    lo_box, hi_box = mesh.triangle_bounds
    for k in todo:
        # Triangles whose box is within the best-so-far distance of the segment's box.
        reach = min(end[k], cutoff[k])
        seg_lo = np.minimum(p0[k], p1[k]) - reach
        seg_hi = np.maximum(p0[k], p1[k]) + reach
        near = np.flatnonzero(np.all((lo_box <= seg_hi) & (hi_box >= seg_lo), axis=1))
        for start in range(0, len(near), PAIR_CHUNK):
            tri = near[start : start + PAIR_CHUNK]
            rep0 = np.broadcast_to(p0[k], (len(tri), 3))
            rep1 = np.broadcast_to(p1[k], (len(tri), 3))
            d = segment_triangle_distances(mesh, rep0, rep1, tri)
            out[k] = min(out[k], float(d.min()))
    return out


@dataclass
class SweptCheck:
    """The swept-path verdict of one run.

    Attributes:
        collided: the swept body touched the mesh (clearance <= 0 somewhere on the path).
        min_clearance: least distance from the swept path to the mesh minus the radius, meters
            (exact; negative means penetration of the sphere, 0 - radius means the centre
            crossed a surface).
        first_collision_index: first logged state k whose segment k -> k+1 (or the state itself
            for a one-state log) collides; -1 if none.
        tick_min_clearance: least clearance at the logged states alone, meters.
    """

    collided: bool
    min_clearance: float
    first_collision_index: int
    tick_min_clearance: float


def swept_check(
    mesh: MeshDistance, positions: npt.ArrayLike, radius: float = BODY_RADIUS
) -> SweptCheck:
    """Checks the body sphere swept along the polyline through `positions` ((N, 3), N >= 1)."""
    positions = np.atleast_2d(np.asarray(positions, dtype=np.float64))
    if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) == 0:
        raise ValueError(f"positions must have shape (N, 3) with N >= 1, got {positions.shape}")
    ticks = mesh.distance(positions)
    tick_min = float(ticks.min())
    if len(positions) == 1:
        hit = tick_min <= radius
        return SweptCheck(bool(hit), tick_min - radius, 0 if hit else -1, tick_min - radius)
    # Exact wherever a segment could hold the path's minimum or a collision.
    segment = segment_mesh_distances(
        mesh, positions[:-1], positions[1:], cutoff=max(tick_min, radius) + 1e-9
    )
    hits = np.flatnonzero(segment <= radius)
    return SweptCheck(
        collided=bool(len(hits)),
        min_clearance=float(segment.min()) - radius,
        first_collision_index=int(hits[0]) if len(hits) else -1,
        tick_min_clearance=tick_min - radius,
    )


def swept_body_check(
    mesh: MeshDistance,
    X_WB: npt.ArrayLike,
    spheres: Sequence[tuple[Sequence[float], float]],
) -> SweptCheck:
    """`swept_check` of a body of spheres along sampled poses: each sphere (centre in the body
    frame, radius) swept along the polyline of its centre through the poses X_WB ((N, 4, 4),
    N >= 1, sampled finely enough that a chord stands for the path between samples); the
    body collides when any sphere does, its clearance is the least over the spheres, its
    first collision the earliest."""
    X = np.asarray(X_WB, dtype=np.float64).reshape(-1, 4, 4)
    if not spheres:
        raise ValueError("a collision body needs at least one sphere")
    checks = []
    for centre, radius in spheres:
        c = np.asarray(centre, dtype=np.float64)
        checks.append(swept_check(mesh, X[:, :3, :3] @ c + X[:, :3, 3], float(radius)))
    hits = [c.first_collision_index for c in checks if c.collided]
    return SweptCheck(
        collided=bool(hits),
        min_clearance=min(c.min_clearance for c in checks),
        first_collision_index=min(hits) if hits else -1,
        tick_min_clearance=min(c.tick_min_clearance for c in checks),
    )


def surface_crossings(mesh: MeshDistance, positions: npt.ArrayLike) -> np.ndarray:
    """True for each segment positions[k] -> positions[k+1] whose straight path passes through
    a mesh triangle: the robot's centre went through a surface between two logged states (one
    way to collide, which the swept check counts too; reports show it apart because after it
    the true depth can read the far range, nothing in view).

    Args:
        mesh: a `MeshDistance`.
        positions: (N, 3) logged positions, N >= 1.

    Returns:
        (N - 1,) bool.
    """
    positions = np.atleast_2d(np.asarray(positions, dtype=np.float64))
    if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) == 0:
        raise ValueError(f"positions must have shape (N, 3) with N >= 1, got {positions.shape}")
    p0, p1 = positions[:-1], positions[1:]
    out = np.zeros(len(p0), dtype=bool)
    lo_box, hi_box = mesh.triangle_bounds
    seg_lo, seg_hi = np.minimum(p0, p1), np.maximum(p0, p1)
    for k in np.flatnonzero(np.any(p0 != p1, axis=1)):
        # Only triangles whose bounding box meets the segment's can be crossed.
        near = np.flatnonzero(np.all((lo_box <= seg_hi[k]) & (hi_box >= seg_lo[k]), axis=1))
        if len(near) == 0:
            continue
        verts = mesh.vertices[mesh.triangles[near]]
        rep0 = np.broadcast_to(p0[k], (len(near), 3))
        rep1 = np.broadcast_to(p1[k], (len(near), 3))
        out[k] = bool(
            np.any(_segments_cross_triangles(rep0, rep1, verts[:, 0], verts[:, 1], verts[:, 2]))
        )
    return out


def scene_distance(scene: Scene) -> MeshDistance:
    """The `MeshDistance` of a `scene.Scene`, built on first use and kept in `scene.extra`, so
    every episode of a loaded scene (the evaluator, the start-pose check) shares one."""
    if "mesh_distance" not in scene.extra:
        scene.extra["mesh_distance"] = MeshDistance(scene.vertices, scene.triangles)
    return scene.extra["mesh_distance"]
