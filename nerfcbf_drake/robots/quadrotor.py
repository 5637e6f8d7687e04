"""The quadrotor: Drake's `QuadrotorPlant` under a cascaded tracking controller.

The plant is `pydrake.examples.QuadrotorPlant` (continuous, 12 states [x, y, z, roll, pitch,
yaw] and their time derivatives, 4 propeller forces; "+" layout: rotor 0 on the body's +x arm,
1 on +y, 2 on -x, 3 on -y). Its rotors are clamped to [0, `max_force_ratio` x hover] each.

`QuadrotorController` (discrete, 200 Hz) tracks a reference [p, v, a, yaw, yaw_rate] (the
`reference.ReferenceGenerator`'s output) in three stages:
  1. position/velocity: a = a_ref + Kp (p_ref - p) + Kd (v_ref - v), the vertical thrust kept
     in a band and the horizontal part limited to the tilt limit (|f_xy| <= f_z tan(tilt));
  2. attitude: the desired body z along the thrust vector and the heading at yaw_ref; the
     moment from Lee, Leok and McClamroch's geometric attitude error (SO(3), 2010) with
     gains scaled by the inertia, plus the gyroscopic term;
  3. rotor forces: the mixer's inverse, the yaw moment scaled down first when a rotor would
     leave its range (roll, pitch and thrust matter more for position), then clamped.

The same batched numpy functions (`control`, `derivatives`: the plant's equations, checked
against `QuadrotorPlant` in the tests) drive the Drake systems and the batched tracking
measurement (`tracking`), so both measure one controller.

`QuadrotorGeometry` in pydrake downloads its mesh (drake_models) at run time; `QuadrotorFrames`
registers a body frame with simple illustration shapes instead (a hub, four arms and rotor
discs) and a level *camera mount* frame that follows the body's position and heading but not
its roll and pitch (see docs/robots.md for why the rig sits on a level mount).
"""

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydrake.common.value import AbstractValue
from pydrake.examples import QuadrotorPlant
from pydrake.geometry import (
    Box,
    Cylinder,
    FrameId,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    MakePhongIllustrationProperties,
    SceneGraph,
    SourceId,
)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.framework import BasicVector, LeafSystem

STATE_SIZE = 12
N_ROTORS = 4
ROTOR_RADIUS = 0.1  # meters; 8-inch propellers on the plant's 0.15 m arms.
ROTOR_HEIGHT = 0.02  # meters; the propeller discs above the arms.
ROTOR_THICKNESS = 0.005  # meters; the disc the propeller sweeps.
ARM_HALF_SECTION = (0.01, 0.005)  # meters; an arm's half width and half height.
HUB_HALF_SIZE = (0.06, 0.06, 0.025)  # meters; the central body as a box, half extents.
BODY_COLOR = (0.2, 0.3, 0.9, 1.0)  # RGBA.
ROTOR_COLOR = (0.1, 0.1, 0.1, 0.6)  # RGBA.


@dataclass(frozen=True)
class QuadrotorParams:
    """The plant's physical constants (those of `QuadrotorPlant()`) and its rotor limits."""

    mass: float = 0.775  # kg.
    arm: float = 0.15  # m, centre to each rotor.
    inertia: tuple[float, float, float] = (0.0015, 0.0025, 0.0035)  # kg m^2, principal.
    gravity: float = 9.81  # m/s^2.
    force_constant: float = 1.0  # kF: thrust per unit input.
    moment_constant: float = 0.0245  # kM: yaw moment per unit input (m).
    max_force_ratio: float = 2.5  # each rotor's force in [0, ratio x hover].

    @classmethod
    def from_plant(cls, plant: QuadrotorPlant, max_force_ratio: float = 2.5) -> "QuadrotorParams":
        """The constants of `plant`."""
        inertia = np.diag(plant.inertia())
        return cls(
            mass=plant.m(),
            arm=plant.length(),
            inertia=(float(inertia[0]), float(inertia[1]), float(inertia[2])),
            gravity=plant.g(),
            force_constant=plant.force_constant(),
            moment_constant=plant.moment_constant(),
            max_force_ratio=max_force_ratio,
        )

    @property
    def hover_input(self) -> float:
        """The per-rotor input that holds the vehicle in hover."""
        return self.mass * self.gravity / (N_ROTORS * self.force_constant)

    @property
    def max_input(self) -> float:
        """The per-rotor input limit (`max_force_ratio` x hover)."""
        return self.max_force_ratio * self.hover_input

    def mixer(self) -> np.ndarray:
        """(4, 4) rotor inputs -> [thrust, Mx, My, Mz] in the body frame."""
        kf, km, arm = self.force_constant, self.moment_constant, self.arm
        return np.array(
            [
                [kf, kf, kf, kf],
                [0.0, kf * arm, 0.0, -kf * arm],
                [-kf * arm, 0.0, kf * arm, 0.0],
                [km, -km, km, -km],
            ]
        )


@dataclass(frozen=True)
class QuadrotorGains:
    """The cascaded controller's gains and limits."""

    rate_hz: float = 200.0  # controller update rate (docs/robots.md: 500 Hz tracks no better).
    tilt_max_deg: float = 35.0  # the thrust vector's largest angle from vertical.
    position_bandwidth_xy: float = 4.0  # rad/s; Kp = w^2, Kd = 2 zeta w.
    position_bandwidth_z: float = 5.0  # rad/s.
    position_damping: float = 1.0  # zeta.
    attitude_bandwidth: float = 25.0  # rad/s, roll and pitch.
    yaw_bandwidth: float = 8.0  # rad/s.
    attitude_damping: float = 0.9  # zeta.
    # The vertical thrust stays within [min, max] x m g before tilting: a floor keeps attitude
    # authority when diving, the ceiling leaves the rotors headroom for the moments.
    min_vertical_thrust: float = 0.3
    max_vertical_thrust: float = 1.6

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def offset(self) -> float:
        """The first update's time: 1 ms before the end of the first period, so that no
        update falls on a tick's phases (0-2.5 ms after it, `timing`) at these rates."""
        return self.period - 0.001


def rotor_positions(params: QuadrotorParams) -> np.ndarray:
    """(4, 3) rotor hub centres in the body frame, in the plant's rotor order."""
    a, h = params.arm, ROTOR_HEIGHT
    return np.array([[a, 0.0, h], [0.0, a, h], [-a, 0.0, h], [0.0, -a, h]])


def rpy_matrices(rpy: np.ndarray) -> np.ndarray:
    """(N, 3) roll-pitch-yaw -> (N, 3, 3) R_WB = Rz(yaw) Ry(pitch) Rx(roll) (Drake's)."""
    cr, sr = np.cos(rpy[:, 0]), np.sin(rpy[:, 0])
    cp, sp = np.cos(rpy[:, 1]), np.sin(rpy[:, 1])
    cy, sy = np.cos(rpy[:, 2]), np.sin(rpy[:, 2])
    R = np.empty((rpy.shape[0], 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def body_rates(rpy: np.ndarray, rpy_dt: np.ndarray) -> np.ndarray:
    """(N, 3) angular velocity of the body in its own frame from the RPY rates."""
    cr, sr = np.cos(rpy[:, 0]), np.sin(rpy[:, 0])
    cp, sp = np.cos(rpy[:, 1]), np.sin(rpy[:, 1])
    rd, pd, yd = rpy_dt[:, 0], rpy_dt[:, 1], rpy_dt[:, 2]
    return np.stack([rd - sp * yd, cr * pd + sr * cp * yd, -sr * pd + cr * cp * yd], axis=1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (np.cross costs ~10x more on small arrays)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def derivatives(params: QuadrotorParams, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, 12) time derivatives of `QuadrotorPlant`'s state under rotor inputs `u` (N, 4)."""
    rpy, rpy_dt = x[:, 3:6], x[:, 9:12]
    R = rpy_matrices(rpy)
    wrench = u @ params.mixer().T  # [thrust, Mx, My, Mz] in B.
    J = np.asarray(params.inertia)
    accel = R[:, :, 2] * (wrench[:, 0] / params.mass)[:, None]
    accel[:, 2] -= params.gravity
    w = body_rates(rpy, rpy_dt)
    alpha_B = (wrench[:, 1:] - _cross(w, w * J)) / J
    alpha_W = np.einsum("nij,nj->ni", R, alpha_B)
    # rpy_ddt from the world angular acceleration: w_W = E(rpy) rpy_dt, so
    # rpy_ddt = E^-1 (alpha_W - dE/dt rpy_dt).
    cp, sp = np.cos(rpy[:, 1]), np.sin(rpy[:, 1])
    cy, sy = np.cos(rpy[:, 2]), np.sin(rpy[:, 2])
    pd, yd = rpy_dt[:, 1], rpy_dt[:, 2]
    rd = rpy_dt[:, 0]
    # E = [[cy cp, -sy, 0], [sy cp, cy, 0], [-sp, 0, 1]].
    Edot_rpydt = np.stack(
        [
            (-sy * yd * cp - cy * sp * pd) * rd - cy * yd * pd,
            (cy * yd * cp - sy * sp * pd) * rd - sy * yd * pd,
            -cp * pd * rd,
        ],
        axis=1,
    )
    b = alpha_W - Edot_rpydt
    # E^-1: rows solve [cy cp, -sy; sy cp, cy] for (rd, pd), then yd = b_z + sp rd.
    r_dd = (cy * b[:, 0] + sy * b[:, 1]) / cp
    p_dd = -sy * b[:, 0] + cy * b[:, 1]
    y_dd = b[:, 2] + sp * r_dd
    return np.concatenate([x[:, 6:9], rpy_dt, accel, np.stack([r_dd, p_dd, y_dd], axis=1)], axis=1)


def _vee_skew_error(Rd: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N, 3) Lee's attitude error 0.5 vee(Rd^T R - R^T Rd)."""
    E = np.einsum("nji,njk->nik", Rd, R)
    E = E - np.transpose(E, (0, 2, 1))
    return 0.5 * np.stack([E[:, 2, 1], E[:, 0, 2], E[:, 1, 0]], axis=1)


def control(
    params: QuadrotorParams, gains: QuadrotorGains, x: np.ndarray, reference: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rotor inputs (N, 4) tracking `reference` (N, 11) [p, v, a, yaw, yaw_rate] from states
    x (N, 12), and (N,) True where the allocation left the rotors' range (a rotor clamped or
    the yaw moment cut)."""
    m, g = params.mass, params.gravity
    zeta = gains.position_damping
    w_xy, w_z = gains.position_bandwidth_xy, gains.position_bandwidth_z
    kp = np.array([w_xy**2, w_xy**2, w_z**2])
    kd = 2.0 * zeta * np.array([w_xy, w_xy, w_z])
    a_cmd = (
        reference[:, 6:9]
        + kp * (reference[:, :3] - x[:, :3])
        + kd * (reference[:, 3:6] - x[:, 6:9])
    )
    f = m * a_cmd
    f[:, 2] = np.clip(
        f[:, 2] + m * g, gains.min_vertical_thrust * m * g, gains.max_vertical_thrust * m * g
    )
    f_xy_max = f[:, 2] * math.tan(math.radians(gains.tilt_max_deg))
    f_xy = np.linalg.norm(f[:, :2], axis=1)
    f[:, :2] *= np.minimum(1.0, f_xy_max / np.maximum(f_xy, 1e-12))[:, None]

    R = rpy_matrices(x[:, 3:6])
    thrust = np.maximum(np.einsum("ni,ni->n", f, R[:, :, 2]), 0.0)
    b3 = f / np.linalg.norm(f, axis=1, keepdims=True)
    yaw = reference[:, 9]
    heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    b2 = _cross(b3, heading)
    b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    b1 = _cross(b2, b3)
    Rd = np.stack([b1, b2, b3], axis=2)

    J = np.asarray(params.inertia)
    w_att = np.array([gains.attitude_bandwidth, gains.attitude_bandwidth, gains.yaw_bandwidth])
    k_R = J * w_att**2
    k_w = J * 2.0 * gains.attitude_damping * w_att
    w = body_rates(x[:, 3:6], x[:, 9:12])
    # The desired angular velocity: the reference's yaw rate about world z, in B.
    w_d = R[:, 2, :] * reference[:, 10:11]
    moment = -k_R * _vee_skew_error(Rd, R) - k_w * (w - w_d) + _cross(w, w * J)

    A_inv = np.linalg.inv(params.mixer())
    wrench = np.concatenate([thrust[:, None], moment[:, :2], np.zeros((len(thrust), 1))], axis=1)
    u_base = wrench @ A_inv.T
    u_yaw = moment[:, 2:3] * A_inv[:, 3][None, :]
    hi, lo = params.max_input, 0.0
    # The largest share s in [0, 1] of the yaw moment that keeps every rotor in range.
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(
            u_yaw > 0, (hi - u_base) / u_yaw, np.where(u_yaw < 0, (lo - u_base) / u_yaw, np.inf)
        )
    s = np.clip(np.min(room, axis=1), 0.0, 1.0)
    u_raw = u_base + s[:, None] * u_yaw
    u = np.clip(u_raw, lo, hi)
    saturated = (s < 1.0) | np.any(u != u_raw, axis=1)
    return u, saturated


def tilt_deg(x: np.ndarray) -> np.ndarray:
    """(N,) angle (degrees) between the body's z axis and the vertical, for states (N, 12)."""
    return np.degrees(np.arccos(np.clip(np.cos(x[:, 3]) * np.cos(x[:, 4]), -1.0, 1.0)))


def make_quadrotor_plant() -> QuadrotorPlant:
    """Drake's quadrotor with its default constants."""
    plant = QuadrotorPlant()
    plant.set_name("quadrotor_plant")
    return plant


class QuadrotorController(LeafSystem):
    """The cascaded controller (module docstring) as a discrete system at `gains.rate_hz`.

    Ports: input `plant_state` (12), input `reference` (11); output `propeller_force` (4, held
    between updates; hover at start), output `saturated` (1: the last update's allocation left
    the rotors' range, else 0).
    """

    def __init__(self, params: QuadrotorParams, gains: QuadrotorGains | None = None) -> None:
        super().__init__()
        self.set_name("quadrotor_controller")
        self.params = params
        self.gains = gains or QuadrotorGains()
        initial = np.append(np.full(N_ROTORS, params.hover_input), 0.0)
        self._index = self.DeclareDiscreteState(BasicVector(initial))  # type: ignore[arg-type]
        self.DeclareVectorInputPort("plant_state", STATE_SIZE)
        self.DeclareVectorInputPort("reference", 11)
        self.DeclarePeriodicDiscreteUpdateEvent(self.gains.period, self.gains.offset, self._update)
        self.DeclareVectorOutputPort(
            "propeller_force", N_ROTORS, self._calc_input, prerequisites_of_calc={self.xd_ticket()}
        )
        self.DeclareVectorOutputPort(
            "saturated", 1, self._calc_saturated, prerequisites_of_calc={self.xd_ticket()}
        )

    def _calc_input(self, context, output):
        output.SetFromVector(context.get_discrete_state_vector().get_value()[:N_ROTORS])

    def _calc_saturated(self, context, output):
        output.SetFromVector(context.get_discrete_state_vector().get_value()[N_ROTORS:])

    def _update(self, context, discrete_state):
        x = self.get_input_port(0).Eval(context)[None, :]
        reference = self.get_input_port(1).Eval(context)[None, :]
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(reference))):
            raise RuntimeError(f"{self.get_name()}: state or reference is not finite")
        u, saturated = control(self.params, self.gains, x, reference)
        discrete_state.set_value(self._index, np.append(u[0], float(saturated[0])))


def level_pose(x: npt.ArrayLike) -> RigidTransform:
    """X_WM of the level mount: the body's position and heading, no roll or pitch."""
    x = np.asarray(x, dtype=np.float64)
    return RigidTransform(RollPitchYaw(0.0, 0.0, x[5]), x[:3])  # type: ignore[arg-type]


def body_pose(x: npt.ArrayLike) -> RigidTransform:
    """X_WB of the quadrotor's body from its 12-state."""
    x = np.asarray(x, dtype=np.float64)
    return RigidTransform(RollPitchYaw(x[3], x[4], x[5]), x[:3])  # type: ignore[arg-type]


class QuadrotorFrames(LeafSystem):
    """The quadrotor's frames for SceneGraph: the body (with illustration-only shapes) and the
    level camera mount.

    Ports: input `plant_state` (12); outputs `body_pose` (X_WB, RigidTransform), `mount_pose`
    (X_WM), `geometry_pose` (FramePoseVector of both frames).
    """

    def __init__(
        self, scene_graph: SceneGraph, params: QuadrotorParams, name: str = "quadrotor"
    ) -> None:
        super().__init__()
        self.set_name(f"{name}_frames")
        self.DeclareVectorInputPort("plant_state", STATE_SIZE)
        self.source_id: SourceId = scene_graph.RegisterSource(name)
        self.body_frame_id: FrameId = scene_graph.RegisterFrame(
            self.source_id, GeometryFrame("quadrotor_body")
        )
        self.mount_frame_id: FrameId = scene_graph.RegisterFrame(
            self.source_id, GeometryFrame("camera_mount")
        )
        self._register_shapes(scene_graph, params)
        self.DeclareAbstractOutputPort(
            "body_pose", lambda: AbstractValue.Make(RigidTransform()), self._calc_body_pose
        )
        self.DeclareAbstractOutputPort(
            "mount_pose", lambda: AbstractValue.Make(RigidTransform()), self._calc_mount_pose
        )
        self.DeclareAbstractOutputPort(
            "geometry_pose", lambda: AbstractValue.Make(FramePoseVector()), self._calc_geometry_pose
        )

    def _register_shapes(self, scene_graph: SceneGraph, params: QuadrotorParams) -> None:
        def add(shape, X_BG: RigidTransform, label: str, rgba: tuple[float, ...]) -> None:
            instance = GeometryInstance(X_BG, shape, label)
            instance.set_illustration_properties(
                MakePhongIllustrationProperties(np.asarray(rgba))  # type: ignore[arg-type]
            )
            scene_graph.RegisterGeometry(self.source_id, self.body_frame_id, instance)

        hx, hy, hz = HUB_HALF_SIZE
        add(Box(2 * hx, 2 * hy, 2 * hz), RigidTransform(), "hub", BODY_COLOR)
        arm = params.arm
        w, t = ARM_HALF_SECTION
        add(Box(2 * arm, 2 * w, 2 * t), RigidTransform(), "arm_x", BODY_COLOR)
        add(Box(2 * w, 2 * arm, 2 * t), RigidTransform(), "arm_y", BODY_COLOR)
        for i, (cx, cy) in enumerate(rotor_positions(params)[:, :2]):
            X = RigidTransform(RotationMatrix(), np.array([cx, cy, ROTOR_HEIGHT]))  # type: ignore[arg-type]
            add(Cylinder(ROTOR_RADIUS, ROTOR_THICKNESS), X, f"rotor_{i}", ROTOR_COLOR)

    def _calc_body_pose(self, context, output):
        output.set_value(body_pose(self.get_input_port(0).Eval(context)))

    def _calc_mount_pose(self, context, output):
        output.set_value(level_pose(self.get_input_port(0).Eval(context)))

    def _calc_geometry_pose(self, context, output):
        x = self.get_input_port(0).Eval(context)
        poses = output.get_mutable_value()
        poses.set_value(self.body_frame_id, body_pose(x))
        poses.set_value(self.mount_frame_id, level_pose(x))


class QuadrotorTracker:
    """The plant and controller in batch, for `tracking.simulate` (a `BatchedTracker`)."""

    def __init__(self, params: QuadrotorParams, gains: QuadrotorGains | None = None) -> None:
        self.params = params
        self.gains = gains or QuadrotorGains()
        self.control_period = self.gains.period
        self.control_offset = self.gains.offset

    def initial_state(self, reference: np.ndarray) -> np.ndarray:
        """At the reference's position, heading and velocity, level, rotors at hover."""
        x = np.zeros((len(reference), STATE_SIZE))
        x[:, :3] = reference[:, :3]
        x[:, 5] = reference[:, 9]
        x[:, 6:9] = reference[:, 3:6]
        return x

    def initial_input(self, x: np.ndarray) -> np.ndarray:
        return np.full((len(x), N_ROTORS), self.params.hover_input)

    def control(self, x: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return control(self.params, self.gains, x, reference)

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return derivatives(self.params, x, u)

    def position(self, x: np.ndarray) -> np.ndarray:
        return x[:, :3]

    def diagnostics(self, x: np.ndarray) -> dict[str, np.ndarray]:
        return {"tilt_deg": tilt_deg(x)}
