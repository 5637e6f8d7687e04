"""Replay a recorded ROS 2 bag through the safety filter: what it would have published.

The filter decides once per frame of the first depth topic (in a recording of ours: once per
control tick), on that frame and the newest message of each other input at or before it:
the other cameras' depth, the state (`nav_msgs/Odometry`), the nominal command
(`geometry_msgs/TwistStamped`). Its observation is the recorded depth. Its foresight cannot
come from a bag — a bag holds images only where the robot was, not where a candidate command
would take it — so it is a model the replay builds: the ground-truth renderer of the scene a
simulated recording names (its stored `TeleopConfig`; exact for our own recordings), or the
NeRF predictor on a map (`--predictor nerf`, the map from `--map` or the scene's shipped or
cached map; for a real robot's bag, the one way).

What a replay does not have, it does not invent: tracking health (a recording of a NeRF-SLAM
run carries the estimate, not SLAM's health; replay treats tracking as healthy), a real
sensor's frame times (the recorded depth is what the filter read; replay reads it as current),
and the map's online updates (replay's NeRF map is the map as loaded). A recording of the
ground-truth predictor with the true state and the perfect sensor replays to the same filtered
commands; docs/ros2.md says within what and why.

Outputs in `out`: `replay.mcap` (`/cmd_vel_out` TwistStamped and `/safety_filter/state`
DiagnosticArray per decision, as the filter node would publish them), `commands.csv` (per
decision: the time, nominal, replayed command, recorded command if the bag has one, barrier
value, intervened) and `summary.json`.
"""

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, DiagramBuilder, LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.options import load_yaml
from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.ros2.record import (
    CMD_VEL_IN_TOPIC,
    CMD_VEL_OUT_TOPIC,
    METADATA_NAME,
    ODOM_TOPIC,
    RECORD_OFFSET_S,
    STATE_TOPIC,
    McapRecorder,
    depth_topic,
    filter_reason,
)
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S


@dataclass
class Bag:
    """A bag's messages: topic -> (ROS 2 type, [(log time ns, CDR bytes)] in time order),
    and its `nerfcbf_drake` metadata (empty for a bag not recorded by this package)."""

    path: Path
    topics: Dict[str, Tuple[str, List[Tuple[int, bytes]]]]
    metadata: Dict[str, str] = field(default_factory=dict)

    def messages(self, topic: str, msgtype: str) -> List[Tuple[int, Any]]:
        """The decoded messages of `topic`, checked to be of `msgtype`."""
        if topic not in self.topics:
            known = ", ".join(sorted(self.topics)) or "none"
            raise UserError(f"{self.path}: no topic {topic} (topics: {known})")
        have, records = self.topics[topic]
        if have != msgtype:
            raise UserError(f"{self.path}: topic {topic} is {have}, expected {msgtype}")
        return [(t, m.deserialize(data, msgtype)) for t, data in records]


def read_bag(path: "str | Path") -> Bag:
    """An MCAP file (`mcap` reader), or a rosbag2 directory or file of any storage `rosbags`
    reads (sqlite3, MCAP)."""
    bag_path = Path(path)
    if not bag_path.exists():
        raise UserError(f"bag {path}: no such file or directory")
    topics: Dict[str, Tuple[str, List[Tuple[int, bytes]]]] = {}
    metadata: Dict[str, str] = {}
    if bag_path.is_file() and bag_path.suffix == ".mcap":
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        try:
            with open(bag_path, "rb") as f:
                reader = make_reader(f)
                for schema, channel, message in reader.iter_messages(log_time_order=True):
                    if channel.message_encoding != "cdr" or schema is None:
                        continue  # Not a ROS 2 message.
                    entry = topics.setdefault(channel.topic, (schema.name, []))
                    entry[1].append((message.log_time, bytes(message.data)))
                for record in reader.iter_metadata():
                    if record.name == METADATA_NAME:
                        metadata = dict(record.metadata)
        except (McapError, ValueError, EOFError) as e:
            raise UserError(f"bag {path}: not a readable MCAP file ({e})") from None
    else:
        from rosbags.rosbag2 import Reader
        from rosbags.rosbag2.errors import ReaderError

        try:
            with Reader(bag_path) as bag_reader:
                for connection, t, data in bag_reader.messages():
                    entry = topics.setdefault(connection.topic, (connection.msgtype, []))
                    entry[1].append((t, bytes(data)))
        except (ReaderError, FileNotFoundError) as e:  # No metadata.yaml: not a rosbag2.
            raise UserError(f"bag {path}: not a readable rosbag2 ({e})") from None
    return Bag(bag_path, topics, metadata)


@dataclass
class ReplayTopics:
    """The bag's topics the filter reads (defaults: those `--record` writes)."""

    depth: Sequence[str]  # One per rig camera, in rig order.
    odom: str = ODOM_TOPIC
    cmd_vel_in: str = CMD_VEL_IN_TOPIC


@dataclass
class ReplayInputs:
    """Per decision: its time (s), the depth per camera, the state and the nominal."""

    times: np.ndarray
    depth: List[List[np.ndarray]]  # [decision][camera] (h, w) float32.
    states: np.ndarray
    nominals: np.ndarray


def _newest_at(records: List[Tuple[int, Any]], t_ns: int) -> Optional[Any]:
    """The newest record at or before `t_ns` (records in time order), None if none."""
    times = [t for t, _ in records]
    i = int(np.searchsorted(times, t_ns, side="right")) - 1
    return records[i][1] if i >= 0 else None


def replay_inputs(
    bag: Bag,
    topics: ReplayTopics,
    cameras: Sequence[PinholeCameraConfig],
    state_size: int,
    command_size: int,
) -> ReplayInputs:
    """The filter's inputs at each frame of the first depth topic where every input has
    arrived; camera info in the bag (`<camera>/depth/camera_info` beside each depth topic) must
    match the filter's cameras."""
    for topic, camera in zip(topics.depth, cameras):
        info_topic = topic.rsplit("/", 1)[0] + "/camera_info"
        if info_topic in bag.topics:
            for _, info in bag.messages(info_topic, m.CAMERA_INFO)[:1]:
                try:
                    m.check_camera_info(info, camera)
                except m.MessageError as e:
                    raise UserError(f"{bag.path}: {info_topic}: {e}") from None
    depth = [bag.messages(t, m.IMAGE) for t in topics.depth]
    odom = bag.messages(topics.odom, m.ODOMETRY)
    nominal = bag.messages(topics.cmd_vel_in, m.TWIST_STAMPED)
    times, images, states, nominals = [], [], [], []
    for t_ns, first in depth[0]:
        others = [_newest_at(records, t_ns) for records in depth[1:]]
        x, u0 = _newest_at(odom, t_ns), _newest_at(nominal, t_ns)
        if x is None or u0 is None or any(o is None for o in others):
            continue  # Not every input has arrived yet.
        try:
            frame = [m.image_to_depth(msg, c) for msg, c in zip([first] + others, cameras)]
            states.append(m.odometry_to_state(x, state_size))
            nominals.append(m.twist_stamped_to_command(u0, command_size)[0])
        except m.MessageError as e:
            raise UserError(f"{bag.path}: at t = {t_ns * 1e-9:.3f} s: {e}") from None
        times.append(t_ns * 1e-9)
        images.append(frame)
    if not times:
        raise UserError(f"{bag.path}: no frame of {topics.depth[0]} has every input before it")
    return ReplayInputs(np.array(times), images, np.array(states), np.array(nominals))


class BagSource(LeafSystem):
    """The recorded inputs of decision k = round((t - FILTER_OFFSET_S) / period), held before
    the first and after the last: outputs `depth_image_<i>` per camera, `state_estimate`,
    `nominal_command`."""

    def __init__(self, inputs: ReplayInputs, period: float = CONTROL_PERIOD_S) -> None:
        super().__init__()
        self.set_name("bag_source")
        self.inputs, self.period = inputs, period
        for i in range(len(inputs.depth[0])):
            self.DeclareAbstractOutputPort(
                f"depth_image_{i}",
                lambda: AbstractValue.Make(ImageDepth32F()),
                self._image_calc(i),
            )
        self.DeclareVectorOutputPort(
            "state_estimate",
            inputs.states.shape[1],
            lambda context, out: out.SetFromVector(self.inputs.states[self.index(context)]),
        )
        self.DeclareVectorOutputPort(
            "nominal_command",
            inputs.nominals.shape[1],
            lambda context, out: out.SetFromVector(self.inputs.nominals[self.index(context)]),
        )

    def index(self, context: Context) -> int:
        k = int(round((context.get_time() - FILTER_OFFSET_S) / self.period))
        return min(max(k, 0), len(self.inputs.times) - 1)

    def _image_calc(self, camera: int) -> Any:
        def calc(context: Context, output: Any) -> None:
            depth = self.inputs.depth[self.index(context)][camera]
            image: Any = ImageDepth32F(depth.shape[1], depth.shape[0])
            image.mutable_data[:, :, 0] = depth
            output.set_value(image)

        return calc


class ReplayPublisher(LeafSystem):
    """Writes what the filter would have published at each decision (`cmd_vel_out`, its
    state) to a `McapRecorder`, stamped with the decision's bag time, and keeps it."""

    def __init__(self, recorder: McapRecorder, times: np.ndarray, command_size: int) -> None:
        super().__init__()
        self.set_name("replay_publisher")
        self.recorder, self.times = recorder, times
        self._command = self.DeclareVectorInputPort("command", command_size)
        self._nominal = self.DeclareVectorInputPort("nominal_command", command_size)
        self._diagnostics = self.DeclareVectorInputPort("diagnostics", len(DIAGNOSTIC_NAMES))
        self.commands: List[np.ndarray] = []
        self.nominals: List[np.ndarray] = []
        self.diagnostics: List[np.ndarray] = []
        self.DeclarePeriodicPublishEvent(CONTROL_PERIOD_S, RECORD_OFFSET_S, self._publish)

    def _publish(self, context: Context) -> None:
        k = len(self.commands)
        if k >= len(self.times):
            return
        t = float(self.times[k])
        command = np.array(self._command.Eval(context), np.float64)
        nominal = np.array(self._nominal.Eval(context), np.float64)
        diagnostics = np.array(self._diagnostics.Eval(context), np.float64)
        self.recorder.write(CMD_VEL_OUT_TOPIC, m.command_to_twist_stamped(command, t), t)
        state = m.filter_state_from_diagnostics(diagnostics, DIAGNOSTIC_NAMES)
        state.reason, state.health = filter_reason(state.values)
        self.recorder.write(STATE_TOPIC, m.filter_state_to_diagnostics(state, t), t)
        self.commands.append(command)
        self.nominals.append(nominal)
        self.diagnostics.append(diagnostics)


def bag_config(bag: Bag, config_path: Optional[str] = None) -> TeleopConfig:
    """The run's `TeleopConfig`: `config_path` if given, else the one the recording stored."""
    if config_path:
        return load_yaml(TeleopConfig, config_path).validate().resolved()
    if "config" not in bag.metadata:
        raise UserError(
            f"{bag.path}: the bag holds no nerfcbf_drake config (not recorded with --record): "
            "give the robot and filter with --config FILE"
        )
    return (
        load_yaml(TeleopConfig, text=bag.metadata["config"], what=f"{bag.path}'s config")
        .validate()
        .resolved()
    )


@dataclass
class ReplayResult:
    """The replayed decisions, and the recorded filtered commands if the bag has them."""

    times: np.ndarray
    nominals: np.ndarray
    commands: np.ndarray
    diagnostics: np.ndarray
    recorded: Optional[np.ndarray]
    summary: Dict[str, Any]


def replay(
    bag: Bag,
    out: "str | Path",
    config: TeleopConfig,
    predictor: str = "",
    map_path: str = "",
    topics: Optional[ReplayTopics] = None,
) -> ReplayResult:
    """Runs the filter of `config` over `bag` (see the module docstring); `predictor`
    (ground-truth or nerf) replaces the recorded run's, `map_path` its NeRF map."""
    import dataclasses

    from nerfcbf_drake.cache import check_writable
    from nerfcbf_drake.sim.diagram import filter_depth_ports, make_filter, rig_camera_names

    if predictor:
        config = dataclasses.replace(config, predictor=predictor).validate().resolved()
    if map_path:
        config = dataclasses.replace(config, map=map_path).validate().resolved()
    rig, model, controller = make_filter(config)
    names = rig_camera_names(rig)
    read = filter_depth_ports(rig, controller)
    used = [i for i, _ in read]
    if topics is None:
        topics = ReplayTopics([depth_topic(names[i]) for i in used])
    if len(topics.depth) != len(used):
        raise UserError(
            f"the filter reads {len(used)} depth camera(s) of rig {config.rig}, "
            f"{len(topics.depth)} depth topic(s) given"
        )
    cameras = [rig.cameras[i].camera for i in used]
    inputs = replay_inputs(bag, topics, cameras, model.state_size, model.command_size)

    out_dir = check_writable(out, "output directory (--out)")  # Made once the inputs read.
    publisher = _run_filter(
        controller, inputs, [port for _, port in read], model.command_size, out_dir
    )
    recorded = None
    if CMD_VEL_OUT_TOPIC in bag.topics:
        recorded = _recorded_commands(bag, inputs.times, model.command_size)
    result = ReplayResult(
        inputs.times,
        np.array(publisher.nominals),
        np.array(publisher.commands),
        np.array(publisher.diagnostics),
        recorded,
        {},
    )
    result.summary = _summary(bag, config, result)
    _write_outputs(out_dir, result, model.command_size)
    return result


def _run_filter(
    controller: Any,
    inputs: "ReplayInputs",
    depth_ports: Sequence[str],
    command_size: int,
    out_dir: Path,
) -> "ReplayPublisher":
    """Simulates `controller` fed by the bag's inputs (depth j into `depth_ports[j]`) and
    returns the publisher that recorded its decisions to out_dir/replay.mcap."""
    recorder = McapRecorder(out_dir / "replay.mcap")
    builder = DiagramBuilder()
    source = BagSource(inputs, controller.period)
    builder.AddSystem(source)
    builder.AddSystem(controller)
    publisher = ReplayPublisher(recorder, inputs.times, command_size)
    builder.AddSystem(publisher)
    for j, port in enumerate(depth_ports):
        builder.Connect(source.GetOutputPort(f"depth_image_{j}"), controller.GetInputPort(port))
    for name in ("state_estimate", "nominal_command"):
        builder.Connect(source.GetOutputPort(name), controller.GetInputPort(name))
    for name in ("command", "nominal_command", "diagnostics"):
        builder.Connect(controller.GetOutputPort(name), publisher.GetInputPort(name))
    simulator = Simulator(builder.Build())
    try:
        simulator.AdvanceTo((len(inputs.times) - 1) * controller.period + RECORD_OFFSET_S + 1e-6)
    finally:
        recorder.close()
    return publisher


def _recorded_commands(bag: Bag, times: np.ndarray, command_size: int) -> np.ndarray:
    """The recorded run's filtered command (cmd_vel_out) in force at each of `times`."""
    out_records = bag.messages(CMD_VEL_OUT_TOPIC, m.TWIST_STAMPED)
    newest = [_newest_at(out_records, int(round(t * 1e9))) for t in times]
    return np.array([m.twist_stamped_to_command(msg, command_size)[0] for msg in newest])


def _summary(bag: Bag, config: TeleopConfig, result: ReplayResult) -> Dict[str, Any]:
    col = {name: i for i, name in enumerate(DIAGNOSTIC_NAMES)}
    d = result.diagnostics
    summary: Dict[str, Any] = {
        "bag": str(bag.path),
        "robot": config.robot,
        "controller": config.controller,
        "predictor": config.predictor,
        "rig": config.rig,
        "decisions": int(len(result.times)),
        "intervened": int(np.sum(d[:, col["intervened"]] >= 0.5)),
        "infeasible": int(np.sum(d[:, col["infeasible"]] >= 0.5)),
        "faults": int(np.sum(d[:, col["fault"]] >= 0.5)),
        "h_min": float(np.nanmin(d[:, col["h"]])) if np.any(np.isfinite(d[:, col["h"]])) else None,
    }
    if result.recorded is not None:
        difference = np.abs(result.commands - result.recorded)
        summary["max_abs_difference_to_recorded_command"] = float(np.max(difference))
    return summary


def _write_outputs(out_dir: Path, result: ReplayResult, command_size: int) -> None:
    axes = m.COMMAND_AXES[command_size]
    header = ["t"] + [f"nominal_{a}" for a in axes] + [f"command_{a}" for a in axes]
    if result.recorded is not None:
        header += [f"recorded_{a}" for a in axes]
    header += ["h", "intervened"]
    h = DIAGNOSTIC_NAMES.index("h")
    intervened = DIAGNOSTIC_NAMES.index("intervened")
    with open(out_dir / "commands.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        for k, t in enumerate(result.times):
            row = [repr(float(t))] + [repr(float(v)) for v in result.nominals[k]]
            row += [repr(float(v)) for v in result.commands[k]]
            if result.recorded is not None:
                row += [repr(float(v)) for v in result.recorded[k]]
            row += [
                repr(float(result.diagnostics[k, h])),
                repr(float(result.diagnostics[k, intervened])),
            ]
            writer.writerow(row)
    summary = {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v)
        for k, v in result.summary.items()
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
