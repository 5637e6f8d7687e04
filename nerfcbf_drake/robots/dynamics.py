"""Batched discrete-time models of the planar robots the safety filter reasons about.

The same model steps the Drake plant and predicts candidate next states inside the filter, so
the filter's foresight and the simulated robot can never disagree about the dynamics. Robots
whose dynamics are not the model (a quadrotor, a wheeled base) track it through a low-level
controller instead (`robot`, `toplevel`).

All robots move in a horizontal plane at a fixed height. State layouts:
  * single integrator: [x, y, z, yaw]; command [v_forward, v_left, yaw_rate] (body frame).
  * double integrator: [x, y, z, yaw, vx, vy] with (vx, vy) the world-frame velocity;
    command [a_forward, a_left, yaw_rate] (body frame).
  * Dubins car: [x, y, z, yaw]; command [v_forward, yaw_rate].
Units: meters, radians, seconds.
"""

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.options import check_options, option


@dataclass
class PlantLimits:
    """Actuation limits; commands are saturated to these before they act."""

    max_speed: float = option(2.0, help="norm of the planar velocity, m/s", range="(0, 100]")
    max_acceleration: float = option(
        3.0, help="norm of the planar acceleration (double integrator), m/s^2", range="(0, 1000]"
    )
    max_yaw_rate: float = option(2.0, help="yaw rate, rad/s", range="(0, 100]")

    def validate(self) -> "PlantLimits":
        return check_options(self)


def _clip_norm(vectors: np.ndarray, limit: float) -> np.ndarray:
    norms = np.linalg.norm(vectors, axis=-1, keepdims=True)
    scale = np.minimum(1.0, limit / np.maximum(norms, 1e-12))
    return vectors * scale


def _rotate(yaw: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotates planar body-frame vectors (N, 2) by yaw (N,) into the world frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack(
        [c * vectors[:, 0] - s * vectors[:, 1], s * vectors[:, 0] + c * vectors[:, 1]], axis=-1
    )


def _arc_displacement(v_body: np.ndarray, yaw_rate: np.ndarray, dt: float) -> np.ndarray:
    """Body-frame displacement after dt at constant body velocity and yaw rate (exact arc)."""
    theta = yaw_rate * dt
    small = np.abs(theta) < 1e-6
    safe_theta = np.where(small, 1.0, theta)
    # Integrals of cos and sin of the heading change over the step, divided by dt.
    c_int = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe_theta) / safe_theta)
    s_int = np.where(small, theta / 2.0, (1.0 - np.cos(safe_theta)) / safe_theta)
    dx = (c_int * v_body[:, 0] - s_int * v_body[:, 1]) * dt
    dy = (s_int * v_body[:, 0] + c_int * v_body[:, 1]) * dt
    return np.stack([dx, dy], axis=-1)


class PlanarModel:
    """Base class: a batched model x' = f(x, u) with saturation."""

    name: str = ""
    state_names: tuple[str, ...] = ()
    command_names: tuple[str, ...] = ()
    # Capabilities the filter, the baselines and the policies read (instead of the model's name).
    has_velocity_state: bool = (
        False  # The state carries a velocity (the command is an acceleration).
    )
    can_strafe: bool = True  # The command has a sideways component (v_left or a_left).
    can_climb: bool = False  # The command has a vertical component (`toplevel`).
    command_is_acceleration: bool = False  # The command's linear part is an acceleration.

    def __init__(self, limits: PlantLimits | None = None) -> None:
        self.limits = (limits or PlantLimits()).validate()

    @property
    def state_size(self) -> int:
        return len(self.state_names)

    @property
    def command_size(self) -> int:
        return len(self.command_names)

    def _check(
        self, states: npt.ArrayLike, commands: npt.ArrayLike
    ) -> tuple[np.ndarray, np.ndarray]:
        states = np.atleast_2d(np.asarray(states, dtype=np.float64))
        commands = np.atleast_2d(np.asarray(commands, dtype=np.float64))
        if states.shape[-1] != self.state_size:
            raise ValueError(
                f"{self.name}: state must have {self.state_size} entries, got shape {states.shape}"
            )
        if commands.shape[-1] != self.command_size:
            raise ValueError(
                f"{self.name}: command must have {self.command_size} entries, "
                f"got shape {commands.shape}"
            )
        if states.shape[0] == 1 and commands.shape[0] > 1:
            states = np.repeat(states, commands.shape[0], axis=0)
        if states.shape[0] != commands.shape[0]:
            raise ValueError(
                f"{self.name}: {states.shape[0]} states but {commands.shape[0]} commands"
            )
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(commands))):
            raise ValueError(f"{self.name}: state or command contains NaN or inf")
        return states, commands

    def step(self, states: npt.ArrayLike, commands: npt.ArrayLike, dt: float) -> np.ndarray:
        """Returns next states (N, S) for states (N or 1, S) and commands (N, C)."""
        raise NotImplementedError

    def clip_command(self, commands: npt.ArrayLike) -> np.ndarray:
        """Commands (N, C) saturated to the limits (a copy; one command becomes (1, C))."""
        raise NotImplementedError

    def brake_command(self, state: npt.ArrayLike, dt: float) -> np.ndarray:
        """The command that stops the robot fastest (the filter's last-resort fallback).

        Always finite, whatever the state (a state estimate may hold NaN)."""
        return np.zeros(self.command_size)

    @staticmethod
    def planar_pose(states: npt.ArrayLike) -> np.ndarray:
        """(N, S) -> (N, 4) [x, y, z, yaw]."""
        return np.atleast_2d(states)[:, :4]

    def velocity_world(self, states: npt.ArrayLike) -> np.ndarray:
        """World-frame velocity (N, 2) carried by the state (zero for kinematic models); (N, 3)
        for the 3-D models of `toplevel`."""
        return np.zeros((np.atleast_2d(states).shape[0], 2))

    def applied_velocity_world(self, states: npt.ArrayLike, commands: npt.ArrayLike) -> np.ndarray:
        """World-frame planar velocity (N, 2) at the start of a step under `commands`."""
        raise NotImplementedError


class SingleIntegratorModel(PlanarModel):
    name = "single"
    state_names = ("x", "y", "z", "yaw")
    command_names = ("v_forward", "v_left", "yaw_rate")

    def clip_command(self, commands: npt.ArrayLike) -> np.ndarray:
        commands = np.array(commands, dtype=np.float64, ndmin=2)
        commands[:, :2] = _clip_norm(commands[:, :2], self.limits.max_speed)
        commands[:, 2] = np.clip(
            commands[:, 2], -self.limits.max_yaw_rate, self.limits.max_yaw_rate
        )
        return commands

    def applied_velocity_world(self, states: npt.ArrayLike, commands: npt.ArrayLike) -> np.ndarray:
        states, commands = self._check(states, commands)
        return _rotate(states[:, 3], self.clip_command(commands)[:, :2])

    def step(self, states: npt.ArrayLike, commands: npt.ArrayLike, dt: float) -> np.ndarray:
        states, commands = self._check(states, commands)
        u = self.clip_command(commands)
        d_body = _arc_displacement(u[:, :2], u[:, 2], dt)
        out = states.copy()
        out[:, :2] += _rotate(states[:, 3], d_body)
        out[:, 3] += u[:, 2] * dt
        return out


class DubinsCarModel(PlanarModel):
    name = "dubins"
    state_names = ("x", "y", "z", "yaw")
    command_names = ("v_forward", "yaw_rate")
    can_strafe = False

    def clip_command(self, commands: npt.ArrayLike) -> np.ndarray:
        commands = np.array(commands, dtype=np.float64, ndmin=2)
        commands[:, 0] = np.clip(commands[:, 0], -self.limits.max_speed, self.limits.max_speed)
        commands[:, 1] = np.clip(
            commands[:, 1], -self.limits.max_yaw_rate, self.limits.max_yaw_rate
        )
        return commands

    def applied_velocity_world(self, states: npt.ArrayLike, commands: npt.ArrayLike) -> np.ndarray:
        states, commands = self._check(states, commands)
        u = self.clip_command(commands)
        return _rotate(states[:, 3], np.stack([u[:, 0], np.zeros_like(u[:, 0])], axis=-1))

    def step(self, states: npt.ArrayLike, commands: npt.ArrayLike, dt: float) -> np.ndarray:
        states, commands = self._check(states, commands)
        u = self.clip_command(commands)
        v_body = np.stack([u[:, 0], np.zeros_like(u[:, 0])], axis=-1)
        out = states.copy()
        out[:, :2] += _rotate(states[:, 3], _arc_displacement(v_body, u[:, 1], dt))
        out[:, 3] += u[:, 1] * dt
        return out


class DoubleIntegratorModel(PlanarModel):
    name = "double"
    state_names = ("x", "y", "z", "yaw", "vx", "vy")
    command_names = ("a_forward", "a_left", "yaw_rate")
    has_velocity_state = True
    command_is_acceleration = True

    def clip_command(self, commands: npt.ArrayLike) -> np.ndarray:
        commands = np.array(commands, dtype=np.float64, ndmin=2)
        commands[:, :2] = _clip_norm(commands[:, :2], self.limits.max_acceleration)
        commands[:, 2] = np.clip(
            commands[:, 2], -self.limits.max_yaw_rate, self.limits.max_yaw_rate
        )
        return commands

    def step(self, states: npt.ArrayLike, commands: npt.ArrayLike, dt: float) -> np.ndarray:
        states, commands = self._check(states, commands)
        u = self.clip_command(commands)
        # The body-frame acceleration is held in the world frame over the step (zero-order hold
        # at the heading of the step's start).
        a_world = _rotate(states[:, 3], u[:, :2])
        v = states[:, 4:6]
        v_next = _clip_norm(v + a_world * dt, self.limits.max_speed)
        out = states.copy()
        # Trapezoidal position update: exact for constant acceleration without saturation.
        out[:, :2] += 0.5 * (v + v_next) * dt
        out[:, 3] += u[:, 2] * dt
        out[:, 4:6] = v_next
        return out

    def brake_command(self, state: npt.ArrayLike, dt: float) -> np.ndarray:
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(state[3:6])):
            # No velocity or heading to brake against: zero acceleration adds no speed (a NaN
            # brake would stop the simulation instead).
            return np.zeros(self.command_size)
        # Acceleration that cancels the velocity in one step, saturated; expressed in body frame.
        a_world = -state[4:6] / dt
        c, s = np.cos(state[3]), np.sin(state[3])
        a_body = np.array([c * a_world[0] + s * a_world[1], -s * a_world[0] + c * a_world[1]])
        return self.clip_command(np.array([a_body[0], a_body[1], 0.0]))[0]

    def velocity_world(self, states: npt.ArrayLike) -> np.ndarray:
        return np.atleast_2d(states)[:, 4:6].copy()

    def applied_velocity_world(self, states: npt.ArrayLike, commands: npt.ArrayLike) -> np.ndarray:
        return self.velocity_world(states)


MODELS: dict[str, type[PlanarModel]] = {
    "single": SingleIntegratorModel,
    "double": DoubleIntegratorModel,
    "dubins": DubinsCarModel,
}


def make_model(dynamics: str, limits: PlantLimits | None = None) -> PlanarModel:
    """Returns the model named `dynamics` ('single', 'double' or 'dubins')."""
    if dynamics not in MODELS:
        raise ValueError(f"unknown dynamics '{dynamics}'; choose one of {sorted(MODELS)}")
    return MODELS[dynamics](limits)
