"""Camera models and frame conventions shared by the sensor, the predictors and the maps.

Frames:
  * World W: z up (the room's own frame).
  * Robot body B: x forward, y left, z up. A planar robot pose is (x, y, z, yaw).
  * Camera C (Drake's convention): +z along the optical axis, +x right, +y down in the image.
    The camera's optical centre sits at the body origin, looking along B's +x.

Depth images are z-depth (distance along the optical axis) in meters, float32, shape (h, w).
Drake marks pixels beyond the far range +inf and pixels nearer than the near range 0.
"""

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    RenderCameraCore,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraInfo

from nerfcbf_drake.robots.pose import planar_pose_to_X_WB  # noqa: F401 (re-exported)

RENDERER_NAME = "vtk"

# Rotation of the camera frame in the body frame: C.x = -B.y, C.y = -B.z, C.z = B.x.
R_BC = RotationMatrix(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
X_BC = RigidTransform(R_BC)


@dataclass
class PinholeCameraConfig:
    """A pinhole camera: intrinsics in pixels, ranges in meters.

    Not Drake's `pydrake.systems.sensors.CameraConfig` (a full sensor description with a mount
    frame and renderer): this is only the optics the CBF, the predictors and the maps share.
    """

    width: int = 120
    height: int = 68
    fx: float = 60.0
    fy: float = 60.0
    cx: float = 59.95
    cy: float = 33.95
    # The renderer draws nothing nearer than near_clip: geometry there vanishes and the pixel
    # reads what lies behind it (often +inf). Keeping it well below depth_min makes a surface
    # almost touching the lens read 0 (contact) instead of vanishing.
    near_clip: float = 0.001  # meters.
    far_clip: float = 12.0  # meters.
    depth_min: float = 0.01  # meters; nearer pixels read 0.
    depth_max: float = 10.0  # meters; farther pixels read +inf.

    def validate(self) -> "PinholeCameraConfig":
        """Checks the size, focal lengths and ranges; raises ValueError saying which is wrong."""
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"camera focal lengths must be positive, got {self.fx}, {self.fy}")
        if not 0 < self.near_clip <= self.depth_min < self.depth_max <= self.far_clip:
            raise ValueError(
                "camera ranges must satisfy 0 < near_clip <= depth_min < depth_max <= far_clip, "
                f"got {self.near_clip}, {self.depth_min}, {self.depth_max}, {self.far_clip}"
            )
        return self

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the camera's images."""
        return (self.height, self.width)

    def camera_info(self) -> CameraInfo:
        """Drake's intrinsics of this camera."""
        return CameraInfo(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def render_core(self, X_BS: RigidTransform | None = None) -> RenderCameraCore:
        """Drake's render camera core (sensor pose `X_BS` in its body; identity if None)."""
        self.validate()
        return RenderCameraCore(
            RENDERER_NAME,
            self.camera_info(),
            ClippingRange(self.near_clip, self.far_clip),
            RigidTransform() if X_BS is None else X_BS,
        )

    def depth_camera(self, X_BS: RigidTransform | None = None) -> DepthRenderCamera:
        """Drake's depth camera with this camera's optics and depth range."""
        return DepthRenderCamera(self.render_core(X_BS), DepthRange(self.depth_min, self.depth_max))

    def color_camera(self, X_BS: RigidTransform | None = None) -> ColorRenderCamera:
        """Drake's colour camera with this camera's optics."""
        return ColorRenderCamera(self.render_core(X_BS), False)

    def pixel_rays(self) -> np.ndarray:
        """Ray directions in C scaled to unit z, shape (h, w, 3): depth * ray = point in C."""
        u = np.arange(self.width, dtype=np.float64)
        v = np.arange(self.height, dtype=np.float64)
        uu, vv = np.meshgrid(u, v)
        # Drake's pixel centres sit at integer coordinates + 0.5 relative to (cx, cy).
        x = (uu + 0.5 - self.cx) / self.fx
        y = (vv + 0.5 - self.cy) / self.fy
        return np.stack([x, y, np.ones_like(x)], axis=-1)


def cbf_camera_config() -> PinholeCameraConfig:
    """The paper's CBF camera: 120x68, fx = fy = 60 (about 90 x 59 degrees)."""
    return PinholeCameraConfig()


def display_camera_config() -> PinholeCameraConfig:
    """A larger camera for RGB and visuals; same field of view as the CBF camera."""
    return PinholeCameraConfig(width=480, height=272, fx=240.0, fy=240.0, cx=239.8, cy=135.8)


def planar_poses_to_X_WC(poses: npt.ArrayLike) -> np.ndarray:
    """Batched (N, 4) planar poses -> (N, 4, 4) camera poses X_WC as homogeneous matrices."""
    poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    n = poses.shape[0]
    c, s = np.cos(poses[:, 3]), np.sin(poses[:, 3])
    R_WB = np.zeros((n, 3, 3))
    R_WB[:, 0, 0], R_WB[:, 0, 1] = c, -s
    R_WB[:, 1, 0], R_WB[:, 1, 1] = s, c
    R_WB[:, 2, 2] = 1.0
    X = np.zeros((n, 4, 4))
    X[:, :3, :3] = R_WB @ R_BC.matrix()
    X[:, :3, 3] = poses[:, :3]
    X[:, 3, 3] = 1.0
    return X
