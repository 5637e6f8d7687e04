"""Exploration scans: camera poses planned from a scene's free space, rendered with Drake.

The scan explores from the robot's start (the scene's default start pose) the way a person
steering it would: `nerfcbf_drake.scenes.free_space.FreeSpace` flood-fills the connected free plane
at the robot's height (true clearance >= body radius + `reach_margin`) out to `scan_radius`
(default: the scene's diagonal, at most DEFAULT_MAX_SCAN_RADIUS). Viewpoints sit on a regular
grid over the disc of that radius, at a few heights within `height_band` of the start and
yaws (plus pitched views for the floor and ceiling), each at least `clearance` from every
triangle, in a 6-connected part of that grid holding a viewpoint at the robot's height over
the reached free space (so views above furniture stay, a closed cabinet's inside does not).
Planning measures distances only where the fill reaches and within the radius, so its cost
grows with the explored area, not with the bounding box (a 125 m monastery plans its 15 m
neighbourhood in seconds). Ground-truth
geometry is used only to plan where the camera may go; the map itself is trained from the
rendered images alone.

`ScanConfig.exclude_boxes` leaves regions out of a scan, as if the robot had never looked
there: every pixel whose ray (from the camera to its measured surface, or on for ever where
there is no return) enters an excluded box is delivered as "no data" (`exclude_pixels`), so
neither the region's surfaces, nor its free interior, nor what lies behind it along those rays
is observed, fused or trained.
"""

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, List, Optional, Sequence

import numpy as np
import numpy.typing as npt
from scipy import ndimage
from tqdm import tqdm

from nerfcbf_drake.scenes.free_space import FreeSpace
from nerfcbf_drake.scenes.mesh_distance import MeshDistance
from nerfcbf_drake.sensing.camera import R_BC, PinholeCameraConfig

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.scenes.scene import Scene
    from nerfcbf_drake.sensing.drake_render import SceneRenderer

DEFAULT_MAX_SCAN_RADIUS = 15.0  # meters; the default scan radius is the diagonal, up to this.
PLAN_CHUNK = 4096  # Viewpoints measured per progress update.


@dataclass
class ExcludeBox:
    """A world-frame box left out of a scan: centre, edge lengths (m), yaw about z (rad)."""

    center: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    size: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    yaw: float = 0.0

    def check(self) -> None:
        """Raises ValueError naming the bad value (3 finite centre coordinates, 3 sizes > 0,
        a finite yaw)."""
        center = list(self.center)
        size = list(self.size)
        if len(center) != 3 or not all(math.isfinite(float(v)) for v in center):
            raise ValueError(f"exclude box center must be 3 finite numbers, got {center}")
        if len(size) != 3 or not all(math.isfinite(float(v)) and float(v) > 0 for v in size):
            raise ValueError(f"exclude box size must be 3 finite numbers > 0, got {size}")
        if not math.isfinite(float(self.yaw)):
            raise ValueError(f"exclude box yaw must be finite, got {self.yaw}")

    def rotation(self) -> np.ndarray:
        """R_BW (3, 3): world vectors into the box frame."""
        return _rotation_z(self.yaw).T

    def to_local(self, points: npt.ArrayLike) -> np.ndarray:
        """World points (..., 3) -> the box frame (centre at 0, axes along its edges)."""
        p = np.asarray(points, np.float64) - np.asarray(self.center, np.float64)
        return p @ self.rotation().T

    def contains(self, points: npt.ArrayLike) -> np.ndarray:
        """Whether world points (..., 3) lie inside the (closed) box."""
        half = 0.5 * np.asarray(self.size, np.float64)
        return np.all(np.abs(self.to_local(points)) <= half, axis=-1)


@dataclass
class ScanConfig:
    """Where the scan camera goes."""

    spacing: float = 0.45  # meters between grid viewpoints.
    clearance: float = 0.3  # meters; minimum distance from any triangle.
    n_heights: int = 2  # camera heights spread over the free vertical range.
    n_yaws: int = 8  # yaw angles per viewpoint.
    pitch: float = 0.5  # radians; magnitude of the extra pitched views (floor / ceiling).
    pitched_fraction: float = 0.35  # fraction of viewpoints that also get pitched views.
    height_margin: float = 0.35  # meters kept from floor and ceiling.
    scan_radius: float = 0.0  # meters from the start explored; 0: min(diagonal, 15 m).
    height_band: float = 1.5  # meters above / below the start height that viewpoints span.
    reach_spacing: float = 0.1  # meters between the cells of the reachability flood fill.
    reach_margin: float = 0.05  # meters of true clearance (beyond the body) the fill keeps.
    # Frames at most (0: no cap; the map build sets one from its memory budget). Over it,
    # the viewpoint grid is replanned coarser (same heights, yaws and pitched share), so the
    # frames still spread evenly over the explored region.
    max_frames: int = 0
    width: int = 240  # scan image size; twice the CBF camera for detail.
    height: int = 136
    fx: float = 120.0
    # Regions the scan never sees (rays entering them give no data; `exclude_pixels`).
    exclude_boxes: List[ExcludeBox] = field(default_factory=list)


def scan_camera_config(config: Optional["ScanConfig"] = None) -> PinholeCameraConfig:
    """The camera used for exploration scans (same field of view as the CBF camera)."""
    c = config or ScanConfig()
    return PinholeCameraConfig(
        width=c.width,
        height=c.height,
        fx=c.fx,
        fy=c.fx,
        cx=c.width / 2 - 0.05,
        cy=c.height / 2 - 0.05,
    )


def point_triangle_distance(
    points: npt.ArrayLike, vertices: npt.ArrayLike, triangles: npt.ArrayLike
) -> np.ndarray:
    """Euclidean distance (P,) from points (P, 3) to the nearest triangle of a mesh."""
    return MeshDistance(vertices, triangles).distance(np.asarray(points, np.float64))


def default_scan_radius(scene: "Scene") -> float:
    """The default exploration radius: the scene's diagonal, at most DEFAULT_MAX_SCAN_RADIUS."""
    lo, hi = scene.bounds
    diagonal = float(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))
    return min(diagonal, DEFAULT_MAX_SCAN_RADIUS)


def scan_radius(scene: "Scene", config: Optional[ScanConfig] = None) -> float:
    """The radius a scan explores: `config.scan_radius`, or the default when it is 0."""
    c = config or ScanConfig()
    if c.scan_radius < 0 or not np.isfinite(c.scan_radius):
        raise ValueError(
            f"scan_radius must be a finite number >= 0 (0: default), got {c.scan_radius}"
        )
    return float(c.scan_radius) or default_scan_radius(scene)


def scan_start(scene: "Scene") -> np.ndarray:
    """Where the exploration starts: the scene's default start pose [x, y, z, yaw]."""
    from nerfcbf_drake.scenes.scene import default_start_pose

    return np.asarray(default_start_pose(scene), dtype=np.float64)


def reachable_free_space(
    scene: "Scene",
    config: Optional[ScanConfig] = None,
    start: Optional[npt.ArrayLike] = None,
    mesh_distance: Optional[MeshDistance] = None,
    progress: bool = False,
) -> FreeSpace:
    """The `FreeSpace` the scan explores: flood-filled from `start` out to the scan radius."""
    c = config or ScanConfig()
    start = scan_start(scene) if start is None else np.asarray(start, dtype=np.float64)
    mesh = mesh_distance or MeshDistance(scene.vertices, scene.triangles)
    radius = scan_radius(scene, c)
    with tqdm(
        desc="scan plan: flood fill",
        unit=" cells",
        disable=not progress,
        total=int(np.pi * (radius / c.reach_spacing) ** 2),
    ) as bar:
        reach = FreeSpace(
            scene, mesh, start, c.reach_margin, spacing=c.reach_spacing, radius=radius, progress=bar
        )
        bar.total = bar.n  # The disc was an upper bound; the fill stopped where it stopped.
        bar.refresh()
    return reach


def plan_viewpoints(
    scene: "Scene",
    config: Optional[ScanConfig] = None,
    extra_heights: npt.ArrayLike = (),
    start: Optional[npt.ArrayLike] = None,
    progress: bool = False,
    reach: Optional[FreeSpace] = None,
) -> np.ndarray:
    """Free-space viewpoints (M, 3) for a scene, explored from the robot's start.

    Args:
        scene: Scene.
        config: ScanConfig.
        extra_heights: camera heights (m) scanned in addition to the evenly spread ones
            (e.g. the robot's own height, where the map must be best).
        start: [x, y, z, ...] the exploration starts from (default: the scene's start pose).
        progress: show tqdm progress bars.
        reach: the `reachable_free_space` from `start` if already filled (replanning).
    """
    c = config or ScanConfig()
    start = scan_start(scene) if start is None else np.asarray(start, dtype=np.float64)
    mesh = MeshDistance(scene.vertices, scene.triangles)
    if reach is None:
        reach = reachable_free_space(scene, c, start, mesh, progress)
    radius = reach.radius
    lo, hi = scene.bounds
    xs = np.arange(lo[0] + c.clearance, hi[0] - c.clearance + 1e-9, c.spacing)
    ys = np.arange(lo[1] + c.clearance, hi[1] - c.clearance + 1e-9, c.spacing)
    xs = xs[np.abs(xs - start[0]) <= radius]
    ys = ys[np.abs(ys - start[1]) <= radius]
    z_lo = max(lo[2] + c.height_margin, start[2] - c.height_band)
    # Below a ceiling; over a scene whose top is below the start (a ground plane, low
    # objects) nothing bounds the views but the band.
    top = hi[2] - c.height_margin if hi[2] - c.height_margin >= start[2] else np.inf
    z_hi = min(top, start[2] + c.height_band)
    zs = (
        np.linspace(z_lo, z_hi, c.n_heights) if c.n_heights > 1 else np.array([0.5 * (z_lo + z_hi)])
    )
    zs = np.unique(np.concatenate([zs, np.asarray(extra_heights, np.float64)]))
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    # Columns within the radius only: the cost grows with the explored disc, not the box.
    cols = np.argwhere(np.hypot(gx - start[0], gy - start[1]) <= radius)
    points = np.stack(
        [
            np.repeat(xs[cols[:, 0]], len(zs)),
            np.repeat(ys[cols[:, 1]], len(zs)),
            np.tile(zs, len(cols)),
        ],
        axis=1,
    )
    dist = np.zeros(len(points))
    with tqdm(total=len(points), desc="scan plan: viewpoints", disable=not progress) as bar:
        for k in range(0, len(points), PLAN_CHUNK):
            dist[k : k + PLAN_CHUNK] = mesh.distance(points[k : k + PLAN_CHUNK])
            bar.update(len(dist[k : k + PLAN_CHUNK]))
    free = np.zeros((len(xs), len(ys), len(zs)), dtype=bool)
    free[cols[:, 0], cols[:, 1]] = (dist >= c.clearance).reshape(len(cols), len(zs))
    # Keep the 6-connected parts of the viewpoint grid that hold a viewpoint at the robot's
    # height over the reached free space (views above furniture stay; a closed cabinet's or
    # another building's inside does not).
    labels, _ = ndimage.label(free)
    level = int(np.argmin(np.abs(zs - start[2])))
    reached = reach.contains(np.stack([gx.ravel(), gy.ravel()], axis=1)).reshape(gx.shape)
    keep = np.unique(labels[:, :, level][free[:, :, level] & reached])
    mask = np.isin(labels, keep[keep > 0])
    if not mask.any():
        raise ValueError(
            f"no viewpoint of scene '{scene.name}' within {radius:.1f} m of the "
            f"start has {c.clearance} m clearance and reaches the start"
        )
    grid = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1)
    return grid[mask]


def _rotation_z(yaw: float) -> np.ndarray:
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])


def _rotation_y(pitch: float) -> np.ndarray:
    cp, sp = np.cos(pitch), np.sin(pitch)
    return np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])


def camera_pose(position: npt.ArrayLike, yaw: float, pitch: float = 0.0) -> np.ndarray:
    """X_WC (4, 4) for a body at `position` with yaw and pitch (positive pitch looks down)."""
    X = np.eye(4)
    X[:3, :3] = _rotation_z(yaw) @ _rotation_y(pitch) @ R_BC.matrix()
    X[:3, 3] = position
    return X


def plan_scan_poses(
    scene: "Scene",
    config: Optional[ScanConfig] = None,
    seed: int = 0,
    extra_heights: npt.ArrayLike = (),
    start: Optional[npt.ArrayLike] = None,
    progress: bool = False,
) -> np.ndarray:
    """Camera poses X_WC (N, 4, 4) covering the explored free space (see plan_viewpoints).

    With `config.max_frames`, a plan over the budget is replanned on a coarser viewpoint grid
    (spacing x sqrt(frames / budget), repeated until it fits), reusing the flood fill.
    """
    c = config or ScanConfig()
    if c.max_frames < 0:
        raise ValueError(f"max_frames must be >= 0 (0: no cap), got {c.max_frames}")
    start = scan_start(scene) if start is None else np.asarray(start, dtype=np.float64)
    reach = reachable_free_space(scene, c, start, progress=progress)
    poses = _poses_at(plan_viewpoints(scene, c, extra_heights, start, progress, reach), c, seed)
    spacing = c.spacing
    while c.max_frames and len(poses) > c.max_frames:
        spacing *= 1.02 * np.sqrt(len(poses) / c.max_frames)
        coarse = dataclasses.replace(c, spacing=spacing)
        if progress:
            print(
                f"scan plan: {len(poses)} frames > max_frames {c.max_frames}: viewpoint "
                f"spacing {c.spacing:.2f} -> {spacing:.2f} m"
            )
        poses = _poses_at(
            plan_viewpoints(scene, coarse, extra_heights, start, progress, reach), coarse, seed
        )
    return poses


def _poses_at(points: np.ndarray, c: ScanConfig, seed: int) -> np.ndarray:
    """The scan's poses at viewpoints (M, 3): n_yaws each, plus the pitched share."""
    rng = np.random.default_rng(seed)
    poses = []
    for p in points:
        # A random yaw offset per viewpoint so directions interleave across the room.
        offset = rng.uniform(0, 2 * np.pi / c.n_yaws)
        yaws = offset + np.arange(c.n_yaws) * 2 * np.pi / c.n_yaws
        poses += [camera_pose(p, y) for y in yaws]
        if rng.uniform() < c.pitched_fraction:
            poses += [camera_pose(p, y, pitch) for y in yaws[::2] for pitch in (c.pitch, -c.pitch)]
    return np.stack(poses)


def in_excluded_boxes(points: npt.ArrayLike, boxes: Sequence[ExcludeBox]) -> np.ndarray:
    """Whether world points (..., 3) lie in any of `boxes` (ExcludeBox list)."""
    points = np.asarray(points, np.float64)
    inside = np.zeros(points.shape[:-1], dtype=bool)
    for box in boxes:
        inside |= box.contains(points)
    return inside


def exclude_pixels(
    depths: npt.ArrayLike,
    poses: npt.ArrayLike,
    camera_config: PinholeCameraConfig,
    boxes: Sequence[ExcludeBox],
) -> np.ndarray:
    """Pixels (N, h, w) whose ray enters an excluded box on its way to the measured surface.

    A pixel's ray runs from the camera centre to its measured depth; a pixel with no return
    (0 or inf) runs on for ever (what it would have seen is unknown, so it is left out too).
    The test is the slab method in each box's frame; a camera inside a box loses every pixel.
    """
    depths = np.asarray(depths)
    excluded = np.zeros(depths.shape, dtype=bool)
    if not boxes:
        return excluded
    # (h*w, 3), z = 1: the ray parameter is z-depth.
    rays_c = camera_config.pixel_rays().reshape(-1, 3)
    for k, (depth, X) in enumerate(zip(depths, np.asarray(poses))):
        d = depth.reshape(-1).astype(np.float64)
        t_end = np.where(np.isfinite(d) & (d > 0), d, np.inf)
        dirs_w = rays_c @ X[:3, :3].T
        hit = np.zeros(d.shape, dtype=bool)
        for box in boxes:
            o = box.to_local(X[:3, 3])
            v = dirs_w @ box.rotation().T
            half = 0.5 * np.asarray(box.size, np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (-half - o) / v
                t2 = (half - o) / v
            # A ray parallel to a slab: inside it for all t, or never.
            parallel = v == 0
            inside_slab = np.abs(o) <= half
            lo = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
            hi = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
            t_in = np.maximum(lo.max(axis=1), 0.0)
            t_out = np.minimum(hi.min(axis=1), t_end)
            hit |= t_in <= t_out
        excluded[k] = hit.reshape(depth.shape)
    return excluded


def render_frames(
    renderer: "SceneRenderer", poses: np.ndarray, batch: int = 64, progress: Optional[Any] = None
) -> tuple[np.ndarray, np.ndarray]:
    """Renders depth and colour at poses -> (depth (N,h,w) float32, color (N,h,w,3) uint8).

    Raises ValueError for no poses (the image size comes from the first render)."""
    if len(poses) == 0:
        raise ValueError("render_frames: no poses to render")
    # Allocated once the first batch gives the image size: a list of batches plus their
    # concatenation would hold every frame twice.
    depths: Optional[np.ndarray] = None
    colors: Optional[np.ndarray] = None
    for start in range(0, len(poses), batch):
        X = poses[start : start + batch]
        depth, color = renderer.render_depth(X), renderer.render_color(X)
        if depths is None or colors is None:
            depths = np.empty((len(poses),) + depth.shape[1:], depth.dtype)
            colors = np.empty((len(poses),) + color.shape[1:], color.dtype)
        depths[start : start + len(X)], colors[start : start + len(X)] = depth, color
        if progress is not None:
            progress.update(len(X))
    assert depths is not None and colors is not None  # At least one batch ran.
    return depths, colors
