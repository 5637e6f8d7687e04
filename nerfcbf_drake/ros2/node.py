"""The safety filter as a ROS 2 node: subscribe depth, odometry and the nominal command,
publish the filtered command and the filter's state (`diagrams.ros2_filter`).

    depth per camera ─┐                     ┌─> cmd_vel_out (TwistStamped, reliable)
    odom ─────────────┼─> SourceGuard ──> filter
    cmd_vel_in ───────┘   (timeouts,        └─> safety_filter/state (DiagnosticArray)
                          order, sizes)

Topic and parameter names follow Nav2's Collision Monitor where they mean the same thing
(`cmd_vel_in`, `cmd_vel_out`, `source_timeout`, a state topic); frames follow REP 103 / 105.
The node ticks when its inputs arrive (`run_on_arrival`): it waits for a new depth image of
every camera and a new odometry, then runs one tick (latch, filter, publish) at once, so the
command answers the newest frame instead of waiting for a fixed clock's next tick; with no new
frame it ticks anyway after one period, and the inputs' ages (wall clock) decide. A decision
that ran past the next frame's arrival is withheld (`LateDecision`): it answers a state the
robot has left, and the robot's command timeout brakes it instead.
`SourceGuard` latches the inputs at each tick's estimate phase and decides whether the filter
may trust them: a source older than `source_timeout` or never received, stamps out of order,
an image whose encoding or size does not fit, a camera info whose intrinsics differ from the
filter's camera — each makes the filter brake (its `tracking_ok` input: the model's brake
command, the step flagged a fault), and the state's `health` names the input and why; never the
last unfiltered command. A nominal command older than `cmd_vel_timeout` reads as zero (stop),
as a teleop that went quiet should.
"""

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.ros2.dds import DdsInterface, RosReader, command_qos, sensor_qos
from nerfcbf_drake.ros2.record import RECORD_OFFSET_S, filter_reason
from nerfcbf_drake.ros2.systems import DdsPublisherSystem, DdsSubscriberSystem, MessageEncoder
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES, SafetyController
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.timing import CONTROL_PERIOD_S, ESTIMATE_OFFSET_S

POLL_PERIOD_S = 0.01  # How often the subscribers take what arrived (receive-time resolution).


@dataclass
class NodeTopics:
    """The node's ROS 2 topics (`depth`: one per camera the filter reads, in rig order)."""

    depth: List[str]
    camera_info: List[str] = field(default_factory=list)  # Empty: not checked.
    odom: str = "odom"
    cmd_vel_in: str = "cmd_vel_in"
    cmd_vel_out: str = "cmd_vel_out"
    state: str = "safety_filter/state"


@dataclass
class NodeTimeouts:
    """Seconds after which an input counts as gone."""

    source_timeout: float = 0.15  # Depth and odometry: older -> brake (within 2 ticks).
    cmd_vel_timeout: float = 0.5  # The nominal: older -> zero.


@dataclass
class GuardedInputs:
    """What the filter reads at one tick, and whether it may trust it."""

    depth: List[np.ndarray]
    state: np.ndarray
    nominal: np.ndarray
    health: str = "ok"  # "ok", or "<topic>: why".

    @property
    def healthy(self) -> bool:
        return self.health == "ok"


class SourceGuard(LeafSystem):
    """Latches the node's inputs every `period` at the estimate phase and checks them.

    Ports:
      inputs  `<source>_message`, `<source>_receive_time` per source: `depth_<i>`, optional
              `camera_info_<i>`, `odom`, `cmd_vel_in` (a `DdsSubscriberSystem`'s outputs);
      outputs `depth_image_<i>` (ImageDepth32F), `state_estimate`, `nominal_command`,
              `healthy` ([1] or [0]: the filter's `tracking_ok`), `health` (str).
    """

    def __init__(
        self,
        topics: NodeTopics,
        cameras: Sequence[PinholeCameraConfig],
        state_size: int,
        command_size: int,
        timeouts: Optional[NodeTimeouts] = None,
        period: float = CONTROL_PERIOD_S,
        clock: Optional[Callable[[Context], float]] = None,
    ) -> None:
        super().__init__()
        self.set_name("source_guard")
        self.clock = clock  # Ages are read on it (None: the context's time), as receive times.
        self.topics, self.cameras = topics, list(cameras)
        self.state_size, self.command_size = state_size, command_size
        self.timeouts = timeouts or NodeTimeouts()
        self.sources = [f"depth_{i}" for i in range(len(cameras))]
        self.sources += [f"camera_info_{i}" for i in range(len(topics.camera_info))]
        self.sources += ["odom", "cmd_vel_in"]
        self._ports = {
            s: (
                self.DeclareAbstractInputPort(f"{s}_message", AbstractValue.Make(None)),
                self.DeclareVectorInputPort(f"{s}_receive_time", 1),
            )
            for s in self.sources
        }
        initial = self._blank("no input yet")
        self._latched = self.DeclareAbstractState(AbstractValue.Make(initial))
        self._stamps = self.DeclareAbstractState(AbstractValue.Make({}))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, ESTIMATE_OFFSET_S, self._latch)
        for i in range(len(cameras)):
            self.DeclareAbstractOutputPort(
                f"depth_image_{i}", lambda: AbstractValue.Make(ImageDepth32F()), self._depth_calc(i)
            )
        self.DeclareVectorOutputPort("state_estimate", state_size, self._calc_state)
        self.DeclareVectorOutputPort("nominal_command", command_size, self._calc_nominal)
        self.DeclareVectorOutputPort("healthy", 1, self._calc_healthy)
        self.DeclareAbstractOutputPort(
            "health", lambda: AbstractValue.Make("ok"), self._calc_health
        )

    def topic(self, source: str) -> str:
        """The ROS 2 topic of a source."""
        kind, _, index = source.rpartition("_")
        if kind == "depth":
            return self.topics.depth[int(index)]
        if kind == "camera_info":
            return self.topics.camera_info[int(index)]
        return getattr(self.topics, source)

    def _blank(self, health: str) -> GuardedInputs:
        depth = [np.zeros(c.shape, np.float32) for c in self.cameras]  # Braking anyway.
        return GuardedInputs(depth, np.zeros(self.state_size), np.zeros(self.command_size), health)

    def _get(self, context: Any) -> GuardedInputs:
        return context.get_abstract_state(self._latched).get_value()

    # pydrake's stubs type outputs as object and arrays as float64 only: Any here.
    def _calc_state(self, context: Any, output: Any) -> None:
        output.SetFromVector(self._get(context).state)

    def _calc_nominal(self, context: Any, output: Any) -> None:
        output.SetFromVector(self._get(context).nominal)

    def _calc_healthy(self, context: Any, output: Any) -> None:
        output.SetAtIndex(0, 1.0 if self._get(context).healthy else 0.0)

    def _calc_health(self, context: Any, output: Any) -> None:
        output.set_value(self._get(context).health)

    def _depth_calc(self, i: int) -> Any:
        def calc(context: Context, output: Any) -> None:
            depth = self._get(context).depth[i]
            image: Any = ImageDepth32F(depth.shape[1], depth.shape[0])
            image.mutable_data[:, :, 0] = depth
            output.set_value(image)

        return calc

    def _latch(self, context: Any, state: Any) -> None:
        stamps: Dict[str, float] = dict(context.get_abstract_state(self._stamps).get_value())
        result = self.check(context, stamps)
        state.get_mutable_abstract_state(self._latched).set_value(result)
        state.get_mutable_abstract_state(self._stamps).set_value(stamps)

    def check(self, context: Any, stamps: Dict[str, float]) -> GuardedInputs:
        """The inputs at this tick, or a blank with the first fault found (`stamps`: the
        newest header stamp seen per source, updated)."""
        now = context.get_time() if self.clock is None else self.clock(context)
        messages: Dict[str, Any] = {}
        for source in self.sources:
            port, time_port = self._ports[source]
            message: Any = port.Eval(context)
            received = float(np.asarray(time_port.Eval(context))[0])
            topic = self.topic(source)
            timeout = self.timeouts.source_timeout
            if source == "cmd_vel_in":
                timeout = self.timeouts.cmd_vel_timeout
            if message is None or not math.isfinite(received):
                if source == "cmd_vel_in":
                    messages[source] = None  # No nominal yet: stand still.
                    continue
                return self._blank(f"{topic}: never received")
            if now - received > timeout:
                if source == "cmd_vel_in":
                    messages[source] = None  # The teleop went quiet: stop.
                    continue
                return self._blank(f"{topic}: older than source_timeout ({now - received:.3f} s)")
            stamp = m.stamp_seconds(message.header.stamp)
            if stamp < stamps.get(source, -math.inf):
                return self._blank(f"{topic}: stamps out of order")
            stamps[source] = stamp
            messages[source] = message
        try:
            depth = [
                m.image_to_depth(messages[f"depth_{i}"], c) for i, c in enumerate(self.cameras)
            ]
            for i in range(len(self.topics.camera_info)):
                m.check_camera_info(messages[f"camera_info_{i}"], self.cameras[i])
            state = m.odometry_to_state(messages["odom"], self.state_size)
            nominal = (
                np.zeros(self.command_size)
                if messages["cmd_vel_in"] is None
                else m.twist_stamped_to_command(messages["cmd_vel_in"], self.command_size)[0]
            )
        except m.MessageError as e:
            return self._blank(f"{e}")
        return GuardedInputs(depth, state, nominal)


LATE_HEALTH = "decision late: a newer frame arrived while it ran; command withheld"


class LateDecision:
    """Whether the decision being published is late: a newer frame (depth or odometry) came
    in after the inputs were latched, so the command answers a state the robot has left.
    Published anyway, it would move the robot from a state it was not decided for, which the
    discrete CBF does not allow; withheld, the robot's command timeout brakes it."""

    def __init__(self, readers: Sequence[RosReader]) -> None:
        self.readers = list(readers)
        self.withheld = 0

    def __call__(self) -> bool:
        return any(reader.wait(0.0) for reader in self.readers)


class FilterStateEncoder(LeafSystem):
    """Output `message`: the filter's state (`messages.filter_state_to_diagnostics`) from its
    `diagnostics` and the guard's `health` (or `LATE_HEALTH` where `late()` says so)."""

    def __init__(
        self,
        stamp: Callable[[float], float],
        hardware_id: str = "visual_cbf_filter",
        late: Optional[Callable[[], bool]] = None,
    ) -> None:
        super().__init__()
        self.set_name("filter_state_encoder")
        self.stamp, self.hardware_id = stamp, hardware_id
        self.late = late
        self._diagnostics = self.DeclareVectorInputPort("diagnostics", len(DIAGNOSTIC_NAMES))
        self._health = self.DeclareAbstractInputPort("health", AbstractValue.Make("ok"))
        self.DeclareAbstractOutputPort("message", lambda: AbstractValue.Make(None), self._calc)  # type: ignore[arg-type]

    def _calc(self, context: Context, output: Any) -> None:
        values = np.array(self._diagnostics.Eval(context), np.float64)
        state = m.filter_state_from_diagnostics(values, DIAGNOSTIC_NAMES)
        state.reason, _ = filter_reason(state.values)
        state.health = str(self._health.Eval(context))
        if state.health == "ok" and self.late is not None and self.late():
            state.health = LATE_HEALTH
        if state.health != "ok":
            state.reason = f"braking: {state.health}"
        stamp = self.stamp(context.get_time())
        output.set_value(m.filter_state_to_diagnostics(state, stamp, self.hardware_id))


def tick_stamp(t: float) -> float:
    """The header stamp of what is published at context time `t`: its tick (simulation time;
    the CLI stamps with the wall clock instead, as ROS time)."""
    return math.floor(t / CONTROL_PERIOD_S) * CONTROL_PERIOD_S


# A best-effort reader matches best-effort and reliable writers (camera drivers differ); the
# nominal command is reliable, as ROS 2's default.
_SOURCE_TYPES = {
    "depth": (m.IMAGE, sensor_qos),
    "camera_info": (m.CAMERA_INFO, sensor_qos),
    "odom": (m.ODOMETRY, sensor_qos),
    "cmd_vel_in": (m.TWIST_STAMPED, command_qos),
}


@dataclass
class FilterNode:
    """Handles to a built filter node's systems."""

    diagram: Diagram
    controller: SafetyController
    guard: SourceGuard
    subscribers: Dict[str, DdsSubscriberSystem]
    cmd_vel_out: DdsPublisherSystem
    state: DdsPublisherSystem
    late: "LateDecision"

    @property
    def frame_readers(self) -> List[RosReader]:
        """The readers a tick waits for (`run_on_arrival`): each camera's depth, odometry."""
        return self.late.readers


def build_filter_node(
    interface: DdsInterface,
    controller: SafetyController,
    cameras: Sequence[PinholeCameraConfig],
    depth_ports: Sequence[str],
    topics: NodeTopics,
    timeouts: Optional[NodeTimeouts] = None,
    stamp: Callable[[float], float] = tick_stamp,
    clock: Optional[Callable[[Context], float]] = None,
) -> FilterNode:
    """The node's diagram around `controller` (`depth_ports`: its depth input port per camera,
    in the order of `cameras` and `topics.depth`; `stamp`: context time of a publication ->
    its header stamp; `clock`: what receive times and ages are read on, None for the
    context's time, `wall_clock` for a node run by `run_on_arrival`)."""
    builder = DiagramBuilder()
    model = controller.model
    guard = SourceGuard(
        topics, cameras, model.state_size, model.command_size, timeouts, clock=clock
    )
    builder.AddSystem(guard)
    builder.AddSystem(controller)
    subscribers: Dict[str, DdsSubscriberSystem] = {}
    for source in guard.sources:
        msgtype, qos = _SOURCE_TYPES[source.rstrip("0123456789").rstrip("_")]
        subscriber = DdsSubscriberSystem(
            interface, guard.topic(source), msgtype, qos(), POLL_PERIOD_S, clock=clock
        )
        subscriber.set_name(f"subscriber_{source}")
        builder.AddSystem(subscriber)
        builder.Connect(
            subscriber.GetOutputPort("message"), guard.GetInputPort(f"{source}_message")
        )
        builder.Connect(
            subscriber.GetOutputPort("receive_time"), guard.GetInputPort(f"{source}_receive_time")
        )
        subscribers[source] = subscriber
    for i, port in enumerate(depth_ports):
        builder.Connect(guard.GetOutputPort(f"depth_image_{i}"), controller.GetInputPort(port))
    for name in ("state_estimate", "nominal_command"):
        builder.Connect(guard.GetOutputPort(name), controller.GetInputPort(name))
    builder.Connect(guard.GetOutputPort("healthy"), controller.GetInputPort("tracking_ok"))

    late = LateDecision(
        [subscribers[s].reader for s in guard.sources if s.startswith("depth_") or s == "odom"]
    )

    def encode_command(t: float, command: np.ndarray) -> Any:
        if late():
            late.withheld += 1
            return None  # Not published: the robot's command timeout brakes it.
        return m.command_to_twist_stamped(command, stamp(t))

    encoder = MessageEncoder(
        {"command": model.command_size}, encode_command, name="cmd_vel_out_encoder"
    )
    builder.AddSystem(encoder)
    builder.Connect(controller.GetOutputPort("command"), encoder.GetInputPort("command"))
    cmd_vel_out = DdsPublisherSystem(
        interface,
        topics.cmd_vel_out,
        m.TWIST_STAMPED,
        command_qos(),
        CONTROL_PERIOD_S,
        RECORD_OFFSET_S,
    )
    builder.AddSystem(cmd_vel_out)
    builder.Connect(encoder.GetOutputPort("message"), cmd_vel_out.GetInputPort("message"))
    state_encoder = FilterStateEncoder(stamp, late=late)
    builder.AddSystem(state_encoder)
    builder.Connect(
        controller.GetOutputPort("diagnostics"), state_encoder.GetInputPort("diagnostics")
    )
    builder.Connect(guard.GetOutputPort("health"), state_encoder.GetInputPort("health"))
    state = DdsPublisherSystem(
        interface,
        topics.state,
        m.DIAGNOSTIC_ARRAY,
        command_qos(),
        CONTROL_PERIOD_S,
        RECORD_OFFSET_S,
    )
    builder.AddSystem(state)
    builder.Connect(state_encoder.GetOutputPort("message"), state.GetInputPort("message"))
    diagram = builder.Build()
    diagram.set_name("ros2_filter")
    return FilterNode(diagram, controller, guard, subscribers, cmd_vel_out, state, late)


def wall_clock(context: Context) -> float:
    """Seconds on the monotonic wall clock (a `build_filter_node` clock)."""
    return time.monotonic()


def run_on_arrival(
    node: FilterNode,
    simulator: Simulator,
    duration: float,
    period: float = CONTROL_PERIOD_S,
) -> int:
    """Runs `node` (built with `clock=wall_clock`) tick by tick as its frames arrive, until
    its context reaches `duration`; returns the ticks run.

    Each tick first waits for a new sample on every `node.frame_readers` reader, at most until
    one `period` after the last tick began (a camera that stopped still gets ticks, and its
    age brakes the robot within two periods), and no earlier than half a period after it (a
    faster camera is decided on at most twice per period). The tick then runs at once, not
    paced by a clock: the subscribers take what arrived, the guard latches it, the filter
    decides and the command is published, so its latency is the filter's step, not the wait
    for a fixed clock's next tick. The context's time counts ticks (one `period` each);
    ages are read on the wall clock."""
    context = simulator.get_context()
    tick = int(math.ceil(context.get_time() / period - 1e-9))  # The next tick not yet run.
    last = time.monotonic() - period
    ticks = 0
    while tick * period <= duration + 1e-9:
        time.sleep(max(0.0, last + 0.5 * period - time.monotonic()))
        deadline = last + period
        for reader in node.frame_readers:
            reader.wait(deadline - time.monotonic())
        last = time.monotonic()
        simulator.AdvanceTo(tick * period + RECORD_OFFSET_S + 1e-6)
        tick += 1
        ticks += 1
    return ticks
