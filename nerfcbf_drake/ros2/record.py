"""MCAP recordings of the filter loop, as ROS 2 would record them (`ros2 bag record -s mcap`):
profile `ros2`, messages in ROS 2 CDR, each channel's schema (`ros2msg`, the message
definition with its dependencies) inside, so `ros2 bag`, `rosbags`, the `mcap` reader and
Foxglove open them without this package.

`McapRecorder` writes messages to a file; `McapRecordSystem` is the Drake system that records
one tick of the teleop loop; `TeleopRecording` adds it to a teleop diagram (a watcher of
`sim.diagram.build_teleop_diagram`, as `--record run.mcap` does). Per control tick, at the
tick's filter phase (the filter's inputs as it read them, its outputs as it decided them):

    /<camera>/depth/image_raw     sensor_msgs/Image 32FC1, per rig camera (what the filter read)
    /<camera>/depth/camera_info   sensor_msgs/CameraInfo
    /<camera>/color/image_raw     sensor_msgs/Image rgb8, the same camera's colour image
    /odom                         nav_msgs/Odometry, the state estimate the filter read
    /tf                           tf2_msgs/TFMessage: odom -> base_link, the same estimate
    /tf_static                    (once) base_link -> <camera>_optical_frame, the rig's mounts
    /ground_truth/pose            geometry_msgs/PoseStamped, the true pose (simulation only)
    /cmd_vel_in                   geometry_msgs/TwistStamped, the nominal the filter decided on
    /cmd_vel_out                  geometry_msgs/TwistStamped, the filtered command
    /safety_filter/state          diagnostic_msgs/DiagnosticArray: barrier value, intervened,
                                  reason, health and the other diagnostics

Times are the simulation's (log time = header stamp = the tick), as a bag recorded with
`use_sim_time`. The run's `TeleopConfig` is stored as MCAP metadata `nerfcbf_drake` (key
`config`, YAML) so `diagrams.replay` can rebuild the same filter.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Dict, Optional, Sequence, Tuple

import numpy as np
from mcap.writer import Writer
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, DiagramBuilder, LeafSystem, OutputPort
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.options import dump_yaml
from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES, depth_image_to_array
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S, SENSOR_MEMORY_OFFSET_S

METADATA_NAME = "nerfcbf_drake"
# After the filter decided (FILTER_OFFSET_S) and before anything it read changes again.
RECORD_OFFSET_S = 0.5 * (FILTER_OFFSET_S + SENSOR_MEMORY_OFFSET_S)

ODOM_TOPIC = "/odom"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
TRUE_POSE_TOPIC = "/ground_truth/pose"
CMD_VEL_IN_TOPIC = "/cmd_vel_in"
CMD_VEL_OUT_TOPIC = "/cmd_vel_out"
STATE_TOPIC = "/safety_filter/state"


def depth_topic(camera: str) -> str:
    return f"/{camera}/depth/image_raw"


def camera_info_topic(camera: str) -> str:
    return f"/{camera}/depth/camera_info"


def color_topic(camera: str) -> str:
    return f"/{camera}/color/image_raw"


def optical_frame(camera: str) -> str:
    return f"{camera}_optical_frame"


def check_record_path(path: str) -> Path:
    """The recording's path, checked before a run: an `.mcap` file in a writable directory."""
    target = Path(path)
    if target.suffix != ".mcap":
        raise UserError(f"--record {path}: the recording is an MCAP file, name it *.mcap")
    if target.is_dir():
        raise UserError(f"--record {path}: is a directory")
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"--record {path}: directory {parent} does not exist")
    return target


class McapRecorder:
    """Writes ROS 2 messages to an MCAP file (a channel per topic, made on first use)."""

    def __init__(self, path: "str | Path", metadata: Optional[Dict[str, str]] = None) -> None:
        self.path = Path(path)
        self._file: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="ros2", library="nerfcbf_drake")
        self._schemas: Dict[str, int] = {}
        self._channels: Dict[str, Tuple[int, str]] = {}
        self._sequence: Dict[str, int] = {}
        self.messages = 0
        if metadata:
            self._writer.add_metadata(METADATA_NAME, metadata)

    def _channel(self, topic: str, msgtype: str) -> int:
        if topic in self._channels:
            channel, known = self._channels[topic]
            if known != msgtype:
                raise ValueError(f"topic {topic} carries {known}, not {msgtype}")
            return channel
        if msgtype not in self._schemas:
            text, _ = m.TYPESTORE.generate_msgdef(msgtype, ros_version=2)
            self._schemas[msgtype] = self._writer.register_schema(
                name=msgtype, encoding="ros2msg", data=text.encode()
            )
        channel = self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[msgtype]
        )
        self._channels[topic] = (channel, msgtype)
        self._sequence[topic] = 0
        return channel

    def write(self, topic: str, message: Any, t: float) -> None:
        """Records `message` on `topic` at log time `t` seconds."""
        channel = self._channel(topic, message.__msgtype__)
        ns = int(round(t * 1e9))
        self._writer.add_message(
            channel_id=channel,
            log_time=ns,
            publish_time=ns,
            data=m.serialize(message),
            sequence=self._sequence[topic],
        )
        self._sequence[topic] += 1
        self.messages += 1

    def close(self) -> None:
        """Writes the summary and closes the file (a second call does nothing)."""
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()


def filter_reason(values: Dict[str, float]) -> Tuple[str, str]:
    """(reason, health) of one tick's diagnostics: why the filter acted, and whether it
    braked on a fault."""
    if values.get("fault", 0.0) >= 0.5:
        return "fault: braking", "fault"
    if values.get("infeasible", 0.0) >= 0.5:
        return "no certified command: fallback", "ok"
    if values.get("intervened", 0.0) >= 0.5:
        return "barrier", "ok"
    return "", "ok"


@dataclass
class RecordedCamera:
    """A camera the recording carries: its name (topics and frame), optics and mount on the
    body (None: not in /tf_static)."""

    name: str
    camera: PinholeCameraConfig
    X_BC: Optional[RigidTransform] = None


class McapRecordSystem(LeafSystem):
    """Records one control tick of the loop every `period` at `offset` (a publish event).

    Ports (inputs): `depth_image_<i>` (ImageDepth32F) and `color_image_<i>` (ImageRgba8U,
    optional) per camera in order, `state_estimate`, `true_state` (optional),
    `nominal_command`, `command`, `diagnostics` (a `SafetyController`'s outputs of those
    names).
    """

    def __init__(
        self,
        recorder: McapRecorder,
        cameras: Sequence[RecordedCamera],
        state_size: int,
        command_size: int,
        period: float = CONTROL_PERIOD_S,
        offset: float = RECORD_OFFSET_S,
    ) -> None:
        super().__init__()
        self.set_name("mcap_recorder")
        self.recorder = recorder
        self.cameras = list(cameras)
        self._depth = [
            self.DeclareAbstractInputPort(f"depth_image_{i}", AbstractValue.Make(ImageDepth32F()))
            for i in range(len(self.cameras))
        ]
        self._color = [
            self.DeclareAbstractInputPort(f"color_image_{i}", AbstractValue.Make(ImageRgba8U()))
            for i in range(len(self.cameras))
        ]
        self._estimate = self.DeclareVectorInputPort("state_estimate", state_size)
        self._true = self.DeclareVectorInputPort("true_state", state_size)
        self._nominal = self.DeclareVectorInputPort("nominal_command", command_size)
        self._command = self.DeclareVectorInputPort("command", command_size)
        self._diagnostics = self.DeclareVectorInputPort("diagnostics", len(DIAGNOSTIC_NAMES))
        self.DeclarePeriodicPublishEvent(period, offset, self._record)
        self._offset = offset
        self._static_written = False

    def _record(self, context: Context) -> None:
        t = context.get_time() - self._offset  # The tick.
        t = max(t, 0.0)
        write = self.recorder.write
        if not self._static_written:
            self._write_static(t)
        for camera, port, color in zip(self.cameras, self._depth, self._color):
            depth = depth_image_to_array(port.Eval(context))  # type: ignore[arg-type]
            frame = optical_frame(camera.name)
            write(depth_topic(camera.name), m.depth_to_image(depth, t, frame), t)
            write(camera_info_topic(camera.name), m.camera_info(camera.camera, t, frame), t)
            if color.HasValue(context):
                rgba: Any = color.Eval(context)
                write(color_topic(camera.name), m.color_to_image(rgba.data[:, :, :3], t, frame), t)
        estimate = _vector(self._estimate, context)
        write(ODOM_TOPIC, m.state_to_odometry(estimate, t), t)
        odom_to_base = m.transform_stamped(estimate[:4], t, "odom", "base_link")
        write(TF_TOPIC, m.tf_message([odom_to_base]), t)
        if self._true.HasValue(context):
            pose = _vector(self._true, context)[:4]
            write(TRUE_POSE_TOPIC, m.pose_to_pose_stamped(pose, t), t)
        nominal, command = _vector(self._nominal, context), _vector(self._command, context)
        write(CMD_VEL_IN_TOPIC, m.command_to_twist_stamped(nominal, t), t)
        write(CMD_VEL_OUT_TOPIC, m.command_to_twist_stamped(command, t), t)
        diagnostics = _vector(self._diagnostics, context)
        state = m.filter_state_from_diagnostics(diagnostics, DIAGNOSTIC_NAMES)
        state.reason, state.health = filter_reason(state.values)
        write(STATE_TOPIC, m.filter_state_to_diagnostics(state, t, "visual_cbf_filter"), t)

    def _write_static(self, t: float) -> None:
        """/tf_static: each mounted camera's optical frame on the body, once."""
        mounts = [
            m.transform_stamped(c.X_BC, t, "base_link", optical_frame(c.name))
            for c in self.cameras
            if c.X_BC is not None
        ]
        if mounts:
            self.recorder.write(TF_STATIC_TOPIC, m.tf_message(mounts), t)
        self._static_written = True


def _vector(port: Any, context: Context) -> np.ndarray:
    """A vector input's value (pydrake's stub types Eval's result as object)."""
    return np.array(port.Eval(context), np.float64)


def upstream(builder: DiagramBuilder, system: LeafSystem, port_name: str) -> OutputPort:
    """The output port connected to `system`'s input `port_name` in `builder`."""
    index = system.GetInputPort(port_name).get_index()
    for (target, target_index), (source, source_index) in builder.connection_map().items():
        if target.get_name() == system.get_name() and target_index == index:
            return source.get_output_port(source_index)
    raise ValueError(f"{system.get_name()}.{port_name} is not connected")


class TeleopRecording:
    """`--record PATH`: an MCAP recording of a teleop episode. `add_to` is the watcher that
    `build_teleop_diagram` calls before it builds; `close` finishes the file."""

    def __init__(self, path: str, config: TeleopConfig) -> None:
        self.path = check_record_path(path)
        self.config = config
        self.recorder: Optional[McapRecorder] = None
        self.system: Optional[McapRecordSystem] = None

    def add_to(self, builder: DiagramBuilder, systems: Any) -> None:
        """Adds the recorder to a teleop diagram being built (`systems`: its
        `sim.diagram.TeleopSystems`), reading the filter's inputs where it reads them."""
        from nerfcbf_drake.sim.diagram import filter_depth_ports, rig_camera_names

        controller = systems.safety_filter
        rig = systems.rig
        names = rig_camera_names(rig)
        read = filter_depth_ports(rig, controller)
        ports = [port for _, port in read]
        cameras = [
            RecordedCamera(names[i], rig.cameras[i].camera, rig.cameras[i].X_BC()) for i, _ in read
        ]
        metadata = {
            "config": dump_yaml(self.config.validate().resolved()),
            "scene": systems.scene.name,
        }
        self.recorder = McapRecorder(self.path, metadata)
        model = controller.model
        system = McapRecordSystem(self.recorder, cameras, model.state_size, model.command_size)
        builder.AddSystem(system)
        for i, port in enumerate(ports):
            builder.Connect(
                upstream(builder, controller, port), system.GetInputPort(f"depth_image_{i}")
            )
        builder.Connect(
            upstream(builder, controller, "state_estimate"), system.GetInputPort("state_estimate")
        )
        builder.Connect(systems.station.GetOutputPort("state"), system.GetInputPort("true_state"))
        for i, camera in enumerate(cameras):  # The station renders colour only for this.
            port = f"{camera.name}.color_image"
            if systems.station.HasOutputPort(port):
                builder.Connect(
                    systems.station.GetOutputPort(port), system.GetInputPort(f"color_image_{i}")
                )
        for name in ("nominal_command", "command", "diagnostics"):
            builder.Connect(controller.GetOutputPort(name), system.GetInputPort(name))
        self.system = system

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
