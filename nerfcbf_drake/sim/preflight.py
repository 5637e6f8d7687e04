"""Checks made before an episode is built: is the start pose in the room's free space?

`start_pose_problem(scene, pose)` says, in one line, why a start pose is unusable, or returns
None. By ground truth (the scene's triangles), never the map:

  * not four finite numbers;
  * outside the scene's bounding box (below the floor, beyond a wall; above a flat or low
    scene, up to 2 * START_HEIGHT over its floor counts as inside);
  * the body sphere touches or cuts a surface (true clearance <= 0, `MeshDistance`);
  * enclosed by surfaces seen from behind, or open to the void: of START_RAYS rays cast from
    the centre, most leave the scene without a hit or first hit the back of a triangle. That
    is a start inside furniture (a closed sofa, a shelf) or outside a closed room. It relies on
    the triangles facing the room (CCW seen from the free side, as Room1's do); a scene whose
    own default start pose fails it has no usable winding, and the test is skipped there.

`check_start_pose` raises `UserError` with that line, or only logs it as a WARNING when the
run allows unsafe starts (`--allow-unsafe-start`, config key `allow_unsafe_start`).
"""

import logging
from typing import Optional

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.evaluation.collision import scene_distance
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.scenes.mesh_distance import MeshDistance
from nerfcbf_drake.scenes.scene import START_HEIGHT, Scene, default_start_pose

START_RAYS = 64  # rays cast from a start pose (a Fibonacci sphere: even directions).
TRIANGLE_CHUNK = 4096  # triangles per block of the ray cast (~6 MB per (ray, triangle) array).
ENCLOSED_FRACTION = 0.5  # more than this share of rays escaping or seeing back faces: enclosed.

_log = logging.getLogger(__name__)


def sphere_directions(n: int = START_RAYS) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5.0**0.5) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def first_hits(
    vertices: np.ndarray,
    triangles: np.ndarray,
    origin: np.ndarray,
    directions: npt.ArrayLike,
    chunk: int = TRIANGLE_CHUNK,
) -> tuple[np.ndarray, np.ndarray]:
    """For rays from `origin`: (distance to the first triangle hit, inf for none; whether that
    triangle is seen from its back, i.e. its CCW normal points along the ray).

    Moller-Trumbore over all (ray, triangle) pairs, `chunk` triangles at a time (bounded
    memory for scans with millions of triangles)."""
    directions = np.asarray(directions, dtype=np.float64)
    best = np.full(len(directions), np.inf)
    back = np.zeros(len(directions), dtype=bool)
    for first in range(0, len(triangles), chunk):
        tri = triangles[first : first + chunk]
        v0, v1, v2 = (vertices[tri[:, i]] for i in range(3))
        e1, e2 = v1 - v0, v2 - v0
        p = np.cross(directions[:, None, :], e2[None])  # (R, F, 3)
        det = np.einsum("rfk,fk->rf", p, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = origin - v0
            u = np.einsum("fk,rfk->rf", s, p) * inv
            q = np.cross(s, e1)
            v = np.einsum("rk,fk->rf", directions, q) * inv
            t = np.einsum("fk,fk->f", e2, q)[None] * inv
        hit = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        t = np.where(hit, t, np.inf)
        nearest = np.argmin(t, axis=1)
        t_near = t[np.arange(len(directions)), nearest]
        closer = t_near < best
        normals = np.cross(e1, e2)[nearest]
        facing_away = np.einsum("rk,rk->r", normals, directions) > 0
        best = np.where(closer, t_near, best)
        back = np.where(closer, facing_away, back)
    return best, back & np.isfinite(best)


def enclosed_fraction(scene: Scene, position: npt.ArrayLike) -> float:
    """Share of START_RAYS rays from `position` that escape the scene or see a back face."""
    distance, back = first_hits(
        scene.vertices, scene.triangles, np.asarray(position, float), sphere_directions()
    )
    return float(np.mean(~np.isfinite(distance) | back))


def start_pose_problem(
    scene: Scene,
    pose: npt.ArrayLike,
    body_radius: float = BODY_RADIUS,
    distance: Optional[MeshDistance] = None,
) -> Optional[str]:
    """Why `pose` = (x, y, z, yaw) is no place to start in `scene`, in one line; None if it is.

    Args:
        scene: the `scene.Scene`.
        pose: the start pose.
        body_radius: the robot body's radius (a sphere around the camera centre).
        distance: a `MeshDistance` of the scene, to reuse one already built.
    """
    pose = np.asarray(pose, dtype=np.float64).ravel()
    if pose.shape != (4,) or not np.all(np.isfinite(pose)):
        return f"start pose {pose.tolist()} must be four finite numbers [x, y, z, yaw]"
    position = pose[:3]
    lo, hi = scene.bounds
    where = "[" + ", ".join(f"{v:.6g}" for v in position) + "]"
    if position[2] < lo[2]:
        return (
            f"start pose {where} is below the floor of scene '{scene.name}' (its lowest "
            f"point is z = {lo[2]:.3f} m)"
        )
    # Above a flat or low scene (a ground plane) is inside it up to twice the default start
    # height: there is nothing above its floor to bound it.
    top = max(hi[2], lo[2] + 2.0 * START_HEIGHT)
    if np.any(position < lo) or np.any(position[:2] > hi[:2]) or position[2] > top:
        return (
            f"start pose {where} is outside scene '{scene.name}' (bounds "
            f"{np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} m)"
        )
    distance = distance or scene_distance(scene)
    clearance = float(distance.distance(position)[0]) - body_radius
    if clearance <= 0.0:
        return (
            f"start pose {where} puts the robot's body (radius {body_radius} m) into a "
            f"surface of scene '{scene.name}' (true clearance {clearance:.3f} m)"
        )
    share = enclosed_fraction(scene, position)
    if share > ENCLOSED_FRACTION and _winding_usable(scene):
        return (
            f"start pose {where} is inside an object or outside the room of scene "
            f"'{scene.name}' ({share:.0%} of rays from it leave the scene or hit the back "
            f"of a surface)"
        )
    return None


def _winding_usable(scene: Scene) -> bool:
    """Whether the scene's triangles face its free space: its default start pose looks free."""
    if "winding_usable" not in scene.extra:
        default = default_start_pose(scene)
        scene.extra["winding_usable"] = enclosed_fraction(scene, default[:3]) <= ENCLOSED_FRACTION
        if not scene.extra["winding_usable"]:
            _log.info(
                "scene '%s': triangles do not face its free space; start poses are "
                "checked by bounds and clearance only",
                scene.name,
            )
    return scene.extra["winding_usable"]


def check_start_pose(
    scene: Scene, pose: npt.ArrayLike, allow_unsafe: bool = False, body_radius: float = BODY_RADIUS
) -> Optional[str]:
    """Raises `UserError` when `pose` is no place to start (see `start_pose_problem`); with
    `allow_unsafe`, logs the problem as a WARNING instead. Returns the problem or None."""
    problem = start_pose_problem(scene, pose, body_radius)
    if problem is None:
        return None
    if not allow_unsafe:
        raise UserError(f"{problem}; choose another --start (or pass --allow-unsafe-start)")
    _log.warning("%s; starting anyway (--allow-unsafe-start)", problem)
    return problem
