"""Pure conversions between the product's arrays and ROS 2 messages (`rosbags`' Jazzy types).

Frames need no axis change: the world W is a REP 105 `map`/`odom` frame (z up), the body B is
REP 103's `base_link` (x forward, y left, z up) and Drake's camera frame C is ROS's camera
optical frame (z along the optical axis, x right, y down). Two conventions do differ:
  * the principal point: Drake places pixel centres at integer + 0.5, ROS (OpenCV) at
    integers, so CameraInfo's cx, cy are Drake's minus 0.5;
  * depth: this product's z-depth in metres reads 0 nearer than the camera's range (contact)
    and +inf beyond it. `32FC1` carries those values unchanged (exact round trip). `16UC1`
    millimetres have no +inf: pixels beyond 65.535 m, +inf and NaN are written 0, and a 0
    reads back as NaN, "no return" (REP 118) — the filter's validity stage treats NaN as no
    data, never as contact.
Commands cross as `geometry_msgs/Twist` in the body frame, by the robot's command layout
(`COMMAND_AXES`: forward -> linear.x, left -> linear.y, up -> linear.z, yaw rate ->
angular.z); a Twist component the layout has no entry for is ignored, as a ROS base ignores
what it cannot do. For robots commanded in acceleration (the double integrators) the same
axes carry the acceleration, as the filter's own command does.

Images are numpy buffers both ways. A message that does not fit (encoding, size, step,
intrinsics, a non-finite command) raises `MessageError`, one line naming the field.
"""

import math
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np
import numpy.typing as npt
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RigidTransform, RotationMatrix
from rosbags.typesys import Stores, get_typestore

from nerfcbf_drake.sensing.camera import PinholeCameraConfig

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_T = TYPESTORE.types

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

DEPTH_ENCODINGS = ("32FC1", "16UC1")
COLOR_ENCODINGS = ("rgb8", "rgba8", "bgr8", "bgra8")
# The filter's command layouts, by command size (see robots/dynamics.py, robots/toplevel.py).
COMMAND_AXES: Dict[int, Tuple[str, ...]] = {
    2: ("forward", "yaw_rate"),  # Dubins car, rate-limited Dubins.
    3: ("forward", "left", "yaw_rate"),  # Planar single and double integrators.
    4: ("forward", "left", "up", "yaw_rate"),  # single3d, double3d, ratelimited3d.
}
_TWIST_FIELD = {
    "forward": ("linear", "x"),
    "left": ("linear", "y"),
    "up": ("linear", "z"),
    "yaw_rate": ("angular", "z"),
}
FILTER_STATUS_NAME = "nerfcbf_drake/safety_filter"


class MessageError(ValueError):
    """A ROS 2 message that does not fit what it is read as; the text names the field."""


def serialize(message: Any) -> bytes:
    """The message's ROS 2 CDR bytes (little endian, with the encapsulation header)."""
    return bytes(TYPESTORE.serialize_cdr(message, message.__msgtype__))


def deserialize(data: bytes, msgtype: str) -> Any:
    """The message of type `msgtype` (e.g. `sensor_msgs/msg/Image`) in CDR bytes `data`."""
    return TYPESTORE.deserialize_cdr(data, msgtype)


# ------------------------------------------------------------------------------------------
# Stamps and headers.


def stamp(t: float) -> Any:
    """`builtin_interfaces/Time` of `t` seconds (nanosecond resolution)."""
    if not math.isfinite(t) or t < 0:
        raise MessageError(f"stamp: time must be finite and >= 0, got {t}")
    ns = int(round(t * 1e9))
    return _T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_seconds(time_msg: Any) -> float:
    """Seconds of a `builtin_interfaces/Time`."""
    return time_msg.sec + 1e-9 * time_msg.nanosec


def header(t: float, frame_id: str) -> Any:
    """`std_msgs/Header` at `t` seconds in `frame_id`."""
    return _T["std_msgs/msg/Header"](stamp=stamp(t), frame_id=frame_id)


# ------------------------------------------------------------------------------------------
# Images.


def depth_to_image(depth: npt.ArrayLike, t: float, frame_id: str, encoding: str = "32FC1") -> Any:
    """`sensor_msgs/Image` of a (h, w) z-depth image in metres, as `32FC1` metres or `16UC1`
    millimetres (see the module docstring for 0, +inf and NaN)."""
    array = np.asarray(depth)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim != 2:
        raise MessageError(f"depth image must be (h, w), got shape {array.shape}")
    if encoding == "32FC1":
        pixels = np.ascontiguousarray(array, dtype="<f4")
    elif encoding == "16UC1":
        mm = np.asarray(array, np.float64) * 1000.0
        usable = np.isfinite(mm) & (mm >= 0) & (mm <= np.iinfo(np.uint16).max)
        pixels = np.where(usable, np.round(np.where(usable, mm, 0.0)), 0).astype("<u2")
    else:
        raise MessageError(f"depth encoding must be one of {DEPTH_ENCODINGS}, got {encoding!r}")
    h, w = pixels.shape
    return _T[IMAGE](
        header=header(t, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * pixels.itemsize,
        data=pixels.reshape(-1).view(np.uint8),
    )


def _image_pixels(msg: Any, dtype: str, channels: int) -> np.ndarray:
    """The (h, w[, channels]) pixels of an Image, checking its step and data size."""
    item = np.dtype(dtype).itemsize
    row = msg.width * channels * item
    if msg.step != row:
        raise MessageError(
            f"Image.step is {msg.step} for width {msg.width} and encoding {msg.encoding!r}, "
            f"expected {row}"
        )
    if len(msg.data) != row * msg.height:
        raise MessageError(
            f"Image.data has {len(msg.data)} bytes for {msg.height}x{msg.width} "
            f"{msg.encoding!r}, expected {row * msg.height}"
        )
    order = ">" if msg.is_bigendian else "<"
    pixels = np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), dtype=order + dtype)
    shape = (msg.height, msg.width) if channels == 1 else (msg.height, msg.width, channels)
    return pixels.reshape(shape)


def _check_size(msg: Any, camera: Optional[PinholeCameraConfig], what: str) -> None:
    if camera is not None and (msg.height, msg.width) != camera.shape:
        raise MessageError(
            f"{what}: height x width is {msg.height}x{msg.width}, the camera's is "
            f"{camera.height}x{camera.width}"
        )


def image_to_depth(msg: Any, camera: Optional[PinholeCameraConfig] = None) -> np.ndarray:
    """(h, w) float32 z-depth in metres of a `32FC1` or `16UC1` Image (a new array); with
    `camera`, its size must be the camera's."""
    if msg.encoding not in DEPTH_ENCODINGS:
        raise MessageError(
            f"Image.encoding is {msg.encoding!r}, a depth image is one of {DEPTH_ENCODINGS}"
        )
    _check_size(msg, camera, "depth Image")
    if msg.encoding == "32FC1":
        return _image_pixels(msg, "f4", 1).astype(np.float32)
    mm = _image_pixels(msg, "u2", 1)
    depth = mm.astype(np.float32) / np.float32(1000.0)
    depth[mm == 0] = np.nan  # No return.
    return depth


def color_to_image(color: npt.ArrayLike, t: float, frame_id: str) -> Any:
    """`sensor_msgs/Image` (`rgb8` or `rgba8`) of a (h, w, 3|4) uint8 colour image (Drake's
    colour images are RGBA)."""
    array = np.ascontiguousarray(color, dtype=np.uint8)
    if array.ndim != 3 or array.shape[2] not in (3, 4):
        raise MessageError(f"colour image must be (h, w, 3|4) uint8, got shape {array.shape}")
    h, w, c = array.shape
    return _T[IMAGE](
        header=header(t, frame_id),
        height=h,
        width=w,
        encoding="rgb8" if c == 3 else "rgba8",
        is_bigendian=0,
        step=w * c,
        data=array.reshape(-1),
    )


def image_to_color(msg: Any, camera: Optional[PinholeCameraConfig] = None) -> np.ndarray:
    """(h, w, 3|4) uint8 RGB(A) of an `rgb8`, `rgba8`, `bgr8` or `bgra8` Image."""
    if msg.encoding not in COLOR_ENCODINGS:
        raise MessageError(
            f"Image.encoding is {msg.encoding!r}, a colour image is one of {COLOR_ENCODINGS}"
        )
    _check_size(msg, camera, "colour Image")
    channels = 4 if msg.encoding.endswith("a8") else 3
    pixels = _image_pixels(msg, "u1", channels).copy()
    if msg.encoding.startswith("bgr"):
        pixels[:, :, :3] = pixels[:, :, 2::-1].copy()
    return pixels


# ------------------------------------------------------------------------------------------
# Camera info.


def camera_info(camera: PinholeCameraConfig, t: float, frame_id: str) -> Any:
    """`sensor_msgs/CameraInfo` of a pinhole camera (plumb bob, no distortion; K and P in
    ROS's pixel convention: Drake's cx, cy minus 0.5)."""
    camera.validate()
    cx, cy = camera.cx - 0.5, camera.cy - 0.5
    return _T[CAMERA_INFO](
        header=header(t, frame_id),
        height=camera.height,
        width=camera.width,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([camera.fx, 0.0, cx, 0.0, camera.fy, cy, 0.0, 0.0, 1.0]),
        r=np.eye(3).reshape(-1),
        p=np.array([camera.fx, 0.0, cx, 0.0, 0.0, camera.fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]),
        binning_x=0,
        binning_y=0,
        roi=_T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def camera_from_info(msg: Any, ranges: Optional[PinholeCameraConfig] = None) -> PinholeCameraConfig:
    """The pinhole camera of a CameraInfo (its clip and depth ranges from `ranges`, else the
    defaults). Distortion must be zero: the filter's predictors are pinhole."""
    k = np.asarray(msg.k, np.float64)
    if k[0] <= 0 or k[4] <= 0 or k[1] != 0 or k[3] != 0 or k[8] != 1:
        raise MessageError(f"CameraInfo.k is not a pinhole camera matrix: {k.tolist()}")
    if np.any(np.asarray(msg.d, np.float64) != 0):
        raise MessageError(f"CameraInfo.d must be zero (rectified images), got {list(msg.d)}")
    base = ranges if ranges is not None else PinholeCameraConfig()
    return PinholeCameraConfig(
        width=int(msg.width),
        height=int(msg.height),
        fx=float(k[0]),
        fy=float(k[4]),
        cx=float(k[2]) + 0.5,
        cy=float(k[5]) + 0.5,
        near_clip=base.near_clip,
        far_clip=base.far_clip,
        depth_min=base.depth_min,
        depth_max=base.depth_max,
    ).validate()


def check_camera_info(msg: Any, camera: PinholeCameraConfig, tolerance: float = 1e-6) -> None:
    """Raises `MessageError` naming the first of CameraInfo's size or intrinsics that differs
    from `camera`'s (the filter's foresight is rendered with `camera`)."""
    _check_size(msg, camera, "CameraInfo")
    seen = camera_from_info(msg, camera)
    for name in ("fx", "fy", "cx", "cy"):
        if abs(getattr(seen, name) - getattr(camera, name)) > tolerance:
            raise MessageError(
                f"CameraInfo.k: {name} is {getattr(seen, name)} (in Drake's convention), the "
                f"camera's is {getattr(camera, name)}"
            )


# ------------------------------------------------------------------------------------------
# Commands.


def _finite(value: float, where: str) -> float:
    if not math.isfinite(value):
        raise MessageError(f"{where} is {value}, expected a finite number")
    return float(value)


def command_to_twist(command: npt.ArrayLike) -> Any:
    """`geometry_msgs/Twist` of a command in the robot's layout (`COMMAND_AXES`)."""
    u = np.asarray(command, np.float64).reshape(-1)
    if u.size not in COMMAND_AXES:
        raise MessageError(f"command must have 2, 3 or 4 entries, got {u.size}")
    values = {"linear": [0.0, 0.0, 0.0], "angular": [0.0, 0.0, 0.0]}
    for axis, value in zip(COMMAND_AXES[u.size], u):
        part, xyz = _TWIST_FIELD[axis]
        values[part]["xyz".index(xyz)] = float(value)
    vector = _T["geometry_msgs/msg/Vector3"]
    return _T[TWIST](linear=vector(*values["linear"]), angular=vector(*values["angular"]))


def twist_to_command(msg: Any, command_size: int) -> np.ndarray:
    """The command (`command_size` entries, `COMMAND_AXES`) a Twist asks for."""
    if command_size not in COMMAND_AXES:
        raise MessageError(f"command size must be 2, 3 or 4, got {command_size}")
    u = np.zeros(command_size)
    for i, axis in enumerate(COMMAND_AXES[command_size]):
        part, xyz = _TWIST_FIELD[axis]
        u[i] = _finite(getattr(getattr(msg, part), xyz), f"Twist.{part}.{xyz}")
    return u


def command_to_twist_stamped(command: npt.ArrayLike, t: float, frame_id: str = "base_link") -> Any:
    """`geometry_msgs/TwistStamped` of a command at `t` seconds."""
    return _T[TWIST_STAMPED](header=header(t, frame_id), twist=command_to_twist(command))


def twist_stamped_to_command(msg: Any, command_size: int) -> Tuple[np.ndarray, float]:
    """(command, stamp in seconds) of a TwistStamped."""
    return twist_to_command(msg.twist, command_size), stamp_seconds(msg.header.stamp)


# ------------------------------------------------------------------------------------------
# Poses and odometry.


def _pose_msg(X_WB: RigidTransform) -> Any:
    q = X_WB.rotation().ToQuaternion()
    p = X_WB.translation()
    return _T["geometry_msgs/msg/Pose"](
        position=_T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=_T["geometry_msgs/msg/Quaternion"](
            x=float(q.x()), y=float(q.y()), z=float(q.z()), w=float(q.w())
        ),
    )


def _planar_pose_msg(pose: npt.ArrayLike) -> Any:
    """Pose of (x, y, z, yaw): the quaternion of the yaw written directly (exact)."""
    x, y, z, yaw = (float(v) for v in np.asarray(pose, np.float64).reshape(-1)[:4])
    return _T["geometry_msgs/msg/Pose"](
        position=_T["geometry_msgs/msg/Point"](x=x, y=y, z=z),
        orientation=_T["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
        ),
    )


def _pose_to_X_WB(pose: Any, where: str) -> RigidTransform:
    o, p = pose.orientation, pose.position
    values = [_finite(v, f"{where}.position") for v in (p.x, p.y, p.z)]
    q = np.array([o.w, o.x, o.y, o.z], np.float64)
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or abs(norm - 1.0) > 1e-6:
        raise MessageError(f"{where}.orientation is not a unit quaternion (norm {norm})")
    # pydrake's stubs type numpy arguments as an ndarray of float64 only; any array works.
    R = RotationMatrix(Quaternion(q / norm))  # type: ignore[arg-type]
    return RigidTransform(R, np.array(values))  # type: ignore[arg-type]


def _yaw(pose: Any, where: str) -> float:
    """The yaw of a pose's orientation (its roll and pitch are dropped)."""
    _pose_to_X_WB(pose, where)  # Checks it.
    o = pose.orientation
    return math.atan2(2.0 * (o.w * o.z + o.x * o.y), 1.0 - 2.0 * (o.y * o.y + o.z * o.z))


def pose_to_pose_stamped(
    pose: "npt.ArrayLike | RigidTransform", t: float, frame_id: str = "map"
) -> Any:
    """`geometry_msgs/PoseStamped` of a planar pose (x, y, z, yaw) or an X_WB."""
    body = (
        _pose_msg(pose)
        if isinstance(pose, RigidTransform)
        else _planar_pose_msg(np.asarray(pose, np.float64).reshape(-1))
    )
    return _T[POSE_STAMPED](header=header(t, frame_id), pose=body)


def transform_stamped(
    X_PC: "npt.ArrayLike | RigidTransform", t: float, parent: str, child: str
) -> Any:
    """`geometry_msgs/TransformStamped` of frame `child` in frame `parent`: a RigidTransform
    X_PC or a planar pose (x, y, z, yaw) of the child in the parent."""
    pose = (
        _pose_msg(X_PC)
        if isinstance(X_PC, RigidTransform)
        else _planar_pose_msg(np.asarray(X_PC, np.float64).reshape(-1))
    )
    p = pose.position
    return _T["geometry_msgs/msg/TransformStamped"](
        header=header(t, parent),
        child_frame_id=child,
        transform=_T["geometry_msgs/msg/Transform"](
            translation=_T["geometry_msgs/msg/Vector3"](x=p.x, y=p.y, z=p.z),
            rotation=pose.orientation,
        ),
    )


def tf_message(transforms: Sequence[Any]) -> Any:
    """`tf2_msgs/TFMessage` of TransformStamped messages (what /tf and /tf_static carry)."""
    return _T[TF_MESSAGE](transforms=list(transforms))


def transform_stamped_to_X(msg: Any) -> RigidTransform:
    """X_PC of a TransformStamped (P its header's frame, C its child frame)."""
    tr = msg.transform
    pose = _T["geometry_msgs/msg/Pose"](
        position=_T["geometry_msgs/msg/Point"](
            x=tr.translation.x, y=tr.translation.y, z=tr.translation.z
        ),
        orientation=tr.rotation,
    )
    return _pose_to_X_WB(pose, "TransformStamped.transform")


def pose_stamped_to_X_WB(msg: Any) -> RigidTransform:
    """X_WB of a PoseStamped (W its header's frame)."""
    return _pose_to_X_WB(msg.pose, "PoseStamped.pose")


def pose_stamped_to_planar(msg: Any) -> np.ndarray:
    """The planar pose (x, y, z, yaw) of a PoseStamped."""
    p = msg.pose.position
    return np.array([p.x, p.y, p.z, _yaw(msg.pose, "PoseStamped.pose")])


def _rotate(yaw: float, v: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def state_to_odometry(
    state: npt.ArrayLike, t: float, frame_id: str = "odom", child_frame_id: str = "base_link"
) -> Any:
    """`nav_msgs/Odometry` of a robot state: [x, y, z, yaw] then what its layout carries —
    nothing (4 entries), the forward speed (5: rate-limited Dubins), the world velocity
    (vx, vy) (6: double integrator) or (vx, vy, vz) (7: double3d). The twist is in the body
    frame (`child_frame_id`), as REP 105 says; the covariances are zero (not estimated)."""
    x = np.asarray(state, np.float64).reshape(-1)
    linear = np.zeros(3)
    if x.size == 5:
        linear[0] = x[4]
    elif x.size in (6, 7):
        linear[:2] = _rotate(-x[3], x[4:6])
        if x.size == 7:
            linear[2] = x[6]
    elif x.size != 4:
        raise MessageError(f"state must have 4 to 7 entries, got {x.size}")
    vector = _T["geometry_msgs/msg/Vector3"]
    return _T[ODOMETRY](
        header=header(t, frame_id),
        child_frame_id=child_frame_id,
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](
            pose=_planar_pose_msg(x[:4]), covariance=np.zeros(36)
        ),
        twist=_T["geometry_msgs/msg/TwistWithCovariance"](
            twist=_T[TWIST](linear=vector(*linear), angular=vector(0.0, 0.0, 0.0)),
            covariance=np.zeros(36),
        ),
    )


def odometry_to_state(msg: Any, state_size: int) -> np.ndarray:
    """The robot state of `state_size` entries (see `state_to_odometry`) in an Odometry."""
    if state_size not in (4, 5, 6, 7):
        raise MessageError(f"state size must be 4 to 7, got {state_size}")
    p = msg.pose.pose.position
    yaw = _yaw(msg.pose.pose, "Odometry.pose.pose")
    x = np.zeros(state_size)
    x[:4] = [p.x, p.y, p.z, yaw]
    lin = msg.twist.twist.linear
    v = np.array([_finite(getattr(lin, a), f"Odometry.twist.twist.linear.{a}") for a in "xyz"])
    if state_size == 5:
        x[4] = v[0]
    elif state_size >= 6:
        x[4:6] = _rotate(yaw, v[:2])
        if state_size == 7:
            x[6] = v[2]
    return x


# ------------------------------------------------------------------------------------------
# The filter's state.


@dataclass
class FilterState:
    """What the filter publishes about a tick: its diagnostics (`safety.filter`'s
    DIAGNOSTIC_NAMES -> value), why it acted and its health."""

    values: Dict[str, float]
    reason: str = ""  # Why it intervened or braked ("" when it passed the nominal).
    health: str = "ok"  # "ok", or the input at fault and why.
    extra: Dict[str, str] = field(default_factory=dict)

    @property
    def barrier(self) -> float:
        return self.values.get("h", math.nan)

    @property
    def intervened(self) -> bool:
        return self.values.get("intervened", 0.0) >= 0.5

    @property
    def level(self) -> int:
        """DiagnosticStatus level: OK, WARN (intervened), ERROR (a fault braked it)."""
        if self.values.get("fault", 0.0) >= 0.5 or self.health != "ok":
            return 2
        return 1 if self.intervened else 0


def filter_state_from_diagnostics(
    diagnostics: npt.ArrayLike, names: Sequence[str], reason: str = "", health: str = "ok"
) -> FilterState:
    """A `FilterState` of a diagnostics vector (`SafetyController`'s output) and its names."""
    values = np.asarray(diagnostics, np.float64).reshape(-1)
    if values.size != len(names):
        raise MessageError(f"diagnostics has {values.size} entries for {len(names)} names")
    return FilterState(dict(zip(names, (float(v) for v in values))), reason, health)


def filter_state_to_diagnostics(state: FilterState, t: float, hardware_id: str = "") -> Any:
    """`diagnostic_msgs/DiagnosticArray` with one status (`FILTER_STATUS_NAME`): level,
    message (the reason, or "ok"), and the values as key/value text (floats as repr, which
    reads back exactly), plus `reason` and `health`."""
    key_value = _T["diagnostic_msgs/msg/KeyValue"]
    values = [key_value(key=k, value=repr(float(v))) for k, v in state.values.items()]
    values += [
        key_value(key="reason", value=state.reason),
        key_value(key="health", value=state.health),
    ]
    values += [key_value(key=k, value=v) for k, v in state.extra.items()]
    status = _T["diagnostic_msgs/msg/DiagnosticStatus"](
        level=state.level,
        name=FILTER_STATUS_NAME,
        message=state.reason or ("ok" if state.health == "ok" else state.health),
        hardware_id=hardware_id,
        values=values,
    )
    return _T[DIAGNOSTIC_ARRAY](header=header(t, ""), status=[status])


def diagnostics_to_filter_state(msg: Any, names: Sequence[str]) -> FilterState:
    """The `FilterState` in a DiagnosticArray's `FILTER_STATUS_NAME` status (`names`: the
    diagnostics to read as numbers)."""
    statuses = [s for s in msg.status if s.name == FILTER_STATUS_NAME]
    if not statuses:
        raise MessageError(f"DiagnosticArray.status has no status named {FILTER_STATUS_NAME!r}")
    text: Mapping[str, str] = {kv.key: kv.value for kv in statuses[0].values}
    values = {}
    for name in names:
        if name not in text:
            raise MessageError(f"DiagnosticArray.status[].values has no key {name!r}")
        try:
            values[name] = float(text[name])
        except ValueError:
            raise MessageError(
                f"DiagnosticArray.status[].values[{name!r}] is {text[name]!r}, not a number"
            ) from None
    extra = {k: v for k, v in text.items() if k not in values and k not in ("reason", "health")}
    return FilterState(values, text.get("reason", ""), text.get("health", "ok"), extra)
