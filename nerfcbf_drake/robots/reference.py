"""The reference generator: the top-level model integrated from the filter's 10 Hz commands.

In the two-level architecture the filter commands a simplified model and a low-level
controller makes the real vehicle track that model's state. `ReferenceGenerator` latches the
filter's command at each tick's move phase (`timing.PLANT_OFFSET_S`) and evaluates the model
*within* the period: its reference at time t is `model.step(x_k, u_k, t - t_k)`, so it meets
the filter's own prediction x_{k+1} = step(x_k, u_k, dt) exactly at the next tick and moves
continuously in between. Velocity, acceleration and yaw rate are the reference's time
derivatives (central differences of `step` in its time argument), the controllers'
feed-forward.

Ports:
  input  `command`    the top-level command (the model's command layout);
  output `state`      the top-level state at the end of the current period (x_{k+1}: what a
                      planar plant's `state` reads over the same period);
  output `reference`  [p (3), v (3), a (3), yaw, yaw_rate] at the context time (world frame).
"""

import numpy as np
import numpy.typing as npt
from pydrake.systems.framework import BasicVector, Context, LeafSystem

from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.timing import CONTROL_PERIOD_S, PLANT_OFFSET_S

REFERENCE_SIZE = 11  # [p (3), v (3), a (3), yaw, yaw_rate].
_FD_STEP_S = 1e-4  # Central-difference step of the derivatives, seconds.


def reference_at(
    model: PlanarModel, states: npt.ArrayLike, commands: npt.ArrayLike, tau: float, length: float
) -> np.ndarray:
    """(N, 11) reference [p, v, a, yaw, yaw_rate] a time `tau` into a period of `length` s
    that started at `states` (N, S) under `commands` (N, C). The derivatives are taken inside
    the period (their stencil is kept within [0, length]); a period shorter than the stencil
    (the initial one, a few ms) reads a zero velocity and acceleration."""
    tau = float(np.clip(tau, 0.0, length))
    x = model.step(states, commands, tau)
    out = np.zeros((x.shape[0], REFERENCE_SIZE))
    out[:, :3] = x[:, :3]
    out[:, 9] = x[:, 3]
    h = _FD_STEP_S
    if length >= 2.0 * h:
        c = min(max(tau, h), length - h)
        mid = x if c == tau else model.step(states, commands, c)
        lo, hi = model.step(states, commands, c - h), model.step(states, commands, c + h)
        out[:, 3:6] = (hi[:, :3] - lo[:, :3]) / (2.0 * h)
        out[:, 6:9] = (hi[:, :3] - 2.0 * mid[:, :3] + lo[:, :3]) / h**2
        out[:, 10] = (hi[:, 3] - lo[:, 3]) / (2.0 * h)
    return out


class ReferenceGenerator(LeafSystem):
    """The top-level `model` stepped from the latched command, evaluated continuously.

    Args:
        model: the top-level model the filter reasons with.
        initial_state: the model's state at t = 0 (its size must match the model).
        period: the control period, seconds.
        offset: the time of the first latch, seconds (the tick's move phase).
    """

    def __init__(
        self,
        model: PlanarModel,
        initial_state: npt.ArrayLike | None = None,
        period: float = CONTROL_PERIOD_S,
        offset: float = PLANT_OFFSET_S,
    ) -> None:
        super().__init__()
        self.model = model
        self.period = period
        self.set_name(f"{model.name}_reference")
        s, c = model.state_size, model.command_size
        self._s, self._c = s, c
        x0 = np.zeros(s) if initial_state is None else np.asarray(initial_state, np.float64)
        if x0.shape != (s,):
            raise ValueError(
                f"{model.name}: initial state must have {s} entries {model.state_names}, "
                f"got shape {x0.shape}"
            )
        # [x_k (S), u_k (C), t_k, period length]; the first period runs from 0 to `offset`.
        initial = np.concatenate([x0, np.zeros(c), [0.0, offset]])
        # pydrake's stubs mistype numpy arguments (the shape read as float64).
        self._index = self.DeclareDiscreteState(BasicVector(initial))  # type: ignore[arg-type]
        self.DeclareVectorInputPort("command", c)
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._latch)
        self.DeclareVectorOutputPort(
            "state", s, self._calc_state, prerequisites_of_calc={self.xd_ticket()}
        )
        self.DeclareVectorOutputPort(
            "reference",
            REFERENCE_SIZE,
            self._calc_reference,
            prerequisites_of_calc={self.xd_ticket(), self.time_ticket()},
        )

    def set_state(self, context: Context, state: npt.ArrayLike) -> None:
        """Restarts the reference at `state` (a start pose) at the context's time."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self._s,):
            raise ValueError(
                f"{self.model.name}: state must have {self._s} entries, got shape {state.shape}"
            )
        value = np.concatenate([state, np.zeros(self._c), [context.get_time(), 0.0]])
        context.SetDiscreteState(self._index, value)  # type: ignore[call-overload]

    def _split(self, context: Context) -> tuple[np.ndarray, np.ndarray, float, float]:
        v = context.get_discrete_state_vector().get_value()  # The one discrete group.
        s, c = self._s, self._c
        return v[:s], v[s : s + c], float(v[s + c]), float(v[s + c + 1])

    def _latch(self, context, discrete_state):
        x_k, u_k, t_k, length = self._split(context)
        u = self.get_input_port(0).Eval(context)
        if not np.all(np.isfinite(u)):
            raise RuntimeError(f"{self.get_name()}: command is not finite: {u}")
        x_next = self.model.step(x_k, u_k, length)[0]
        value = np.concatenate([x_next, u, [context.get_time(), self.period]])
        discrete_state.set_value(self._index, value)

    def _calc_state(self, context, output):
        x_k, u_k, _, length = self._split(context)
        output.SetFromVector(self.model.step(x_k, u_k, length)[0])

    def _calc_reference(self, context, output):
        x_k, u_k, t_k, length = self._split(context)
        output.SetFromVector(
            reference_at(self.model, x_k, u_k, context.get_time() - t_k, length)[0]
        )
