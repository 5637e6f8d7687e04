"""`FrameStateHistory`: the state at the tick a (late or dropped) depth frame shows.

A real depth sensor's frame can be older than the control tick (`depth_noise`'s latency and
frame drops; its `frame_time` output names the tick the frame shows). The filter must place
that frame's surfaces from where it was taken, not from where the robot is now
(`safety.filter.CbfFilter`'s `frame_state`). With NeRF foresight `NerfSlam` knows that state
(its `frame_state_estimate`, the frame tracked at its own time); with ground-truth foresight
this system remembers the true state of each recent tick and looks up the frame's.

Ports:
  input  `state`        the state the filter reads (the plant's, for ground truth);
  input  `frame_time`   [t] of the frame's pose (`DepthSensorModel.frame_time`);
  output `frame_state`  the state at that tick: the current input when the frame shows this
                        tick (bit-identical to no history), the remembered one for an older
                        frame; the oldest remembered when the frame is older still, and the
                        current input before any frame has arrived (-inf: the filter brakes
                        on such a frame anyway, `depth_validity`).

The history is recorded once per period between the filter's read and the plant's step
(`SENSOR_MEMORY_OFFSET_S`), so it holds the state each tick's filter saw; `max_ticks` ticks
are kept.
"""

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import (
    DiagramBuilder,
    LeafSystem,
    OutputPort,
)

from nerfcbf_drake.timing import CONTROL_PERIOD_S, SENSOR_MEMORY_OFFSET_S


class FrameStateHistory(LeafSystem):
    """The state at a frame's tick (see the module docstring)."""

    def __init__(
        self,
        state_size: int,
        period: float = CONTROL_PERIOD_S,
        offset: float = SENSOR_MEMORY_OFFSET_S,
        max_ticks: int = 50,
    ) -> None:
        super().__init__()
        self.set_name("frame_state_history")
        if max_ticks < 1:
            raise ValueError(f"frame state history max_ticks must be >= 1, got {max_ticks}")
        self.period = float(period)
        self.max_ticks = int(max_ticks)
        self.DeclareVectorInputPort("state", state_size)
        self.DeclareVectorInputPort("frame_time", 1)
        self._history_index = self.DeclareAbstractState(AbstractValue.Make({}))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._remember)
        self.DeclareVectorOutputPort(
            "frame_state", state_size, self._calc, prerequisites_of_calc={self.all_sources_ticket()}
        )

    def _tick(self, t: float) -> int:
        return int(math.floor(t / self.period + 1e-6))

    def _remember(self, context, state):
        history = dict(context.get_abstract_state(self._history_index).get_value())
        tick = self._tick(context.get_time())
        history[tick] = np.array(self.get_input_port(0).Eval(context), dtype=np.float64)
        for old in [k for k in history if k <= tick - self.max_ticks]:
            del history[old]
        state.get_mutable_abstract_state(self._history_index).set_value(history)

    def _calc(self, context, output):
        current = self.get_input_port(0).Eval(context)
        frame_time = float(self.get_input_port(1).Eval(context)[0])
        tick = self._tick(context.get_time())
        frame_tick = int(round(frame_time / self.period)) if np.isfinite(frame_time) else None
        history = context.get_abstract_state(self._history_index).get_value()
        if frame_tick is None or frame_tick >= tick or not history:
            output.SetFromVector(current)
        elif frame_tick in history:
            output.SetFromVector(history[frame_tick])
        else:
            output.SetFromVector(history[min(history)])


def AddFrameStateHistory(
    builder: DiagramBuilder,
    state: OutputPort,
    frame_time: OutputPort,
    period: float = CONTROL_PERIOD_S,
) -> FrameStateHistory:
    """Adds a `FrameStateHistory` reading `state` and `frame_time`; returns it."""
    system = FrameStateHistory(state.size(), period)
    builder.AddSystem(system)
    builder.Connect(state, system.GetInputPort("state"))
    builder.Connect(frame_time, system.GetInputPort("frame_time"))
    return system
