"""Batched top-level models for robots whose plant is not the model (`robot`).

The filter runs on a simplified model; a low-level controller makes the real vehicle (the
`quadrotor`, the `diff_drive` base) track that model's state. These models keep the planar
models' interface (`dynamics.PlanarModel`: batched `step`, `clip_command`, `brake_command`,
`velocity_world`) and the first four state entries [x, y, z, yaw], so the rig, the predictors
and the barrier read their poses unchanged. State and command layouts:

  * `single3d`: state [x, y, z, yaw]; command [v_forward, v_left, v_up, yaw_rate]. The
    horizontal velocity is body-frame (an exact arc under a yaw rate, as the planar single
    integrator), v_up is world-vertical; the speed limit bounds the 3-D norm.
  * `double3d`: state [x, y, z, yaw, vx, vy, vz] (world velocity); command
    [a_forward, a_left, a_up, yaw_rate], the acceleration held in the world frame at the
    step's starting heading; speed and acceleration limits bound 3-D norms.
  * `ratelimited3d`: state as `double3d`; command a velocity target [v_forward, v_left, v_up,
    yaw_rate] (body frame at the step's starting heading) that the velocity slews to in a
    straight line at the acceleration limit: the single integrator's command with a
    velocity a vehicle with bounded acceleration can follow.
  * `ratelimited-dubins`: state [x, y, z, yaw, v] (v the signed forward speed); command
    [v_forward, yaw_rate], the speed slewing to its target at the acceleration limit: the
    Dubins car for a wheeled base with inertia. Over a step the base follows the arc of the
    step's yaw rate at the step's mean speed.

Units: meters, radians, seconds.
"""

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.robots.dynamics import PlanarModel, _arc_displacement, _clip_norm, _rotate


def _body_to_world(yaw: np.ndarray, body: np.ndarray) -> np.ndarray:
    """(N, 3) body-frame [forward, left, up] vectors at heading `yaw` (N,) -> world frame."""
    return np.concatenate([_rotate(yaw, body[:, :2]), body[:, 2:3]], axis=1)


def _world_to_body(yaw: float, world: np.ndarray) -> np.ndarray:
    """One world vector (3,) -> body frame [forward, left, up] at heading `yaw`."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * world[0] + s * world[1], -s * world[0] + c * world[1], world[2]])


class _Model3D(PlanarModel):
    """Shared by the 3-D models: a 3-D linear part (3 entries) and a yaw rate."""

    can_climb = True
    _linear_limit_name = "max_speed"

    def clip_command(self, commands: npt.ArrayLike) -> np.ndarray:
        commands = np.array(commands, dtype=np.float64, ndmin=2)
        commands[:, :3] = _clip_norm(commands[:, :3], getattr(self.limits, self._linear_limit_name))
        commands[:, 3] = np.clip(
            commands[:, 3], -self.limits.max_yaw_rate, self.limits.max_yaw_rate
        )
        return commands


class SingleIntegrator3DModel(_Model3D):
    name = "single3d"
    state_names = ("x", "y", "z", "yaw")
    command_names = ("v_forward", "v_left", "v_up", "yaw_rate")

    def applied_velocity_world(self, states: npt.ArrayLike, commands: npt.ArrayLike) -> np.ndarray:
        states, commands = self._check(states, commands)
        return _body_to_world(states[:, 3], self.clip_command(commands)[:, :3])

    def velocity_world(self, states: npt.ArrayLike) -> np.ndarray:
        return np.zeros((np.atleast_2d(states).shape[0], 3))

    def step(self, states: npt.ArrayLike, commands: npt.ArrayLike, dt: float) -> np.ndarray:
        states, commands = self._check(states, commands)
        u = self.clip_command(commands)
        out = states.copy()
        out[:, :2] += _rotate(states[:, 3], _arc_displacement(u[:, :2], u[:, 3], dt))
        out[:, 2] += u[:, 2] * dt
        out[:, 3] += u[:, 3] * dt
        return out


class DoubleIntegrator3DModel(_Model3D):
    name = "double3d"
    state_names = ("x", "y", "z", "yaw", "vx", "vy", "vz")
    command_names = ("a_forward", "a_left", "a_up", "yaw_rate")
    has_velocity_state = True
    command_is_acceleration = True
    _linear_limit_name = "max_acceleration"

    def step(self, states: npt.ArrayLike, commands: npt.ArrayLike, dt: float) -> np.ndarray:
        states, commands = self._check(states, commands)
        u = self.clip_command(commands)
        a_world = _body_to_world(states[:, 3], u[:, :3])
        v = states[:, 4:7]
        v_next = _clip_norm(v + a_world * dt, self.limits.max_speed)
        out = states.copy()
        # Trapezoidal position update: exact for constant acceleration without saturation.
        out[:, :3] += 0.5 * (v + v_next) * dt
        out[:, 3] += u[:, 3] * dt
        out[:, 4:7] = v_next
        return out

    def brake_command(self, state: npt.ArrayLike, dt: float) -> np.ndarray:
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(state[3:7])):
            return np.zeros(self.command_size)  # Zero acceleration adds no speed.
        # The acceleration that cancels the velocity in one step, saturated, in the body frame.
        a_body = _world_to_body(state[3], -state[4:7] / dt)
        return self.clip_command(np.append(a_body, 0.0))[0]

    def velocity_world(self, states: npt.ArrayLike) -> np.ndarray:
        return np.atleast_2d(states)[:, 4:7].copy()

    def applied_velocity_world(self, states: npt.ArrayLike, commands: npt.ArrayLike) -> np.ndarray:
        return self.velocity_world(states)


class RateLimitedVelocity3DModel(_Model3D):
    name = "ratelimited3d"
    state_names = ("x", "y", "z", "yaw", "vx", "vy", "vz")
    command_names = ("v_forward", "v_left", "v_up", "yaw_rate")
    has_velocity_state = True

    def step(self, states: npt.ArrayLike, commands: npt.ArrayLike, dt: float) -> np.ndarray:
        states, commands = self._check(states, commands)
        u = self.clip_command(commands)
        target = _body_to_world(states[:, 3], u[:, :3])
        v = states[:, 4:7]
        delta = target - v
        gap = np.linalg.norm(delta, axis=1)
        a_max = self.limits.max_acceleration
        direction = delta / np.maximum(gap, 1e-12)[:, None]
        # The velocity slews along `direction` at a_max for t_slew, then holds the target.
        t_slew = np.minimum(gap / a_max, dt)[:, None]
        out = states.copy()
        out[:, :3] += v * t_slew + 0.5 * a_max * t_slew**2 * direction
        v_next = v + a_max * t_slew * direction
        out[:, :3] += v_next * (dt - t_slew)
        out[:, 3] += u[:, 3] * dt
        out[:, 4:7] = v_next
        return out

    def velocity_world(self, states: npt.ArrayLike) -> np.ndarray:
        return np.atleast_2d(states)[:, 4:7].copy()

    def applied_velocity_world(self, states: npt.ArrayLike, commands: npt.ArrayLike) -> np.ndarray:
        return self.velocity_world(states)


class RateLimitedDubinsModel(PlanarModel):
    name = "ratelimited-dubins"
    state_names = ("x", "y", "z", "yaw", "v")
    command_names = ("v_forward", "yaw_rate")
    has_velocity_state = True
    can_strafe = False

    def clip_command(self, commands: npt.ArrayLike) -> np.ndarray:
        commands = np.array(commands, dtype=np.float64, ndmin=2)
        commands[:, 0] = np.clip(commands[:, 0], -self.limits.max_speed, self.limits.max_speed)
        commands[:, 1] = np.clip(
            commands[:, 1], -self.limits.max_yaw_rate, self.limits.max_yaw_rate
        )
        return commands

    def step(self, states: npt.ArrayLike, commands: npt.ArrayLike, dt: float) -> np.ndarray:
        states, commands = self._check(states, commands)
        u = self.clip_command(commands)
        v = states[:, 4]
        gap = u[:, 0] - v
        a = self.limits.max_acceleration * np.sign(gap)
        t_slew = np.minimum(np.abs(gap) / self.limits.max_acceleration, dt)
        v_next = v + a * t_slew
        distance = v * t_slew + 0.5 * a * t_slew**2 + v_next * (dt - t_slew)
        mean_speed = distance / dt if dt > 0 else v
        v_body = np.stack([mean_speed, np.zeros_like(mean_speed)], axis=-1)
        out = states.copy()
        out[:, :2] += _rotate(states[:, 3], _arc_displacement(v_body, u[:, 1], dt))
        out[:, 3] += u[:, 1] * dt
        out[:, 4] = v_next
        return out

    def velocity_world(self, states: npt.ArrayLike) -> np.ndarray:
        states = np.atleast_2d(states)
        return states[:, 4:5] * np.stack([np.cos(states[:, 3]), np.sin(states[:, 3])], axis=1)

    def applied_velocity_world(self, states: npt.ArrayLike, commands: npt.ArrayLike) -> np.ndarray:
        return self.velocity_world(states)


TOP_MODELS: dict[str, type[PlanarModel]] = {
    "single3d": SingleIntegrator3DModel,
    "double3d": DoubleIntegrator3DModel,
    "ratelimited3d": RateLimitedVelocity3DModel,
    "ratelimited-dubins": RateLimitedDubinsModel,
}
