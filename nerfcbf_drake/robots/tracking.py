"""The tracking-error bound: how far a robot's body strays from the top-level model's state.

The two-level architecture's margin d_c must cover the low-level controller's tracking error
(the paper, Section III). `measure` runs randomized command sequences within the top-level
model's limits through a robot's reference generator, controller and plant, and reports the
distance from the true body to the top-level state, sampled finer than the control tick:

  * commands piecewise-constant, each held for a uniform 0.5-2 s (whole ticks), drawn
    uniformly in the model's command set (the linear part uniform in its ball, the yaw rate in
    its range); `reversal_episodes` of the episodes flip a full-limit command along one random
    direction at every change instead (the hardest case for a velocity command);
  * the reference is `reference.reference_at` (the model stepped from the latched command),
    the controller runs at its own rate on the Drake systems' schedule (`simulate`), and the
    plant integrates with RK4 in 1 ms steps (`step_s`): the same batched
    functions the Drake systems call, so the numbers are the Drake diagram's (the tests
    compare both on the same commands).

`TrackingTable` is the committed table of measurements (`tracking_bounds.json`, written by
`python -m diagrams.measure_tracking`) that each robot reads its default d_c from.
"""

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.robots.reference import reference_at
from nerfcbf_drake.timing import CONTROL_PERIOD_S, PLANT_OFFSET_S

TABLE_FILE = "tracking_bounds.json"


class BatchedTracker(Protocol):
    """A robot's low level in batch: the plant's equations and its controller (numpy)."""

    control_period: float  # seconds between controller updates.
    control_offset: float  # seconds to the first update (the Drake system's event offset).

    def initial_state(self, reference: np.ndarray) -> np.ndarray:
        """(E, n) plant states at rest on the references (E, 11)."""
        ...

    def initial_input(self, x: np.ndarray) -> np.ndarray:
        """(E, m) actuator inputs held until the controller's first update."""
        ...

    def control(self, x: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actuator inputs (E, m) and (E,) saturation flags for states (E, n)."""
        ...

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(E, n) time derivatives."""
        ...

    def position(self, x: np.ndarray) -> np.ndarray:
        """(E, 3) world position of the body origin (the cameras' centre)."""
        ...

    def diagnostics(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Per-state quantities whose episode maxima are reported, e.g. tilt: name -> (E,)."""
        ...


@dataclass
class TrackingProtocol:
    """The randomized command sequences of a measurement."""

    episodes: int = 220
    reversal_episodes: int = 20
    duration_s: float = 10.0
    segment_min_s: float = 0.5
    segment_max_s: float = 2.0
    sample_hz: float = 100.0
    seed: int = 0
    step_s: float = 0.001  # the RK4 integration step, seconds.

    def validate(self) -> "TrackingProtocol":
        if self.episodes < 1 or not 0 <= self.reversal_episodes <= self.episodes:
            raise ValueError(
                f"episodes must be >= 1 and reversal_episodes in [0, episodes], got "
                f"{self.episodes} and {self.reversal_episodes}"
            )
        if not 0 < self.segment_min_s <= self.segment_max_s:
            raise ValueError(
                f"segment lengths must satisfy 0 < min <= max, got {self.segment_min_s}, "
                f"{self.segment_max_s}"
            )
        if self.duration_s <= 0 or self.sample_hz <= 0 or self.step_s <= 0:
            raise ValueError("duration_s, sample_hz and step_s must be positive")
        return self


def _command_bounds(model: PlanarModel) -> tuple[int, float, float]:
    """(size of the command's linear part, its norm limit, yaw-rate limit) of `model`."""
    linear = model.command_size - 1
    limits = model.limits
    norm = limits.max_acceleration if model.command_is_acceleration else limits.max_speed
    return linear, norm, limits.max_yaw_rate


def _random_commands(model: PlanarModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, C) commands uniform in the model's command set."""
    linear, norm, yaw_rate = _command_bounds(model)
    direction = rng.normal(size=(n, linear))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = norm * rng.uniform(size=(n, 1)) ** (1.0 / linear)  # Uniform in the ball.
    return np.hstack([direction * radius, rng.uniform(-yaw_rate, yaw_rate, size=(n, 1))])


def command_sequences(
    model: PlanarModel, protocol: TrackingProtocol
) -> tuple[np.ndarray, np.ndarray]:
    """(E, ticks, C) commands per control tick, and (E,) True for the reversal episodes."""
    protocol.validate()
    rng = np.random.default_rng(protocol.seed)
    ticks = int(round(protocol.duration_s / CONTROL_PERIOD_S))
    lo = max(1, int(round(protocol.segment_min_s / CONTROL_PERIOD_S)))
    hi = max(lo, int(round(protocol.segment_max_s / CONTROL_PERIOD_S)))
    linear, norm, _ = _command_bounds(model)
    out = np.zeros((protocol.episodes, ticks, model.command_size))
    reversal = np.zeros(protocol.episodes, dtype=bool)
    reversal[protocol.episodes - protocol.reversal_episodes :] = True
    for e in range(protocol.episodes):
        k, sign = 0, 1.0
        axis = rng.normal(size=linear)
        axis *= norm / np.linalg.norm(axis)
        while k < ticks:
            length = int(rng.integers(lo, hi + 1))
            if reversal[e]:
                command = np.append(sign * axis, 0.0)
                sign = -sign
            else:
                command = _random_commands(model, 1, rng)[0]
            out[e, k : k + length] = command
            k += length
    return out, reversal


@dataclass
class TrackingResult:
    """One measurement: error statistics (m) pooled over every sample of every episode."""

    robot: str
    model: str
    key: str  # `entry_key` of the model and its limits.
    limits: dict[str, float]
    protocol: dict[str, Any]
    samples: int
    error_p50_m: float
    error_p99_m: float
    error_max_m: float
    reversal_error_max_m: float  # the largest error in the reversal episodes.
    random_error_max_m: float  # ... and in the others.
    saturation_fraction: float  # controller updates whose allocation left the actuators' range.
    diagnostics_max: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def simulate(
    model: PlanarModel,
    tracker: BatchedTracker,
    commands: np.ndarray,
    initial_states: np.ndarray | None = None,
    sample_hz: float = 100.0,
    step_s: float = 0.001,
) -> dict[str, np.ndarray]:
    """Runs commands (E, ticks, C) through reference, controller and plant, on the Drake
    systems' schedule: tick k's command latched at `PLANT_OFFSET_S` + k dt, the controller
    updating at its offset + j h (never at a latch: see `quadrotor.QuadrotorGains`), the plant
    integrated by RK4 in steps of `step_s` (the controller's period and offset must be
    multiples of it).

    Returns `time` (T,), `error` (E, T) distance body - reference position at the sample
    times, `body` (E, T, 3) and `reference` (E, T, 11) there, `saturated` (E,) the number of
    saturated controller updates, `updates` the number of updates, `final_state` (E, n) the
    plants' states at the end, and the episode maxima of the tracker's diagnostics
    (`max_<name>`)."""
    n_ep, ticks, _ = commands.shape
    period = CONTROL_PERIOD_S
    dt = step_s
    per_update, offset, sample_every = _step_counts(tracker, sample_hz, dt)
    n_steps = int(round(ticks * period / dt))
    x_ref = np.zeros((n_ep, model.state_size)) if initial_states is None else initial_states.copy()
    u_ref = np.zeros((n_ep, model.command_size))
    t_k, length, tick = 0.0, PLANT_OFFSET_S, 0

    def reference(t: float) -> np.ndarray:
        nonlocal x_ref, u_ref, t_k, length, tick
        while tick < ticks and PLANT_OFFSET_S + tick * period < t:
            x_ref = model.step(x_ref, u_ref, length)
            u_ref = commands[:, tick]
            t_k, length = PLANT_OFFSET_S + tick * period, period
            tick += 1
        return reference_at(model, x_ref, u_ref, t - t_k, length)

    x = tracker.initial_state(reference(0.0))
    u = tracker.initial_input(x)
    times, errors, bodies, refs = [], [], [], []
    saturated = np.zeros(n_ep)
    updates = 0
    diag_max: dict[str, np.ndarray] = {}
    for i in range(n_steps + 1):
        t = i * dt
        if i % sample_every == 0:
            ref = reference(t)
            times.append(t)
            p = tracker.position(x)
            errors.append(np.linalg.norm(p - ref[:, :3], axis=1))
            bodies.append(p)
            refs.append(ref)
            for name, value in tracker.diagnostics(x).items():
                diag_max[name] = np.maximum(diag_max.get(name, value), value)
        if i == n_steps:
            break
        if i >= offset and (i - offset) % per_update == 0:
            u, sat = tracker.control(x, reference(t))
            saturated += sat
            updates += 1
        x = _rk4_step(tracker, x, u, dt)
    out = {
        "time": np.asarray(times),
        "error": np.stack(errors, axis=1),
        "body": np.stack(bodies, axis=1),
        "reference": np.stack(refs, axis=1),
        "saturated": saturated,
        "updates": np.asarray(updates),
        "final_state": x,
    }
    out.update({f"max_{k}": v for k, v in diag_max.items()})
    return out


def _step_counts(tracker: BatchedTracker, sample_hz: float, dt: float) -> tuple[int, int, int]:
    """(integration steps per controller update, steps to the first update, steps per
    sample); ValueError when a period is not a whole number of steps."""
    per_update = tracker.control_period / dt
    offset = tracker.control_offset / dt
    every = 1.0 / (sample_hz * dt)
    for label, ratio in (("period", per_update), ("offset", offset), ("sample period", every)):
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < (0 if label == "offset" else 1):
            raise ValueError(f"the {label} {ratio * dt} s is not a multiple of the {dt} s step")
    return int(round(per_update)), int(round(offset)), int(round(every))


def _rk4_step(tracker: BatchedTracker, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """The plants' states `x` after one RK4 step of `dt` under the held input `u`."""
    k1 = tracker.derivatives(x, u)
    k2 = tracker.derivatives(x + 0.5 * dt * k1, u)
    k3 = tracker.derivatives(x + 0.5 * dt * k2, u)
    k4 = tracker.derivatives(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def measure(
    robot: str,
    model: PlanarModel,
    tracker: BatchedTracker,
    protocol: TrackingProtocol,
    progress: Callable[[str], None] | None = None,
) -> TrackingResult:
    """The tracking-error statistics of `tracker` under `model`'s random commands."""
    commands, reversal = command_sequences(model, protocol)
    run = simulate(model, tracker, commands, sample_hz=protocol.sample_hz, step_s=protocol.step_s)
    error = run["error"]
    if progress:
        progress(f"{robot}/{model.name}: {error.size} samples")
    limits = {
        "max_speed": model.limits.max_speed,
        "max_acceleration": model.limits.max_acceleration,
        "max_yaw_rate": model.limits.max_yaw_rate,
    }
    return TrackingResult(
        robot=robot,
        model=model.name,
        key=entry_key(model),
        limits=limits,
        protocol=asdict(protocol),
        samples=int(error.size),
        error_p50_m=float(np.percentile(error, 50)),
        error_p99_m=float(np.percentile(error, 99)),
        error_max_m=float(error.max()),
        reversal_error_max_m=float(error[reversal].max()) if reversal.any() else 0.0,
        random_error_max_m=float(error[~reversal].max()) if (~reversal).any() else 0.0,
        saturation_fraction=float(run["saturated"].sum() / (run["updates"] * len(error))),
        diagnostics_max={k[4:]: float(np.max(v)) for k, v in run.items() if k.startswith("max_")},
    )


def entry_key(model: PlanarModel) -> str:
    """The table key of a model and its limits, e.g. 'ratelimited3d@v1.00,a3.00,w2.00' (the
    acceleration limit only where the model's motion depends on it)."""
    lim = model.limits
    accel = f",a{lim.max_acceleration:.2f}" if model.has_velocity_state else ""
    return f"{model.name}@v{lim.max_speed:.2f}{accel},w{lim.max_yaw_rate:.2f}"


class TrackingTable:
    """Measured tracking bounds: robot -> `entry_key` -> a `TrackingResult` dict."""

    def __init__(self, entries: dict[str, dict[str, dict[str, Any]]] | None = None) -> None:
        self.entries = entries or {}

    @classmethod
    def load(cls, path: Path | None = None) -> "TrackingTable":
        """The table at `path`, or the committed one shipped with the package."""
        if path is None:
            text = resources.files("nerfcbf_drake.robots").joinpath(TABLE_FILE).read_text()
        else:
            text = Path(path).read_text()
        return cls(json.loads(text)["robots"])

    def save(self, path: Path) -> None:
        text = json.dumps({"robots": self.entries}, indent=2, sort_keys=True)
        Path(path).write_text(text + "\n")

    def add(self, result: TrackingResult) -> None:
        self.entries.setdefault(result.robot, {})[result.key] = result.to_dict()

    def get(self, robot: str, model: PlanarModel) -> dict[str, Any]:
        """The entry of `robot` under `model` (and its limits), or UserError naming the
        command that measures it."""
        key = entry_key(model)
        try:
            return self.entries[robot][key]
        except KeyError:
            lim = model.limits
            raise UserError(
                f"no tracking measurement for robot '{robot}' with {key}; run python -m "
                f"diagrams.measure_tracking --robot {robot} --model {model.name} --max-speed "
                f"{lim.max_speed:g} --max-acceleration {lim.max_acceleration:g} "
                f"--max-yaw-rate {lim.max_yaw_rate:g} --update-table"
            ) from None

    def bound_m(self, robot: str, model: PlanarModel) -> float:
        """The measured bound (the largest error seen, m) of `robot` under `model`."""
        return float(self.get(robot, model)["error_max_m"])
