"""DDS publishers and subscribers as Drake systems, in the shape of Drake's
`LcmPublisherSystem` / `LcmSubscriberSystem` (and drake-ros's `RosPublisherSystem` /
`RosSubscriberSystem`), on a `dds.DdsInterface`.

Drake's LCM needs an `LcmInterfaceSystem` to pump its handle before each step; Cyclone
receives on its own threads, so the interface is a plain object shared by the systems and the
subscriber takes what arrived in its own update. Messages on the ports are `rosbags` message
objects; `MessageEncoder` / `MessageDecoder` turn vector ports into messages and back with a
`messages` conversion, so a diagram reads as

    filter.command -> MessageEncoder(command_to_twist_stamped) -> DdsPublisherSystem(cmd_vel)

Ports:
  DdsPublisherSystem   input  `message`       the message to publish (None: nothing sent);
  DdsSubscriberSystem  output `message`       the newest message received (None before any),
                       output `receive_time`  [context time it was taken] (NaN before any),
                       output `count`         [messages received so far];
  MessageEncoder       input  one vector port per name given; output `message`;
  MessageDecoder       input  `message`; output `value` (the default until a message).
"""

import math
from typing import Any, Callable, Mapping, Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, Context, LeafSystem

from nerfcbf_drake.ros2.dds import DdsInterface, Qos


class DdsPublisherSystem(LeafSystem):
    """Publishes its `message` input on ROS 2 `topic`: every `publish_period` seconds (at
    `publish_offset` into each period), or at every simulator step when the period is 0.

    Args:
        interface: the process's `DdsInterface`.
        topic: the ROS 2 topic (`cmd_vel_out` is DDS topic `rt/cmd_vel_out`).
        msgtype: the ROS 2 type, e.g. `geometry_msgs/msg/TwistStamped`.
        qos: `dds.command_qos()` (reliable, the default) or `dds.sensor_qos()` (best effort).
    """

    def __init__(
        self,
        interface: DdsInterface,
        topic: str,
        msgtype: str,
        qos: Optional[Qos] = None,
        publish_period: float = 0.0,
        publish_offset: float = 0.0,
    ) -> None:
        super().__init__()
        self.set_name(f"publisher({topic})")
        self.writer = interface.writer(topic, msgtype, qos)
        self.published = 0
        self._port = self.DeclareAbstractInputPort("message", AbstractValue.Make(None))
        if publish_period > 0:
            self.DeclarePeriodicPublishEvent(publish_period, publish_offset, self._publish)
        else:
            self.DeclarePerStepPublishEvent(self._publish)
        self.DeclareForcedPublishEvent(self._publish)

    def _publish(self, context: Context) -> None:
        message = self._port.Eval(context)
        if message is not None:
            self.writer.write(message)
            self.published += 1


class DdsSubscriberSystem(LeafSystem):
    """Takes what arrived on ROS 2 `topic` at every simulator step (or every `poll_period`
    seconds, at `poll_offset` into each period) and keeps the newest message with the time it
    was taken: the context's, or `clock(context)`'s (e.g. the wall clock, for a node whose
    ticks follow its inputs' arrival rather than simulated time).

    Args: as `DdsPublisherSystem`'s (`qos` must be compatible with the publisher's: a best
    effort reader matches any writer, a reliable one only reliable writers).
    """

    def __init__(
        self,
        interface: DdsInterface,
        topic: str,
        msgtype: str,
        qos: Optional[Qos] = None,
        poll_period: float = 0.0,
        poll_offset: float = 0.0,
        clock: Optional[Callable[[Context], float]] = None,
    ) -> None:
        super().__init__()
        self.set_name(f"subscriber({topic})")
        self.reader = interface.reader(topic, msgtype, qos)
        self.clock = clock
        self._message = self.DeclareAbstractState(AbstractValue.Make(None))
        # pydrake's stub types the array as float64 only; any array of numbers works.
        initial = BasicVector(np.array([math.nan, 0.0]))  # type: ignore[arg-type]
        self._received = self.DeclareDiscreteState(initial)
        if poll_period > 0:
            self.DeclarePeriodicUnrestrictedUpdateEvent(poll_period, poll_offset, self._poll)
        else:
            self.DeclarePerStepUnrestrictedUpdateEvent(self._poll)
        self.DeclareAbstractOutputPort(
            "message",
            lambda: AbstractValue.Make(None),
            self._calc_message,
            prerequisites_of_calc={self.abstract_state_ticket(self._message)},
        )
        self.DeclareVectorOutputPort(
            "receive_time",
            1,
            lambda context, out: self._calc_received(context, out, 0),
            prerequisites_of_calc={self.discrete_state_ticket(self._received)},
        )
        self.DeclareVectorOutputPort(
            "count",
            1,
            lambda context, out: self._calc_received(context, out, 1),
            prerequisites_of_calc={self.discrete_state_ticket(self._received)},
        )

    # pydrake's stubs take ints for state indices and objects for port values: Any here.
    def _calc_message(self, context: Any, output: Any) -> None:
        output.set_value(context.get_abstract_state(self._message).get_value())

    def _calc_received(self, context: Any, output: Any, i: int) -> None:
        output.SetAtIndex(0, context.get_discrete_state(self._received).GetAtIndex(i))

    def _poll(self, context: Any, state: Any) -> None:
        samples = self.reader.take()
        if not samples:
            return
        state.get_mutable_abstract_state(self._message).set_value(samples[-1].message())
        received = state.get_mutable_discrete_state(self._received)
        received.SetAtIndex(0, context.get_time() if self.clock is None else self.clock(context))
        received.SetAtIndex(1, received.GetAtIndex(1) + len(samples))


class MessageEncoder(LeafSystem):
    """Output `message` = `encode(t, **inputs)`: one vector input port per entry of `sizes`
    (name -> size), e.g. `MessageEncoder({"command": 3}, lambda t, command:
    messages.command_to_twist_stamped(command, t))`."""

    def __init__(
        self, sizes: Mapping[str, int], encode: Callable[..., Any], name: str = "encoder"
    ) -> None:
        super().__init__()
        self.set_name(name)
        self._encode = encode
        self._ports = {key: self.DeclareVectorInputPort(key, size) for key, size in sizes.items()}
        self.DeclareAbstractOutputPort("message", lambda: AbstractValue.Make(None), self._calc)  # type: ignore[arg-type]

    def _calc(self, context: Context, output: Any) -> None:
        values = {key: np.array(port.Eval(context)) for key, port in self._ports.items()}
        output.set_value(self._encode(context.get_time(), **values))


class MessageDecoder(LeafSystem):
    """Output `value` (`size` entries) = `decode(message)` of its `message` input, `default`
    while the input is None."""

    def __init__(
        self,
        size: int,
        decode: Callable[[Any], np.ndarray],
        default: Optional[np.ndarray] = None,
        name: str = "decoder",
    ) -> None:
        super().__init__()
        self.set_name(name)
        self._decode = decode
        self._default = np.zeros(size) if default is None else np.asarray(default, np.float64)
        self._port = self.DeclareAbstractInputPort("message", AbstractValue.Make(None))
        self.DeclareVectorOutputPort("value", size, self._calc)

    def _calc(self, context: Context, output: Any) -> None:
        message = self._port.Eval(context)
        output.SetFromVector(self._default if message is None else self._decode(message))
