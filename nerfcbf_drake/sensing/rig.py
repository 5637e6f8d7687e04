"""Camera rigs: the depth cameras on the robot body the safety filter sees through.

A `CameraRig` is a list of `RigCamera`s, each the optics of a `camera.PinholeCameraConfig` and
its mount on the body B: a yaw about B's z axis (0 looks along B's +x, 90 along +y), a pitch
(positive looks up, 90 straight up) and an offset of its optical centre. Named rigs
(`make_rig`, `registry.RIGS`):

  * `front`: the paper's one forward camera (120x68, fx = fy = 60, ~90 x 59 degrees). The paper
    experiments use it, and its barrier is the paper's (z-depth): `metric` "z-depth".
  * `ring4`: four of the paper's cameras at 0/90/180/270 degrees yaw. Every planar direction
    lies in some camera's view, but at the seams (45 degrees off two axes) a camera's vertical
    half-view shrinks to atan(0.566 cos 45) = 21.8 degrees, less than the 30 degrees a body
    sphere of 5 cm needs at d_c = 0.1 m (see `vertical_coverage_deg`).
  * `ring4-tall`: four cameras with the paper's fx = fy = 60 and width, 100 rows (~90 x 80
    degrees): the body sphere at d_c fits in every direction, seams included, for 1.47x the
    pixels of `ring4`. The teleop default.
  * `cube6`: six 122x122 cameras with the paper's fx = fy = 60 (~91 x 91 degrees) on the faces
    of a cube (front, left, back, right, up, down): every direction of the sphere lies in some
    camera's image (`unseen_directions`), for a robot that climbs and descends. 1.86x the
    pixels of `ring4-tall`.

A rig of several cameras reads *range* (distance along the pixel ray, `metric` "range"): the
minimum over the rig is then the distance from the camera centre to the nearest surface it sees,
so d_c is a true clearance in every pixel (z-depth 45 degrees off-axis is 0.71 x the range:
conservative, but d_c would mean different clearances in different directions).
"""

import dataclasses
import math
from dataclasses import dataclass, field
from typing import List

import numpy as np
import numpy.typing as npt
from pydrake.math import RigidTransform, RollPitchYaw

from nerfcbf_drake.sensing.camera import R_BC, PinholeCameraConfig, cbf_camera_config

METRICS = ("z-depth", "range")


@dataclass
class RigCamera:
    """One camera of a rig: its optics and its mount on the body."""

    name: str
    camera: PinholeCameraConfig = field(default_factory=cbf_camera_config)
    yaw_deg: float = 0.0  # about the body's z axis; 0 looks forward (+x), 90 left (+y).
    offset: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # meters, in B.
    pitch_deg: float = 0.0  # after the yaw; positive looks up, 90 straight up.

    def X_BC(self) -> RigidTransform:
        """The camera frame C (Drake's: +z optical axis, +x right, +y down) in the body."""
        # Drake's RollPitchYaw pitch turns +x towards -z: looking up is a negative pitch.
        yaw, pitch = math.radians(self.yaw_deg), math.radians(self.pitch_deg)
        R_BM = RollPitchYaw(0.0, -pitch, yaw).ToRotationMatrix()
        p_BC = np.asarray(self.offset, dtype=np.float64)
        # pydrake's stub reads numpy.ndarray[numpy.float64[3, 1]] as an array of shape float64.
        return RigidTransform(R_BM.multiply(R_BC), p_BC)  # type: ignore[arg-type]


@dataclass
class CameraRig:
    """Depth cameras on the body; the barrier reads `metric` of their pixels."""

    name: str
    cameras: List[RigCamera]
    metric: str = "range"  # "z-depth" (the paper's, one camera) or "range" (along the ray).

    def validate(self) -> "CameraRig":
        if not self.cameras:
            raise ValueError(f"rig '{self.name}' has no cameras")
        if self.metric not in METRICS:
            raise ValueError(f"rig metric must be one of {METRICS}, got '{self.metric}'")
        shapes = {c.camera.shape for c in self.cameras}
        if len(shapes) != 1:
            raise ValueError(
                f"rig '{self.name}': all cameras must share one image size, got {sorted(shapes)}"
            )
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"rig '{self.name}': camera names must be unique, got {names}")
        for c in self.cameras:
            c.camera.validate()
            if len(c.offset) != 3 or not all(math.isfinite(v) for v in c.offset):
                raise ValueError(
                    f"rig camera '{c.name}': offset must be 3 finite numbers, got {c.offset}"
                )
            if not -90.0 <= c.pitch_deg <= 90.0:
                raise ValueError(
                    f"rig camera '{c.name}': pitch_deg must be in [-90, 90], got {c.pitch_deg}"
                )
        return self

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def camera(self) -> PinholeCameraConfig:
        """The optics of the first camera (every camera shares the image size)."""
        return self.cameras[0].camera

    @property
    def depth_max(self) -> float:
        """The nearest far range of the rig's cameras (m)."""
        return min(c.camera.depth_max for c in self.cameras)

    def X_BC_matrices(self) -> np.ndarray:
        """(K, 4, 4) camera poses in the body."""
        return np.stack([c.X_BC().GetAsMatrix4() for c in self.cameras])

    def X_WC(self, poses: npt.ArrayLike) -> np.ndarray:
        """Planar body poses (N, 4) [x, y, z, yaw] -> (N, K, 4, 4) camera poses X_WC."""
        poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
        n = poses.shape[0]
        c, s = np.cos(poses[:, 3]), np.sin(poses[:, 3])
        X_WB = np.zeros((n, 4, 4))
        X_WB[:, 0, 0], X_WB[:, 0, 1], X_WB[:, 1, 0], X_WB[:, 1, 1] = c, -s, s, c
        X_WB[:, 2, 2] = 1.0
        X_WB[:, :3, 3] = poses[:, :3]
        X_WB[:, 3, 3] = 1.0
        return np.einsum("nij,kjl->nkil", X_WB, self.X_BC_matrices())


def range_factors(camera: PinholeCameraConfig) -> np.ndarray:
    """(h, w) per-pixel range / z-depth: the length of the pixel's unit-z ray."""
    return np.linalg.norm(camera.pixel_rays(), axis=-1)


def seen_directions(rig: CameraRig, directions_B: npt.ArrayLike) -> np.ndarray:
    """(N,) True where the body-frame direction (N, 3) projects inside some camera's image
    (cameras taken at the body origin, offsets ignored; an image spans [0, w) x [0, h))."""
    d = np.atleast_2d(np.asarray(directions_B, dtype=np.float64))
    seen = np.zeros(len(d), dtype=bool)
    for rc in rig.cameras:
        cam, R = rc.camera, rc.X_BC().rotation().matrix()
        d_C = d @ R  # R_CB d_B, row-wise.
        z = d_C[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * d_C[:, 0] / z + cam.cx
            v = cam.fy * d_C[:, 1] / z + cam.cy
        seen |= (z > 1e-12) & (u >= 0.0) & (u < cam.width) & (v >= 0.0) & (v < cam.height)
    return seen


def unseen_directions(rig: CameraRig, directions_B: npt.ArrayLike) -> np.ndarray:
    """The rows of `directions_B` (N, 3) that no camera of the rig sees."""
    d = np.atleast_2d(np.asarray(directions_B, dtype=np.float64))
    return d[~seen_directions(rig, d)]


def _elevation_directions(az: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """(N, 3) unit directions at azimuths `az` (N,) and elevations (N,), radians."""
    c = np.cos(elevation)
    return np.stack([c * np.cos(az), c * np.sin(az), np.sin(elevation)], axis=1)


def _first_unseen(rig: CameraRig, az: np.ndarray, sign: float, step_deg: float) -> np.ndarray:
    """(A,) the smallest elevation magnitude (radians) in direction `sign` (up +1, down -1) at
    each azimuth `az` (A,) that no camera sees, pi/2 where all are seen: a grid of
    `step_deg`, then bisection of the first unseen cell to ~1e-15 rad."""
    grid = np.radians(np.arange(0.0, 90.0 + step_deg, step_deg))
    grid[-1] = math.pi / 2
    a, g = np.meshgrid(az, grid, indexing="ij")
    seen = seen_directions(rig, _elevation_directions(a.ravel(), sign * g.ravel()))
    seen = seen.reshape(a.shape)
    k = np.argmin(seen, axis=1)  # The first unseen cell (0 if all are seen: handled below).
    all_seen = seen.all(axis=1)
    lo, hi = grid[np.maximum(k - 1, 0)], grid[k]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        ok = seen_directions(rig, _elevation_directions(az, sign * mid))
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return np.where(all_seen, math.pi / 2, np.where(k == 0, 0.0, hi))


def vertical_coverage_deg(
    rig: CameraRig, azimuth_deg: npt.ArrayLike, step_deg: float = 0.05
) -> np.ndarray:
    """The largest elevation E (degrees) such that some camera of the rig sees every direction
    at that azimuth (body frame, 0 forward, 90 left) and elevation in [-E, E]: 90 where the
    rig sees the whole vertical half-circle, 0 where no camera sees the horizontal direction.
    Cameras are taken at the body origin (offsets ignored). The union of the cameras' views is
    walked from the horizon up and down on a grid of `step_deg` (a gap narrower than that
    could pass unseen; no pinhole rig of a few cameras has one) and its edges are found by
    bisection."""
    az_deg = np.asarray(azimuth_deg, dtype=np.float64)
    az = np.radians(np.atleast_1d(az_deg).ravel())
    up = _first_unseen(rig, az, 1.0, step_deg)
    down = _first_unseen(rig, az, -1.0, step_deg)
    return np.degrees(np.minimum(up, down)).reshape(np.atleast_1d(az_deg).shape)


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit directions spread evenly over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z**2)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


_RING = (("front", 0.0), ("left", 90.0), ("back", 180.0), ("right", 270.0))


def _ring(name: str, camera: PinholeCameraConfig, metric: str = "range") -> CameraRig:
    return CameraRig(
        name, [RigCamera(label, dataclasses.replace(camera), yaw) for label, yaw in _RING], metric
    )


def cube_camera_config() -> PinholeCameraConfig:
    """A `cube6` face: the paper's fx = fy = 60, 122 x 122 pixels centred (cx = cy = 61), so
    each half-view is atan(61 / 60) = 45.47 degrees, a little more than a cube face's 45."""
    return dataclasses.replace(cbf_camera_config(), width=122, height=122, cx=61.0, cy=61.0)


def _cube(name: str) -> CameraRig:
    cams = [RigCamera(label, cube_camera_config(), yaw) for label, yaw in _RING]
    cams.append(RigCamera("up", cube_camera_config(), 0.0, pitch_deg=90.0))
    cams.append(RigCamera("down", cube_camera_config(), 0.0, pitch_deg=-90.0))
    return CameraRig(name, cams, "range")


def make_rig(name: str) -> CameraRig:
    """The named rig (see the module docstring): front, ring4, ring4-tall, cube6."""
    paper = cbf_camera_config()
    if name == "front":
        return CameraRig("front", [RigCamera("front", paper, 0.0)], metric="z-depth").validate()
    if name == "ring4":
        return _ring("ring4", paper).validate()
    if name == "ring4-tall":
        tall = dataclasses.replace(paper, height=100, cy=49.95)
        return _ring("ring4-tall", tall).validate()
    if name == "cube6":
        return _cube("cube6").validate()
    raise ValueError(f"unknown rig '{name}'; choose one of {list(RIG_NAMES)}")


RIG_NAMES = ("front", "ring4", "ring4-tall", "cube6")
