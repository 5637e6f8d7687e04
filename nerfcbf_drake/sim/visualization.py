"""Meshcat views of the teleop loop: what the safety filter sees, decides and does.

`AddMeshcatViews` adds two systems around a room station (`station.MakeRoomStation`):

  * Drake's `MeshcatVisualizer` for the illustration role: the room and the robot body (the
    planar robot's sphere, published once per control tick since its plant only moves at
    ticks; the quadrotor's hub, arms and rotors at their full attitude, which move between
    ticks, every `BODY_PUBLISH_PERIOD_S`).
  * `SafetyFilterViewer`, which publishes once per tick right after the filter has decided
    (between `timing.FILTER_OFFSET_S` and `timing.PLANT_OFFSET_S`) and draws, under
    `VIEW_PATH`:

      robot/frustum        the CBF camera's view frustum (lines, translucent faces) and the
                           d_c plane (the depth below which a pixel is unsafe), moving with
                           the robot (one per rig camera; a tracked robot's follow its true
                           level mount, where its rig hangs, not the top-level state);
      robot/h_gauge        the CBF value h as a vertical bar beside the robot, like the paper's
                           Fig. 3: the white tick in the middle is h = 0; the fill runs down
                           from it while h < 0 (safe margin) and up while h > 0, its length
                           tanh(|h| / GAUGE_H_SCALE) of the half height; blue when the
                           nominal command passed, red when the filter intervened, magenta
                           when no safe command was found (fallback applied);
      arrows/nominal       the nominal command (yellow, NOMINAL_ARROW_RAISE above) and
      arrows/filtered      the filtered command (blue/red like the gauge), both from the
                           robot, in the world frame: the commanded velocity for the single
                           integrator and the Dubins car, the commanded acceleration for the
                           double integrator (ARROW_SCALE meters per m/s or m/s^2; yaw rate
                           is not drawn; a model that climbs points them up or down too);
      trail/pass/<k>       the robot's path, blue where the command passed unchanged and
      trail/intervene/<k>  red where the filter intervened, in chunks of TRAIL_CHUNK_SEGMENTS
                           segments so a re-send is one small mesh.

    Three sliders in the "Open Controls" panel show the numbers (display only: the viewer
    overwrites them every tick): h now, predicted h next, and the intervention |u - u0|.
    A NaN (no decision yet) is shown as NaN, never as the previous tick's value.
    (Short labels: the panel cuts labels at about 19 characters.)
  * With NerfSlam, `SlamHealthViewer`: sliders "SLAM tracking ok" and "Stale map fraction"
    (the share of the depth pixels where the map disagrees with the image beyond the noise)
    and an orange marker above the robot (`robot/stale_map`) while the map is stale.

On initialization the viewer also hides Meshcat's grid and axes (the grid at z = 0 cuts
through Replica's room, whose floor is at z = -1.4 m) and aims the view camera from behind and
left of the robot, kept inside the room's bounds (rooms are closed: from outside one sees only
walls).

Meshcat calls happen in the constructor (the sliders, at build time) and in publish events,
i.e. on the thread that builds and runs the simulator, which must be the thread that created
the Meshcat instance. That thread is the control loop's, so the heavy messages are throttled:
the depth strip goes out every `STRIP_EVERY_TICKS` ticks and the trail's open chunks every
`TRAIL_FLUSH_TICKS` ticks (a full chunk at once); the pose, gauge, arrows and sliders every
tick. Headless runs never import this module.
"""

import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import numpy as np
import numpy.typing as npt
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Box,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Rgba,
    Role,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import (
    Context,
    Diagram,
    DiagramBuilder,
    InputPort,
    LeafSystem,
    OutputPort,
)
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES, SafetyController
from nerfcbf_drake.sensing.camera import (
    R_BC,
    PinholeCameraConfig,
    cbf_camera_config,
    planar_pose_to_X_WB,
)
from nerfcbf_drake.sensing.rig import CameraRig
from nerfcbf_drake.slam.health import SLAM_HEALTH_NAMES
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S, PLANT_OFFSET_S

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.slam.system import NerfSlam

VIEW_PATH = "/drake/safety_filter"  # Meshcat path of everything SafetyFilterViewer draws.
VIEW_OFFSET_S = 0.5 * (FILTER_OFFSET_S + PLANT_OFFSET_S)  # seconds after the tick.

FRUSTUM_DEPTH = 0.6  # meters; how far the drawn frustum reaches (at least 1.2 d_c).
TRAIL_WIDTH = 0.025  # meters; the trail is a ribbon (WebGL draws lines 1 px wide).
TRAIL_CHUNK_SEGMENTS = 50  # segments per Meshcat object; bounds the per-tick message.
TRAIL_MAX_SEGMENTS = 20000  # segments kept; older chunks are deleted (~33 min at 10 Hz).
TRAIL_MIN_STEP = 0.002  # meters; shorter moves are merged into the next segment.
# Throttles: the heavy messages are sent every few ticks, the rest every tick (the viewer runs
# on the simulator's thread, the control loop's; Meshcat calls must stay on it).
TRAIL_FLUSH_TICKS = 5  # ticks between re-sends of the trail's open chunks.
STRIP_EVERY_TICKS = 3  # ticks between depth-strip point clouds.
GAUGE_OFFSET = (0.0, 0.22, 0.0)  # meters, body frame: the bar stands to the robot's left.
GAUGE_HALF_HEIGHT = 0.3  # meters; full scale on either side of h = 0.
GAUGE_WIDTH = 0.035  # meters.
GAUGE_H_SCALE = 0.5  # meters of h; the fill is tanh(|h| / GAUGE_H_SCALE) of the half height.
GAUGE_MIN_FILL = 0.004  # meters; h = 0 still shows a sliver of colour.
ARROW_SCALE = 0.6  # meters of arrow per m/s (per m/s^2 for the double integrator).
ARROW_WIDTH = 0.03  # meters; shaft width of the command arrows.
ARROW_MIN_LENGTH = 0.005  # meters; shorter arrows are hidden.
NOMINAL_ARROW_RAISE = 0.07  # meters; the nominal arrow runs this far above the filtered one.
CAMERA_BEHIND = 1.4  # meters; initial view camera distance behind the robot.
CAMERA_LEFT = 0.8  # meters; and to its left (command arrows point away from a camera
# straight behind, which hides them).
CAMERA_ABOVE = 1.0  # meters; and above it.
CAMERA_AHEAD = 1.0  # meters; the view camera looks at this point ahead of the robot.
CAMERA_WALL_MARGIN = 0.3  # meters; the view camera stays this far inside the room's bounds.
ROOM_DEFAULT_COLOR = Rgba(0.8, 0.78, 0.74, 1.0)  # rooms without materials (test boxes).
# A robot whose plant is not its model moves between the ticks: the room and its body are
# published, and the viewer's robot frame follows its level mount, at this period.
BODY_PUBLISH_PERIOD_S = 0.04

PASS_COLOR = Rgba(0.1, 0.4, 1.0, 1.0)  # blue: the nominal command passed unchanged.
INTERVENE_COLOR = Rgba(0.95, 0.1, 0.05, 1.0)  # red: the filter changed the command.
INFEASIBLE_COLOR = Rgba(0.8, 0.1, 0.85, 1.0)  # magenta: no safe command found, fallback.
UNKNOWN_COLOR = Rgba(0.5, 0.5, 0.5, 1.0)  # grey: h is NaN (no decision yet).
NOMINAL_COLOR = Rgba(1.0, 0.8, 0.0, 1.0)  # yellow.
FRUSTUM_LINE_COLOR = Rgba(0.05, 0.05, 0.1, 1.0)
FRUSTUM_FACE_COLOR = Rgba(0.3, 0.65, 1.0, 0.15)
MIN_CAMERA_FACE_COLOR = Rgba(1.0, 0.45, 0.1, 0.3)  # the rig camera that set this step's minimum.
# The strip of the rig's depth images, drawn as coloured points on a plane above the robot (in
# its body frame, facing the view camera behind it): every STRIP_STRIDE-th pixel, STRIP_WIDTH
# meters per image, coloured from red (near) to blue (STRIP_FAR_M and beyond); no return grey.
STRIP_STRIDE = 4
STRIP_WIDTH = 0.3  # meters per camera image.
STRIP_GAP = 0.02  # meters between images.
STRIP_ORIGIN_B = (0.2, 0.0, 0.32)  # meters: the strip's centre in the body frame.
STRIP_FAR_M = 3.0
STRIP_POINT_SIZE = 0.012  # meters.
D_C_COLOR = Rgba(0.95, 0.1, 0.05, 1.0)
GAUGE_BACK_COLOR = Rgba(0.2, 0.2, 0.2, 0.35)
GAUGE_TICK_COLOR = Rgba(1.0, 1.0, 1.0, 1.0)

# Slider label, diagnostic shown, slider range.
SLIDERS = (
    ("CBF h now", "h", (-3.0, 3.0)),
    ("CBF h next (pred.)", "h_next", (-3.0, 3.0)),
    ("Intervention |u-u0|", "intervention", (0.0, 5.0)),
)
SLIDER_STEP = 0.001

# What the command arrows show for each plant.
ARROW_QUANTITY = {
    "single": "velocity",
    "dubins": "velocity",
    "double": "acceleration",
    "single3d": "velocity",
    "double3d": "acceleration",
    "ratelimited3d": "velocity",  # A velocity target.
    "ratelimited-dubins": "velocity",
}


def level_pose_of(X_WB: RigidTransform) -> RigidTransform:
    """The level pose of a body pose: its position and heading (yaw), no roll or pitch."""
    R = X_WB.rotation().matrix()
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return RigidTransform(RotationMatrix.MakeZRotation(yaw), X_WB.translation())


def _rgba_list(rgba: Rgba) -> list[float]:
    return [rgba.r(), rgba.g(), rgba.b(), rgba.a()]


def frustum_corners_B(
    camera_config: PinholeCameraConfig, depth: float, R: Optional[npt.ArrayLike] = None
) -> np.ndarray:
    """The four image corners at z-depth `depth`, in the body frame, shape (4, 3).

    Order: top-left, top-right, bottom-right, bottom-left as seen in the image. `R` is the
    camera's rotation in the body (3x3; default `camera.R_BC`, the forward camera).
    """
    c = camera_config
    corners_C = np.array(
        [
            [(u - c.cx) / c.fx * depth, (v - c.cy) / c.fy * depth, depth]
            for u, v in ((0, 0), (c.width, 0), (c.width, c.height), (0, c.height))
        ]
    )
    return corners_C @ (R_BC.matrix() if R is None else np.asarray(R)).T


def frustum_segments(
    camera_config: PinholeCameraConfig,
    depth: float,
    d_c: float,
    R: Optional[npt.ArrayLike] = None,
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Line segments of the frustum (apex to far corners, far rectangle) and the d_c rectangle.

    Returns:
        ((start, end), (dc_start, dc_end)): 3xN arrays in the body frame.
    """
    far = frustum_corners_B(camera_config, depth, R)
    near = frustum_corners_B(camera_config, d_c, R)
    ring = [(i, (i + 1) % 4) for i in range(4)]
    start = np.vstack([np.zeros((4, 3)), far[[i for i, _ in ring]]])
    end = np.vstack([far, far[[j for _, j in ring]]])
    return (start.T.copy(), end.T.copy()), (
        near[[i for i, _ in ring]].T.copy(),
        near[[j for _, j in ring]].T.copy(),
    )


def frustum_faces(
    camera_config: PinholeCameraConfig, depth: float, R: Optional[npt.ArrayLike] = None
) -> tuple[np.ndarray, np.ndarray]:
    """The four side faces of the frustum as a triangle mesh (vertices 3x5, faces 3x4)."""
    vertices = np.vstack([np.zeros((1, 3)), frustum_corners_B(camera_config, depth, R)])
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]], dtype=np.int32)
    return vertices.T.copy(), faces.T.copy()


def arrow_mesh(vector: npt.ArrayLike, width: float) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """A 3D arrow from the origin along a world vector, as two crossed flat arrows.

    Args:
        vector: (2,) planar or (3,) arrow in meters (a robot that climbs has a vertical part).
        width: shaft width in meters; the head is 2.5x wider and up to 40% of the length.

    Returns:
        (vertices 3x14, faces 3x6), or None when the vector is too short to draw. One flat
        arrow lies in the horizontal direction across the vector (world y for a vertical one),
        the other across both.
    """
    given = np.asarray(vector, dtype=np.float64).ravel()
    v = np.zeros(3)
    v[: min(len(given), 3)] = given[:3]
    length = np.linalg.norm(v)
    if length < ARROW_MIN_LENGTH:
        return None
    along = v / length
    head = min(0.4 * length, 4.0 * width)
    shaft = length - head
    across = np.array([-along[1], along[0], 0.0])
    planar = np.linalg.norm(across)
    across = across / planar if planar > 1e-9 else np.array([0.0, 1.0, 0.0])
    vertices: list[np.ndarray] = []
    faces: list[list[int]] = []
    for side in (across, np.cross(along, across)):
        w, hw = 0.5 * width * side, 1.25 * width * side
        k = len(vertices)
        vertices += [
            w,
            shaft * along + w,
            shaft * along - w,
            -w,
            shaft * along + hw,
            v,
            shaft * along - hw,
        ]
        faces += [[k, k + 1, k + 2], [k, k + 2, k + 3], [k + 4, k + 5, k + 6]]
    return np.array(vertices).T.copy(), np.array(faces, dtype=np.int32).T.copy()


def ribbon_mesh(
    starts: npt.ArrayLike, ends: npt.ArrayLike, width: float
) -> tuple[np.ndarray, np.ndarray]:
    """Segments as crossed ribbons (a horizontal and a vertical strip each).

    Args:
        starts, ends: (N, 3) segment end points in meters.
        width: ribbon width in meters.

    Returns:
        (vertices 3x8N, faces 3x4N).
    """
    starts, ends = np.atleast_2d(starts), np.atleast_2d(ends)
    d = ends - starts
    planar = np.linalg.norm(d[:, :2], axis=1, keepdims=True)
    lateral = np.zeros_like(d)
    lateral[:, 0], lateral[:, 1] = -d[:, 1], d[:, 0]
    lateral = np.where(planar > 1e-12, lateral / np.maximum(planar, 1e-12), [[0.0, 1.0, 0.0]])
    up = np.broadcast_to([0.0, 0.0, 1.0], d.shape)
    quads = []
    for offset in (0.5 * width * lateral, 0.5 * width * up):
        quads.append(
            np.stack([starts + offset, ends + offset, ends - offset, starts - offset], axis=1)
        )
    vertices = np.concatenate(quads, axis=1).reshape(-1, 3)  # (N * 8, 3)
    base = 8 * np.arange(len(starts))[:, None]
    quad_faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    faces = (base[:, None, :] + quad_faces[None]).reshape(-1, 3)
    return vertices.T.copy(), faces.T.astype(np.int32).copy()


def command_vector_world(
    model: PlanarModel, state: np.ndarray, command: npt.ArrayLike
) -> np.ndarray:
    """The world-frame vector an arrow shows for `command` at `state`: planar (2,), or (3,)
    with the vertical part for a model that climbs.

    Velocity (m/s) for the single integrators, the Dubins car and the rate-limited models
    (their command is a velocity target), acceleration (m/s^2) for the double integrators: in
    each case the body-frame command rotated by the yaw.
    """
    command = np.asarray(command, dtype=np.float64)
    body = np.array([command[0], 0.0]) if not model.can_strafe else command[:2]
    c, s = np.cos(state[3]), np.sin(state[3])
    planar = np.array([c * body[0] - s * body[1], s * body[0] + c * body[1]])
    return np.append(planar, command[2]) if model.can_climb else planar


def gauge_fill(h: float) -> float:
    """Signed fill length (meters) of the h gauge: + up (unsafe side), - down; NaN for NaN."""
    if np.isnan(h):
        return np.nan
    length = (
        GAUGE_HALF_HEIGHT * np.tanh(abs(h) / GAUGE_H_SCALE) if np.isfinite(h) else GAUGE_HALF_HEIGHT
    )
    return float(np.copysign(max(length, GAUGE_MIN_FILL), h))


def decision_color(intervened: bool, infeasible: bool, h: float = 0.0) -> Rgba:
    """Colour of a decision: blue passed, red intervened, magenta infeasible, grey unknown."""
    if np.isnan(h):
        return UNKNOWN_COLOR
    if infeasible:
        return INFEASIBLE_COLOR
    return INTERVENE_COLOR if intervened else PASS_COLOR


def depth_strip_points(
    images: npt.ArrayLike,
    stride: int = STRIP_STRIDE,
    width: float = STRIP_WIDTH,
    gap: float = STRIP_GAP,
    far: float = STRIP_FAR_M,
) -> tuple[np.ndarray, np.ndarray]:
    """The rig's depth images (K, h, w) as a strip of coloured points in the body frame.

    Images are laid left to right in rig order (as the cameras would be seen from behind the
    robot: front, left, back, right), each `width` meters wide, in the body's y-z plane at
    `STRIP_ORIGIN_B`. Returns (xyz 3xP float32, rgb 3xP uint8)."""
    images = np.asarray(images, dtype=np.float64)[:, ::stride, ::stride]
    k, h, w = images.shape
    pitch = width / w
    total = k * width + (k - 1) * gap
    cols = np.arange(w) * pitch
    u = (np.arange(k)[:, None] * (width + gap) + cols[None, :]).reshape(k, 1, w)
    u = np.broadcast_to(u, (k, h, w))
    v = np.broadcast_to((np.arange(h) * pitch)[None, :, None], (k, h, w))
    x0, y0, z0 = STRIP_ORIGIN_B
    xyz = np.stack(
        [np.full(u.size, x0), y0 + 0.5 * total - u.ravel(), z0 + 0.5 * h * pitch - v.ravel()]
    ).astype(np.float32)
    d = images.ravel()
    t = np.clip(np.where(np.isfinite(d), d, far) / far, 0.0, 1.0)
    rgb = np.stack([255 * (1 - t), 80 * np.ones_like(t), 255 * t])
    rgb[:, ~np.isfinite(d) | (d <= 0)] = 90  # no return (inf), too near (0), NaN: grey.
    return xyz, rgb.astype(np.uint8)


class TrailPainter:
    """The robot's path as blue/red ribbon chunks in Meshcat.

    Segments accumulate per colour in an open chunk that is re-sent as one mesh when it
    grows; a full chunk is left as it is and a new one opens, so a tick costs one small message
    however long the trail gets. Beyond `max_segments` the oldest chunks are deleted.

    Attributes:
        segment_counts: {"pass": n, "intervene": n} segments drawn since the last reset.
    """

    KINDS: tuple[str, ...] = ("pass", "intervene")

    def __init__(
        self,
        meshcat: Meshcat,
        path: str,
        width: float = TRAIL_WIDTH,
        chunk_segments: int = TRAIL_CHUNK_SEGMENTS,
        max_segments: int = TRAIL_MAX_SEGMENTS,
    ) -> None:
        self._meshcat = meshcat
        self.path = path
        self._width = width
        self._chunk_segments = chunk_segments
        self._max_segments = max_segments
        self.reset()

    def reset(self) -> None:
        """Forgets and deletes every segment."""
        self._meshcat.Delete(self.path)
        # Open chunk: list of (start, end).
        self._open: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {k: [] for k in self.KINDS}
        self._chunk_index = {kind: 0 for kind in self.KINDS}
        self._closed: deque[tuple[str, int]] = deque()  # (path, segments) of full chunks.
        self._kept = 0  # Segments currently in Meshcat.
        self._dirty: set[str] = set()  # Kinds whose open chunk gained segments since sent.
        self.segment_counts = {kind: 0 for kind in self.KINDS}

    def chunk_path(self, kind: str, index: int) -> str:
        """The Meshcat path of chunk `index` of `kind` (\"pass\" or \"intervene\")."""
        return f"{self.path}/{kind}/{index}"

    def add(self, start: npt.ArrayLike, end: npt.ArrayLike, intervened: bool) -> None:
        """Adds the segment start -> end, red if `intervened` else blue: sent when its chunk
        is full, else at the next `flush`."""
        kind = "intervene" if intervened else "pass"
        segments = self._open[kind]
        segments.append((np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)))
        self._dirty.add(kind)
        self.segment_counts[kind] += 1
        self._kept += 1
        if len(segments) >= self._chunk_segments:
            self._send(kind)
            self._closed.append((self.chunk_path(kind, self._chunk_index[kind]), len(segments)))
            self._open[kind] = []
            self._chunk_index[kind] += 1
        while self._kept > self._max_segments and self._closed:
            old_path, n = self._closed.popleft()
            self._meshcat.Delete(old_path)
            self._kept -= n

    def flush(self) -> None:
        """Sends the open chunks that gained segments since they were last sent."""
        for kind in list(self._dirty):
            self._send(kind)

    def _send(self, kind: str) -> None:
        segments = self._open[kind]
        self._dirty.discard(kind)
        if not segments:
            return
        vertices, faces = ribbon_mesh(
            np.array([s for s, _ in segments]), np.array([e for _, e in segments]), self._width
        )
        color = INTERVENE_COLOR if kind == "intervene" else PASS_COLOR
        path = self.chunk_path(kind, self._chunk_index[kind])
        # pydrake's stub types the arrays as ndarray[float64] (a dtype in the shape's place).
        self._meshcat.SetTriangleMesh(path, vertices, faces, color)  # type: ignore[arg-type]


@dataclass
class ViewFrame:
    """What `SafetyFilterViewer` drew at its last tick (for tests and tools)."""

    t: float
    position: np.ndarray  # robot position, meters (a tracked robot's true body origin).
    h: float
    h_next: float
    intervention: float
    intervened: bool
    infeasible: bool
    gauge_fill: float  # signed bar length in meters (+ up: h > 0).
    gauge_color: Rgba
    # World-frame vector of the nominal arrow (m/s or m/s^2): (2,), or (3,) for a model that
    # climbs.
    nominal_vector: np.ndarray
    filtered_vector: np.ndarray
    publish_ms: float  # wall-clock time of the tick's Meshcat calls.
    min_camera: int = -1  # the rig camera whose image held the minimum (-1: none / no rig).
    strip_points: int = 0  # points of the depth-image strip shown (0: no strip).


class SafetyFilterViewer(LeafSystem):
    """Draws the safety filter's view in Meshcat once per control tick.

    Args:
        meshcat: the Meshcat instance (calls happen on the simulator's thread).
        model: the plant's `dynamics.PlanarModel`.
        camera_config: the CBF camera (`camera.PinholeCameraConfig`) whose frustum is drawn.
        d_c: the CBF's minimum safe clearance in meters, drawn inside the frustum; None (or
            not positive, e.g. the density CBF's d_c in 1/m) draws no d_c plane.
        period, offset: publish timing in seconds; the default offset falls after the
            filter's decision and before the plant moves.
        set_camera: whether to aim the view camera at the robot when the simulation starts.
        room_bounds: (lo, hi) corners of the room in meters; keeps that view camera inside
            the room (rooms are closed meshes: from outside one sees only walls).
        rig: a `rig.CameraRig` of several cameras: one frustum each (the first at
            `robot/frustum`, the others at `robot/frustum_<name>`), an input `min_camera`
            whose camera's faces are drawn in `MIN_CAMERA_FACE_COLOR`, and inputs
            `depth_image_<name>` drawn as a strip of the rig's depth images above the robot
            (`robot/depth_strip`, `depth_strip_points`) when connected; None: the CBF camera.
        follow_body: for a robot whose plant is not its model (the quadrotor): an input
            `body_pose`, and the robot frame (frustums, gauge, strip) drawn at the body's
            level pose (position and heading, where its rig is mounted) every `body_period`
            seconds, the trail and arrows from the body's position; False: the robot frame is
            the top-level `state`, drawn once per tick (a planar plant moves only at ticks).
        body_period: seconds between the robot frame's updates with `follow_body`.

    Ports:
        input `state`            the plant state [x, y, z, yaw, ...];
        input `nominal_command`  the nominal the filter decided on;
        input `command`          the filtered command;
        input `diagnostics`      the filter's diagnostics (`safety.filter.DIAGNOSTIC_NAMES`);
        input `body_pose`        with `follow_body`: X_WB of the true body (RigidTransform).

    Attributes:
        trail: the `TrailPainter`.
        last: the `ViewFrame` drawn at the last tick (None before the first).
    """

    def __init__(
        self,
        meshcat: Meshcat,
        model: PlanarModel,
        camera_config: PinholeCameraConfig,
        d_c: Optional[float],
        period: float = CONTROL_PERIOD_S,
        offset: float = VIEW_OFFSET_S,
        set_camera: bool = True,
        room_bounds: Optional[tuple[npt.ArrayLike, npt.ArrayLike]] = None,
        path: str = VIEW_PATH,
        rig: Optional[CameraRig] = None,
        follow_body: bool = False,
        body_period: float = BODY_PUBLISH_PERIOD_S,
    ) -> None:
        super().__init__()
        self.set_name("safety_filter_viewer")
        self._meshcat = meshcat
        self.model = model
        self._camera_config = camera_config
        self._d_c = float(d_c) if d_c is not None and d_c > 0 else None
        self._frustum_depth = max(FRUSTUM_DEPTH, 1.2 * (self._d_c or 0.0))
        self._set_camera = set_camera
        self._room_bounds = (
            None
            if room_bounds is None
            else (
                np.asarray(room_bounds[0], dtype=np.float64),
                np.asarray(room_bounds[1], np.float64),
            )
        )
        self.path = path
        self._diag = {name: i for i, name in enumerate(DIAGNOSTIC_NAMES)}
        self.DeclareVectorInputPort("state", model.state_size)
        self.DeclareVectorInputPort("nominal_command", model.command_size)
        self.DeclareVectorInputPort("command", model.command_size)
        self.DeclareVectorInputPort("diagnostics", len(DIAGNOSTIC_NAMES))
        # (path, rotation in the body) of each frustum drawn; the rig's depth images, if any.
        self._strip_ports: list[InputPort] = []
        self._frustums: list[tuple[str, Optional[np.ndarray]]]
        if rig is not None and len(rig) > 1:
            # pydrake's stubs type RotationMatrix.matrix() as an array of shape float64.
            self._frustums = [
                (  # type: ignore[misc]
                    f"{self.robot_path}/frustum"
                    if i == 0
                    else f"{self.robot_path}/frustum_{c.name}",
                    c.X_BC().rotation().matrix(),
                )
                for i, c in enumerate(rig.cameras)
            ]
            self.DeclareVectorInputPort("min_camera", 1)
            self._strip_ports = [
                self.DeclareAbstractInputPort(
                    f"depth_image_{c.name}", AbstractValue.Make(ImageDepth32F())
                )
                for c in rig.cameras
            ]
        else:
            self._frustums = [(f"{self.robot_path}/frustum", None)]
        self._drawn_min_camera: Optional[int] = None
        self.follow_body = follow_body
        if follow_body:
            self.DeclareAbstractInputPort("body_pose", AbstractValue.Make(RigidTransform()))
            self.DeclarePeriodicPublishEvent(body_period, 0.0, self._draw_robot_frame)
        self.DeclareInitializationPublishEvent(self._initialize)
        self.DeclarePeriodicPublishEvent(period, offset, self._draw)
        self.trail = TrailPainter(meshcat, f"{path}/trail")
        self.last: Optional[ViewFrame] = None
        self._ticks = 0  # Ticks drawn since initialization (the throttles count them).
        self._strip_points = 0  # Points of the depth strip last sent.
        # (position, intervened) at the previous tick.
        self._previous: Optional[tuple[np.ndarray, bool]] = None
        for label, _, (lo, hi) in SLIDERS:
            if label in meshcat.GetSliderNames():
                meshcat.DeleteSlider(label)
            meshcat.AddSlider(label, lo, hi, SLIDER_STEP, 0.0)

    @property
    def robot_path(self) -> str:
        """Meshcat path of the robot's frame (frustums, gauge, strip)."""
        return f"{self.path}/robot"

    @property
    def gauge_path(self) -> str:
        """Meshcat path of the h gauge."""
        return f"{self.path}/robot/h_gauge"

    def arrow_path(self, which: str) -> str:
        """Meshcat path of the command arrow `which` (\"nominal\" or \"filtered\")."""
        return f"{self.path}/arrows/{which}"

    def _initialize(self, context):
        m = self._meshcat
        m.Delete(self.path)
        self.trail.reset()
        self._previous = None
        self.last = None
        self._ticks = 0
        self._strip_points = 0
        # The grid sits at z = 0, which cuts through rooms whose floor is elsewhere (Replica).
        m.SetProperty("/Grid", "visible", False)
        m.SetProperty("/Axes", "visible", False)
        for frustum_path, R in self._frustums:
            (start, end), (dc_start, dc_end) = frustum_segments(
                self._camera_config, self._frustum_depth, self._d_c or 0.0, R
            )
            m.SetLineSegments(f"{frustum_path}/lines", start, end, 2.0, FRUSTUM_LINE_COLOR)
            if self._d_c is not None:
                m.SetLineSegments(f"{frustum_path}/d_c", dc_start, dc_end, 2.0, D_C_COLOR)
        self._drawn_min_camera = None
        self._draw_faces(-1)
        m.SetTransform(self.gauge_path, RigidTransform(GAUGE_OFFSET))
        m.SetObject(
            f"{self.gauge_path}/back",
            Box(GAUGE_WIDTH * 1.6, GAUGE_WIDTH * 1.6, 2 * GAUGE_HALF_HEIGHT),
            GAUGE_BACK_COLOR,
        )
        m.SetObject(
            f"{self.gauge_path}/zero",
            Box(GAUGE_WIDTH * 2.4, GAUGE_WIDTH * 2.4, 0.006),
            GAUGE_TICK_COLOR,
        )
        state = self.get_input_port(0).Eval(context)
        m.SetTransform(self.robot_path, self.robot_frame_pose(context))
        if self._set_camera:
            m.SetCameraPose(*self.initial_camera_pose(state))

    def robot_frame_pose(self, context: Context) -> RigidTransform:
        """X_W of the robot frame: the top-level pose, or with `follow_body` the body's level
        pose (its position and heading: the quadrotor's camera mount)."""
        if not self.follow_body:
            state = np.asarray(self.get_input_port(0).Eval(context))
            return planar_pose_to_X_WB(state)
        X_WB = self.GetInputPort("body_pose").Eval(context)
        assert isinstance(X_WB, RigidTransform)  # pydrake's stubs type a port's value as object.
        return level_pose_of(X_WB)

    def _draw_robot_frame(self, context: Context) -> None:
        self._meshcat.SetTransform(self.robot_path, self.robot_frame_pose(context))

    def _draw_faces(self, min_camera):
        """The frustums' faces, the one of camera `min_camera` highlighted (only on change)."""
        if min_camera == self._drawn_min_camera:
            return
        for k, (frustum_path, R) in enumerate(self._frustums):
            vertices, faces = frustum_faces(self._camera_config, self._frustum_depth, R)
            color = (
                MIN_CAMERA_FACE_COLOR
                if (k == min_camera and len(self._frustums) > 1)
                else FRUSTUM_FACE_COLOR
            )
            self._meshcat.SetTriangleMesh(f"{frustum_path}/faces", vertices, faces, color)
        self._drawn_min_camera = min_camera

    def initial_camera_pose(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(camera position, target) behind and above the robot, inside the room's bounds."""
        p = np.asarray(state[:3], dtype=np.float64)
        forward = np.array([np.cos(state[3]), np.sin(state[3]), 0.0])
        left = np.array([-forward[1], forward[0], 0.0])
        camera = p - CAMERA_BEHIND * forward + CAMERA_LEFT * left + [0.0, 0.0, CAMERA_ABOVE]
        if self._room_bounds is not None:
            lo, hi = (
                self._room_bounds[0] + CAMERA_WALL_MARGIN,
                self._room_bounds[1] - CAMERA_WALL_MARGIN,
            )
            camera = np.clip(camera, np.minimum(lo, hi), np.maximum(lo, hi))
        target = p + CAMERA_AHEAD * forward
        if np.linalg.norm(camera - target) < 1e-3:
            camera = target + [0.0, 0.0, CAMERA_ABOVE]
        return camera, target

    def _draw(self, context):
        wall_start = time.perf_counter()
        m = self._meshcat
        state = self.get_input_port(0).Eval(context)
        u0 = self.get_input_port(1).Eval(context)
        u = self.get_input_port(2).Eval(context)
        diagnostics = self.get_input_port(3).Eval(context)
        h, h_next = diagnostics[self._diag["h"]], diagnostics[self._diag["h_next"]]
        intervention = diagnostics[self._diag["intervention"]]
        intervened = bool(diagnostics[self._diag["intervened"]] > 0.5)
        infeasible = bool(diagnostics[self._diag["infeasible"]] > 0.5)
        X_WR = self.robot_frame_pose(context)
        position = np.array(X_WR.translation(), dtype=np.float64)

        m.SetTransform(self.robot_path, X_WR)
        min_camera = -1
        if len(self._frustums) > 1:
            min_camera = int(self.GetInputPort("min_camera").Eval(context)[0])
            self._draw_faces(min_camera)
        tick = self._ticks
        self._ticks += 1
        if tick % STRIP_EVERY_TICKS == 0:
            self._draw_strip(context)
        self._draw_trail(position, intervened, tick)
        fill = gauge_fill(h)
        color = decision_color(intervened, infeasible, h)
        self._draw_gauge(fill, color)
        nominal_vector = command_vector_world(self.model, state, u0)
        filtered_vector = command_vector_world(self.model, state, u)
        self._draw_arrows(position, nominal_vector, filtered_vector, color)
        for label, name, (lo, hi) in SLIDERS:
            # +-inf shows as the end of the range; NaN (no decision yet) is sent as NaN, so a
            # slider never keeps the previous tick's value as if it were current.
            m.SetSliderValue(label, float(np.clip(diagnostics[self._diag[name]], lo, hi)))
        self.last = ViewFrame(
            t=context.get_time(),
            position=position,
            h=float(h),
            h_next=float(h_next),
            intervention=float(intervention),
            intervened=intervened,
            infeasible=infeasible,
            gauge_fill=fill,
            gauge_color=color,
            nominal_vector=nominal_vector,
            filtered_vector=filtered_vector,
            publish_ms=1e3 * (time.perf_counter() - wall_start),
            min_camera=min_camera,
            strip_points=self._strip_points,
        )

    def _draw_strip(self, context: Context) -> None:
        """The rig's depth strip, once every camera's image has a value."""
        if not self._strip_ports or not all(p.HasValue(context) for p in self._strip_ports):
            return
        # pydrake's stubs type a port's value as object and BaseField's `|` as object.
        images = np.stack(
            [
                np.array(p.Eval(context).data, copy=False)[:, :, 0]  # type: ignore[attr-defined]
                for p in self._strip_ports
            ]
        )
        xyz, rgb = depth_strip_points(images)
        fields = Fields(BaseField.kXYZs | BaseField.kRGBs)  # type: ignore[arg-type]
        cloud = PointCloud(xyz.shape[1], fields)
        cloud.mutable_xyzs()[:] = xyz
        cloud.mutable_rgbs()[:] = rgb
        self._meshcat.SetObject(f"{self.robot_path}/depth_strip", cloud, STRIP_POINT_SIZE)
        self._strip_points = xyz.shape[1]

    def _draw_trail(self, position: np.ndarray, intervened: bool, tick: int) -> None:
        """The trail: the move from the previous tick's position to this one was driven by
        the previous tick's decision."""
        if self._previous is None:
            self._previous = (position, intervened)
        elif np.linalg.norm(position - self._previous[0]) >= TRAIL_MIN_STEP:
            self.trail.add(self._previous[0], position, self._previous[1])
            self._previous = (position, intervened)
        else:
            self._previous = (self._previous[0], intervened)
        if (tick + 1) % TRAIL_FLUSH_TICKS == 0:
            self.trail.flush()

    def _draw_gauge(self, fill: float, color: Rgba) -> None:
        """The h gauge's fill (hidden while h is NaN)."""
        m = self._meshcat
        fill_path = f"{self.gauge_path}/fill"
        if np.isnan(fill):
            m.SetProperty(fill_path, "visible", False)
            return
        m.SetObject(fill_path, Box(GAUGE_WIDTH, GAUGE_WIDTH, abs(fill)), color)
        # pydrake's stub takes p as an ndarray only; any 3-vector is accepted.
        m.SetTransform(fill_path, RigidTransform([0.0, 0.0, 0.5 * fill]))  # type: ignore[call-overload]
        m.SetProperty(fill_path, "visible", True)

    def _draw_arrows(
        self,
        position: np.ndarray,
        nominal_vector: np.ndarray,
        filtered_vector: np.ndarray,
        color: Rgba,
    ) -> None:
        """The nominal and filtered command arrows at `position` (hidden when zero)."""
        m = self._meshcat
        for which, vector, raise_z, rgba in (
            ("nominal", nominal_vector, NOMINAL_ARROW_RAISE, NOMINAL_COLOR),
            ("filtered", filtered_vector, 0.0, color),
        ):
            path = self.arrow_path(which)
            mesh = arrow_mesh(ARROW_SCALE * vector, ARROW_WIDTH)
            if mesh is None:
                m.SetProperty(path, "visible", False)
                continue
            # pydrake's stub types the arrays as ndarray[float64] (a dtype in the shape's place).
            m.SetTriangleMesh(f"{path}/arrow", mesh[0], mesh[1], rgba)  # type: ignore[arg-type]
            m.SetTransform(path, RigidTransform(position + [0.0, 0.0, raise_z]))
            m.SetProperty(path, "visible", True)


# Slider label, `slam.health.SLAM_HEALTH_NAMES` entry shown, slider range.
SLAM_SLIDERS = (
    ("SLAM tracking ok", "tracking_ok", (0.0, 1.0)),
    ("Stale map fraction", "stale_fraction", (0.0, 1.0)),
)
STALE_MARKER_PATH = "robot/stale_map"  # Under VIEW_PATH: shown while the map is stale.
STALE_MARKER_COLOR = Rgba(1.0, 0.55, 0.0, 0.9)


class SlamHealthViewer(LeafSystem):
    """Shows `NerfSlam`'s health in Meshcat once per tick: the sliders `SLAM_SLIDERS` and an
    orange marker above the robot (`VIEW_PATH/STALE_MARKER_PATH`) while the map is stale
    there (at least `min_stale_pixels` pixels disagree with the image).

    Ports:
        input `tracking_health` `NerfSlam`'s output (`slam.health.SLAM_HEALTH_NAMES`).
    """

    def __init__(
        self,
        meshcat: Meshcat,
        min_stale_pixels: int,
        period: float = CONTROL_PERIOD_S,
        offset: float = VIEW_OFFSET_S,
        path: str = VIEW_PATH,
    ) -> None:
        super().__init__()
        self.set_name("slam_health_viewer")
        self._meshcat = meshcat
        self.min_stale_pixels = min_stale_pixels
        self.marker_path = f"{path}/{STALE_MARKER_PATH}"
        self._index = {name: i for i, name in enumerate(SLAM_HEALTH_NAMES)}
        self.DeclareVectorInputPort("tracking_health", len(SLAM_HEALTH_NAMES))
        self.DeclarePeriodicPublishEvent(period, offset, self._draw)
        self.stale_shown = False
        for label, _, (lo, hi) in SLAM_SLIDERS:
            if label in meshcat.GetSliderNames():
                meshcat.DeleteSlider(label)
            meshcat.AddSlider(label, lo, hi, SLIDER_STEP, 0.0)
        meshcat.SetObject(self.marker_path, Sphere(0.06), STALE_MARKER_COLOR)
        # pydrake's stub takes p as an ndarray only; any 3-vector is accepted.
        marker_pose = RigidTransform([0.0, 0.0, 0.35])  # type: ignore[call-overload]
        meshcat.SetTransform(self.marker_path, marker_pose)
        meshcat.SetProperty(self.marker_path, "visible", False)

    def _draw(self, context):
        health = self.get_input_port(0).Eval(context)
        for label, name, (lo, hi) in SLAM_SLIDERS:
            self._meshcat.SetSliderValue(label, float(np.clip(health[self._index[name]], lo, hi)))
        self.stale_shown = bool(health[self._index["stale_pixels"]] >= self.min_stale_pixels)
        self._meshcat.SetProperty(self.marker_path, "visible", self.stale_shown)


@dataclass
class MeshcatViews:
    """The Meshcat systems `AddMeshcatViews` added."""

    visualizer: MeshcatVisualizer
    safety_filter_viewer: SafetyFilterViewer
    slam_viewer: Optional[SlamHealthViewer] = None  # With NerfSlam.


def AddMeshcatViews(
    builder: DiagramBuilder,
    meshcat: Meshcat,
    station: Diagram,
    safety_filter: SafetyController,
    room_bounds: Optional[tuple[npt.ArrayLike, npt.ArrayLike]] = None,
    rig_depth_images: Optional[Sequence[OutputPort]] = None,
    slam: Optional["NerfSlam"] = None,
    body_pose: Optional[OutputPort] = None,
) -> MeshcatViews:
    """Adds the room/robot view and the `SafetyFilterViewer` around a room station.

    Args:
        builder: the DiagramBuilder holding `station` and `safety_filter`, before Build().
        meshcat: the Meshcat instance.
        station: a `station.MakeRoomStation` diagram (reads its `query_object` and `state`).
        safety_filter: the `safety.filter.SafetyController` (reads its `nominal_command`,
            `command` and `diagnostics`).
        room_bounds: (lo, hi) corners of the room, to keep the initial view inside it.
        rig_depth_images: with a rig controller, the depth image port of each rig camera in rig
            order (what the filter reads), drawn as a strip above the robot.
        slam: a `slam.system.NerfSlam`, whose `tracking_health` a `SlamHealthViewer` shows.
        body_pose: for a robot whose plant is not its model, the station's `body_pose`: the
            room and body are published every `BODY_PUBLISH_PERIOD_S` (the body moves between
            ticks) and the viewer's robot frame follows the body (`follow_body`).

    Returns:
        MeshcatViews.
    """
    params = MeshcatVisualizerParams()
    params.role = Role.kIllustration
    # A planar plant moves only at ticks (t_k + PLANT_OFFSET_S); publishing at each tick
    # (offset 0) shows the pose the filter is about to act from, in step with
    # SafetyFilterViewer. A tracked body moves continuously: published faster.
    params.publish_period = CONTROL_PERIOD_S if body_pose is None else BODY_PUBLISH_PERIOD_S
    params.default_color = ROOM_DEFAULT_COLOR
    visualizer = MeshcatVisualizer.AddToBuilder(
        builder, station.GetOutputPort("query_object"), meshcat, params
    )
    # The visual CBF (and the density-CBF baseline) carry their camera and d_c; other
    # controllers with the same ports get the CBF camera and no d_c plane.
    cbf = getattr(safety_filter, "cbf", None)
    camera_config = getattr(getattr(cbf, "predictor", None), "camera_config", None)
    d_c = getattr(getattr(cbf, "config", None), "d_c", None)
    rig = getattr(safety_filter, "rig", None)  # A `safety.filter.RigCbfFilter`'s rig.
    viewer = SafetyFilterViewer(
        meshcat,
        safety_filter.model,
        camera_config or cbf_camera_config(),
        d_c,
        room_bounds=room_bounds,
        rig=rig,
        follow_body=body_pose is not None,
    )
    builder.AddSystem(viewer)
    if body_pose is not None:
        builder.Connect(body_pose, viewer.GetInputPort("body_pose"))
    if rig is not None and len(rig) > 1:
        builder.Connect(
            safety_filter.GetOutputPort("min_camera"), viewer.GetInputPort("min_camera")
        )
        for c, port in zip(rig.cameras, rig_depth_images or []):
            builder.Connect(port, viewer.GetInputPort(f"depth_image_{c.name}"))
    builder.Connect(station.GetOutputPort("state"), viewer.GetInputPort("state"))
    builder.Connect(
        safety_filter.GetOutputPort("nominal_command"), viewer.GetInputPort("nominal_command")
    )
    builder.Connect(safety_filter.GetOutputPort("command"), viewer.GetInputPort("command"))
    builder.Connect(safety_filter.GetOutputPort("diagnostics"), viewer.GetInputPort("diagnostics"))
    slam_viewer = None
    if slam is not None:
        slam_viewer = SlamHealthViewer(meshcat, slam.staleness.min_pixels)
        builder.AddSystem(slam_viewer)
        builder.Connect(
            slam.GetOutputPort("tracking_health"), slam_viewer.GetInputPort("tracking_health")
        )
    return MeshcatViews(visualizer=visualizer, safety_filter_viewer=viewer, slam_viewer=slam_viewer)
