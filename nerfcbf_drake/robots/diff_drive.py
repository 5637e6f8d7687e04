"""The differential-drive base: a wheeled robot with mass, inertia and wheel-torque limits.

`DiffDrivePlant` (continuous) rolls without slip: state [x, y, z, yaw, v, omega] (z fixed,
the base moves at its rig's height as the planar robots do), inputs the two wheel torques
[tau_left, tau_right], each clamped to +-`max_wheel_torque`:

    m v' = (tau_r + tau_l) / r,    I omega' = b (tau_r - tau_l) / r,
    x' = v cos(yaw),  y' = v sin(yaw),  yaw' = omega

(r the wheel radius, b half the track; the wheels' own inertia is folded into m and I).

`DiffDriveController` (discrete, `gains.rate_hz`) tracks a reference [p, v, a, yaw, yaw_rate]
(the Dubins model integrated by `reference.ReferenceGenerator`): Kanayama et al.'s tracking law
(1990; the heading term scaled by |v_ref| so that it also converges when reversing) turns the
pose error in the base's frame into desired (v, omega), and a velocity loop
with the reference's acceleration as feed-forward turns those into wheel torques.

`derivatives` and `control` are batched numpy functions the Drake systems and the batched
tracking measurement (`tracking`) share.
"""

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Cylinder,
    FrameId,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    MakePhongIllustrationProperties,
    SceneGraph,
    SourceId,
)
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, Context, ContinuousState, LeafSystem

from nerfcbf_drake.robots.pose import planar_pose_to_X_WB

STATE_SIZE = 6  # [x, y, z, yaw, v, omega].
BODY_COLOR = (0.3, 0.7, 0.3, 1.0)  # RGBA.


@dataclass(frozen=True)
class DiffDriveParams:
    """The base's physical constants and wheel-torque limit."""

    mass: float = 8.0  # kg, wheels included.
    yaw_inertia: float = 0.12  # kg m^2 about the vertical, wheels included.
    wheel_radius: float = 0.05  # m.
    half_track: float = 0.12  # m, centre to each wheel.
    max_wheel_torque: float = 0.5  # N m per wheel.
    body_radius: float = 0.15  # m; the base as a sphere about its camera centre.

    @property
    def max_acceleration(self) -> float:
        """The largest linear acceleration (both wheels at full torque), m/s^2."""
        return 2.0 * self.max_wheel_torque / (self.wheel_radius * self.mass)

    @property
    def max_angular_acceleration(self) -> float:
        """The largest yaw acceleration (wheels at opposite full torque), rad/s^2."""
        return (
            2.0 * self.max_wheel_torque * self.half_track / (self.wheel_radius * self.yaw_inertia)
        )


@dataclass(frozen=True)
class DiffDriveGains:
    """The tracking controller's gains."""

    rate_hz: float = 200.0
    k_x: float = 2.0  # 1/s, along-track error -> speed.
    k_y: float = 5.0  # 1/m^2, cross-track error -> turn rate (scaled by the speed).
    k_theta: float = 2.0  # 1/m, heading error -> turn rate (scaled by |speed|).
    k_v: float = 10.0  # 1/s, speed loop.
    k_omega: float = 20.0  # 1/s, turn-rate loop.
    max_speed: float = 1.5  # m/s, the desired speed's bound (catching up after a lag).
    max_yaw_rate: float = 4.0  # rad/s, the desired turn rate's bound.

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def offset(self) -> float:
        """The first update's time: 1 ms before the end of the first period, so that no
        update falls on a tick's phases (0-2.5 ms after it, `timing`) at these rates."""
        return self.period - 0.001


def derivatives(params: DiffDriveParams, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, 6) time derivatives for states (N, 6) and wheel torques (N, 2) [left, right]."""
    tau = np.clip(u, -params.max_wheel_torque, params.max_wheel_torque)
    r, b = params.wheel_radius, params.half_track
    out = np.zeros_like(x)
    out[:, 0] = x[:, 4] * np.cos(x[:, 3])
    out[:, 1] = x[:, 4] * np.sin(x[:, 3])
    out[:, 3] = x[:, 5]
    out[:, 4] = (tau[:, 0] + tau[:, 1]) / (r * params.mass)
    out[:, 5] = b * (tau[:, 1] - tau[:, 0]) / (r * params.yaw_inertia)
    return out


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def control(
    params: DiffDriveParams, gains: DiffDriveGains, x: np.ndarray, reference: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Wheel torques (N, 2) tracking `reference` (N, 11) from states (N, 6), and (N,) True
    where a wheel's torque was clamped."""
    yaw, yaw_r = x[:, 3], reference[:, 9]
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = reference[:, 0] - x[:, 0], reference[:, 1] - x[:, 1]
    e_x, e_y = c * dx + s * dy, -s * dx + c * dy
    e_th = _wrap(yaw_r - yaw)
    heading_r = np.stack([np.cos(yaw_r), np.sin(yaw_r)], axis=1)
    v_r = np.einsum("ni,ni->n", reference[:, 3:5], heading_r)  # signed forward speed.
    a_r = np.einsum("ni,ni->n", reference[:, 6:8], heading_r)
    omega_r = reference[:, 10]
    v_d = np.clip(v_r * np.cos(e_th) + gains.k_x * e_x, -gains.max_speed, gains.max_speed)
    omega_d = np.clip(
        omega_r + v_r * gains.k_y * e_y + np.abs(v_r) * gains.k_theta * np.sin(e_th),
        -gains.max_yaw_rate,
        gains.max_yaw_rate,
    )
    accel = a_r + gains.k_v * (v_d - x[:, 4])
    alpha = gains.k_omega * (omega_d - x[:, 5])
    r, b = params.wheel_radius, params.half_track
    tau_sum = params.mass * r * accel
    tau_diff = params.yaw_inertia * r * alpha / b
    raw = np.stack([0.5 * (tau_sum - tau_diff), 0.5 * (tau_sum + tau_diff)], axis=1)
    tau = np.clip(raw, -params.max_wheel_torque, params.max_wheel_torque)
    return tau, np.any(tau != raw, axis=1)


class DiffDrivePlant(LeafSystem):
    """The base's rigid-body dynamics (module docstring), continuous.

    Ports: input `wheel_torque` (2: left, right); outputs `state` (6), `pose` (X_WB) and, with
    a `scene_graph`, `geometry_pose` (its body frame, an illustration-only cylinder).
    """

    def __init__(
        self,
        params: DiffDriveParams | None = None,
        initial_state: npt.ArrayLike | None = None,
        scene_graph: SceneGraph | None = None,
        name: str = "diff_drive",
    ) -> None:
        super().__init__()
        self.set_name(f"{name}_plant")
        self.params = params or DiffDriveParams()
        x0 = np.zeros(STATE_SIZE) if initial_state is None else np.asarray(initial_state, float)
        if x0.shape != (STATE_SIZE,):
            raise ValueError(f"diff-drive state must have {STATE_SIZE} entries, got {x0.shape}")
        index = self.DeclareContinuousState(BasicVector(x0))  # type: ignore[arg-type]
        self.DeclareVectorInputPort("wheel_torque", 2)
        self.DeclareStateOutputPort("state", index)
        self.DeclareAbstractOutputPort(
            "pose",
            lambda: AbstractValue.Make(RigidTransform()),
            self._calc_pose,
            prerequisites_of_calc={self.xc_ticket()},
        )
        self.source_id: SourceId | None = None
        self.body_frame_id: FrameId | None = None
        if scene_graph is not None:
            self.source_id = scene_graph.RegisterSource(name)
            self.body_frame_id = scene_graph.RegisterFrame(
                self.source_id, GeometryFrame("robot_body")
            )
            body = GeometryInstance(
                RigidTransform(), Cylinder(self.params.body_radius, 0.1), "diff_drive_base"
            )
            body.set_illustration_properties(
                MakePhongIllustrationProperties(np.asarray(BODY_COLOR))  # type: ignore[arg-type]
            )
            scene_graph.RegisterGeometry(self.source_id, self.body_frame_id, body)
            self.DeclareAbstractOutputPort(
                "geometry_pose",
                lambda: AbstractValue.Make(FramePoseVector()),
                self._calc_geometry_pose,
                prerequisites_of_calc={self.xc_ticket()},
            )

    def set_state(self, context: Context, state: npt.ArrayLike) -> None:
        """Overwrites the base's state in `context`."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (STATE_SIZE,):
            raise ValueError(f"diff-drive state must have {STATE_SIZE} entries, got {state.shape}")
        context.SetContinuousState(state)  # type: ignore[arg-type]

    def DoCalcTimeDerivatives(self, context: Context, derivatives_out: ContinuousState) -> None:
        """The base's state derivatives under the input wheel torques (Drake's callback)."""
        x = context.get_continuous_state_vector().CopyToVector()
        u = np.asarray(self.get_input_port(0).Eval(context))
        derivatives_out.get_mutable_vector().SetFromVector(
            derivatives(self.params, x[None, :], u[None, :])[0]
        )

    def _pose(self, context) -> RigidTransform:
        x = context.get_continuous_state_vector().CopyToVector()
        return planar_pose_to_X_WB(x[:4])

    def _calc_pose(self, context, output):
        output.set_value(self._pose(context))

    def _calc_geometry_pose(self, context, output):
        output.get_mutable_value().set_value(self.body_frame_id, self._pose(context))


class DiffDriveController(LeafSystem):
    """The tracking controller (module docstring), discrete at `gains.rate_hz`.

    Ports: inputs `plant_state` (6), `reference` (11); outputs `wheel_torque` (2, held between
    updates), `saturated` (1 where the last update clamped a wheel's torque).
    """

    def __init__(self, params: DiffDriveParams, gains: DiffDriveGains | None = None) -> None:
        super().__init__()
        self.set_name("diff_drive_controller")
        self.params = params
        self.gains = gains or DiffDriveGains()
        self._index = self.DeclareDiscreteState(3)
        self.DeclareVectorInputPort("plant_state", STATE_SIZE)
        self.DeclareVectorInputPort("reference", 11)
        self.DeclarePeriodicDiscreteUpdateEvent(self.gains.period, self.gains.offset, self._update)
        self.DeclareVectorOutputPort(
            "wheel_torque", 2, self._calc_input, prerequisites_of_calc={self.xd_ticket()}
        )
        self.DeclareVectorOutputPort(
            "saturated", 1, self._calc_saturated, prerequisites_of_calc={self.xd_ticket()}
        )

    def _calc_input(self, context, output):
        output.SetFromVector(context.get_discrete_state_vector().get_value()[:2])

    def _calc_saturated(self, context, output):
        output.SetFromVector(context.get_discrete_state_vector().get_value()[2:])

    def _update(self, context, discrete_state):
        x = self.get_input_port(0).Eval(context)[None, :]
        reference = self.get_input_port(1).Eval(context)[None, :]
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(reference))):
            raise RuntimeError(f"{self.get_name()}: state or reference is not finite")
        tau, saturated = control(self.params, self.gains, x, reference)
        discrete_state.set_value(self._index, np.append(tau[0], float(saturated[0])))


class DiffDriveTracker:
    """The plant and controller in batch, for `tracking.simulate` (a `BatchedTracker`)."""

    def __init__(self, params: DiffDriveParams, gains: DiffDriveGains | None = None) -> None:
        self.params = params
        self.gains = gains or DiffDriveGains()
        self.control_period = self.gains.period
        self.control_offset = self.gains.offset

    def initial_state(self, reference: np.ndarray) -> np.ndarray:
        """On the reference's pose, moving with its forward speed and yaw rate."""
        x = np.zeros((len(reference), STATE_SIZE))
        x[:, :3] = reference[:, :3]
        x[:, 3] = reference[:, 9]
        heading = np.stack([np.cos(reference[:, 9]), np.sin(reference[:, 9])], axis=1)
        x[:, 4] = np.einsum("ni,ni->n", reference[:, 3:5], heading)
        x[:, 5] = reference[:, 10]
        return x

    def initial_input(self, x: np.ndarray) -> np.ndarray:
        return np.zeros((len(x), 2))

    def control(self, x: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return control(self.params, self.gains, x, reference)

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return derivatives(self.params, x, u)

    def position(self, x: np.ndarray) -> np.ndarray:
        return x[:, :3]

    def diagnostics(self, x: np.ndarray) -> dict[str, np.ndarray]:
        return {"speed_mps": np.abs(x[:, 4]), "yaw_rate_deg_s": np.abs(np.degrees(x[:, 5]))}
