"""Camera rigs: the depth cameras on the robot body the safety filter sees through.

A `CameraRig` is a list of `RigCamera`s, each the optics of a `camera.PinholeCameraConfig` and
its mount on the body B: a yaw about B's z axis (0 looks along B's +x, 90 along +y) and an
offset of its optical centre. Named rigs (`make_rig`, `registry.RIGS`):

  * `front`: the paper's one forward camera (120x68, fx = fy = 60, ~90 x 59 degrees). The paper
    experiments use it, and its barrier is the paper's (z-depth): `metric` "z-depth".
  * `ring4`: four of the paper's cameras at 0/90/180/270 degrees yaw. Every planar direction
    lies in some camera's view, but at the seams (45 degrees off two axes) a camera's vertical
    half-view shrinks to atan(0.566 cos 45) = 21.8 degrees, less than the 30 degrees a body
    sphere of 5 cm needs at d_c = 0.1 m (see `vertical_coverage_deg`).
  * `ring4-tall`: four cameras with the paper's fx = fy = 60 and width, 100 rows (~90 x 80
    degrees): the body sphere at d_c fits in every direction, seams included, for 1.47x the
    pixels of `ring4`. The teleop default.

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

    def X_BC(self) -> RigidTransform:
        """The camera frame C (Drake's: +z optical axis, +x right, +y down) in the body."""
        R_BM = RollPitchYaw(0.0, 0.0, math.radians(self.yaw_deg)).ToRotationMatrix()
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


def vertical_coverage_deg(rig: CameraRig, azimuth_deg: npt.ArrayLike) -> np.ndarray:
    """The largest elevation (degrees, up and down alike) that some camera of the rig sees in
    each planar direction `azimuth_deg` (body frame, 0 forward, 90 left); 0 where no camera
    sees the direction at all. Cameras are taken at the body origin (offsets ignored)."""
    az = np.radians(np.atleast_1d(np.asarray(azimuth_deg, dtype=np.float64)))
    best = np.zeros(az.shape)
    for rc in rig.cameras:
        cam, R = rc.camera, rc.X_BC().rotation().matrix()
        d_C = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], axis=1) @ R  # R_CB d_B.
        z = d_C[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * d_C[:, 0] / z + cam.cx
        inside = (z > 1e-9) & (u >= 0.0) & (u < cam.width)
        # A point at elevation e in that direction projects to y = -tan(e) / z (up) and
        # tan(e) / z (down) in the unit-z image: the tighter of the image's two edges.
        half = min(cam.cy, cam.height - cam.cy) / cam.fy
        elevation = np.degrees(np.arctan(half * np.where(inside, z, 0.0)))
        best = np.maximum(best, np.where(inside, elevation, 0.0))
    return best


def _ring(name: str, camera: PinholeCameraConfig, metric: str = "range") -> CameraRig:
    return CameraRig(
        name,
        [
            RigCamera(label, dataclasses.replace(camera), yaw)
            for label, yaw in (("front", 0.0), ("left", 90.0), ("back", 180.0), ("right", 270.0))
        ],
        metric,
    )


def make_rig(name: str) -> CameraRig:
    """The named rig (see the module docstring): front, ring4, ring4-tall."""
    paper = cbf_camera_config()
    if name == "front":
        return CameraRig("front", [RigCamera("front", paper, 0.0)], metric="z-depth").validate()
    if name == "ring4":
        return _ring("ring4", paper).validate()
    if name == "ring4-tall":
        tall = dataclasses.replace(paper, height=100, cy=49.95)
        return _ring("ring4-tall", tall).validate()
    raise ValueError(f"unknown rig '{name}'; choose one of {list(RIG_NAMES)}")


RIG_NAMES = ("front", "ring4", "ring4-tall")
