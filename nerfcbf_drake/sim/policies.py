"""Nominal policies: the command a human (or a script) asks for, before the safety filter.

Every policy is a LeafSystem with input `state` (the top-level state, used by a model whose
command is an acceleration to turn desired velocities into accelerations) and output `command`.
An *intent* is the body velocity a person asks for: [forward, left, yaw] for the planar models,
[forward, left, up, yaw] for a model that climbs (`intent_names`); teleop's R / F keys climb.

  * `ConstantPolicy` / `forward_policy`: the paper's worst case, straight at the wall
    (1 m/s, or 1 m/s^2 for the double integrator).
  * `ScriptedPolicy`: piecewise-constant commands, for tests and experiments.
  * `VelocityScriptPolicy`: piecewise-constant desired body velocities, tracked the way the
    teleop keys track them (the double integrator gets velocity-tracking accelerations).
  * `TeleopPolicy`: Meshcat keys and on-screen buttons.
  * `KeyScriptPolicy`: the real `TeleopPolicy` fed synthetic key presses and releases (a
    `ScriptedKeyboard` stands in for Meshcat), for campaigns of teleop-like episodes.
"""

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import List, Protocol

import numpy as np
from pydrake.systems.framework import LeafSystem

from nerfcbf_drake.options import option
from nerfcbf_drake.robots.dynamics import PlanarModel

TELEOP_SPEED = 0.5  # m/s per key.
TELEOP_YAW_RATE = 0.8  # rad/s per key.
TELEOP_HOLD_S = 0.6  # seconds a key press keeps acting; key auto-repeat refreshes it.
TELEOP_VELOCITY_GAIN = 2.0  # 1/s; double integrator: acceleration = gain * velocity error.

# Button label, key code, and the (forward, left, yaw) direction the key asks for.
TELEOP_KEYS = (
    ("Forward (Up)", "ArrowUp", (1, 0, 0)),
    ("Forward (W)", "KeyW", (1, 0, 0)),
    ("Back (Down)", "ArrowDown", (-1, 0, 0)),
    ("Back (S)", "KeyS", (-1, 0, 0)),
    ("Strafe left (A)", "KeyA", (0, 1, 0)),
    ("Strafe right (D)", "KeyD", (0, -1, 0)),
    ("Turn left (Left)", "ArrowLeft", (0, 0, 1)),
    ("Turn right (Right)", "ArrowRight", (0, 0, -1)),
)
# For a model that climbs: label, key code and the vertical direction.
TELEOP_CLIMB_KEYS = (("Up (R)", "KeyR", 1), ("Down (F)", "KeyF", -1))
TELEOP_STOP = ("Stop (Space)", "Space")
KEY_REPEAT_DELAY_S = 0.5  # A held key's first auto-repeat (typical OS default).
KEY_REPEAT_PERIOD_S = 1.0 / 30.0  # Auto-repeat rate of a held key.


class Buttons(Protocol):
    """Meshcat's button API, as `TeleopPolicy` reads it (a `ScriptedKeyboard` has it too)."""

    def AddButton(self, name: str, keycode: str = "") -> None:  # noqa: N802 (Meshcat's API)
        """Adds a button `name`, clicked by the key `keycode` too."""

    def GetButtonClicks(self, name: str) -> int:  # noqa: N802 (Meshcat's API)
        """How often button `name` was clicked so far."""


class _PolicyBase(LeafSystem):
    def __init__(self, model: PlanarModel, name: str) -> None:
        super().__init__()
        self.set_name(name)
        self.model = model
        self.DeclareVectorInputPort("state", model.state_size)
        self._output = self.DeclareVectorOutputPort("command", model.command_size, self._calc)

    def _calc(self, context, output):
        raise NotImplementedError


def intent_names(model: PlanarModel) -> tuple[str, ...]:
    """The entries of an intent (a velocity or key script's command) for `model`."""
    return ("forward", "left", "up", "yaw") if model.can_climb else ("forward", "left", "yaw")


def body_command(
    model: PlanarModel, forward: float, left: float, yaw_rate: float, up: float = 0.0
) -> np.ndarray:
    """Maps a (forward, left, yaw) intent, and `up` for a model that climbs, onto `model`'s
    command layout."""
    if model.can_climb:
        return np.array([forward, left, up, yaw_rate], dtype=np.float64)
    if not model.can_strafe:  # e.g. the Dubins car: no sideways motion.
        return np.array([forward, yaw_rate], dtype=np.float64)
    return np.array([forward, left, yaw_rate], dtype=np.float64)


def split_intent(model: PlanarModel, intent: Sequence[float]) -> tuple[float, float, float, float]:
    """(forward, left, yaw, up) of an intent laid out as `intent_names(model)`."""
    if model.can_climb:
        forward, left, up, yaw = (float(v) for v in intent)
        return forward, left, yaw, up
    forward, left, yaw = (float(v) for v in intent)
    return forward, left, yaw, 0.0


class ConstantPolicy(_PolicyBase):
    """Always asks for the same command."""

    def __init__(
        self,
        model: PlanarModel,
        command: Sequence[float] | np.ndarray,
        name: str = "constant_policy",
    ) -> None:
        super().__init__(model, name)
        self._command = np.asarray(command, dtype=np.float64)
        if self._command.shape != (model.command_size,):
            raise ValueError(
                f"{model.name}: command must have {model.command_size} entries "
                f"{model.command_names}, got {self._command.shape}"
            )

    def _calc(self, context, output):
        output.SetFromVector(self._command)


def forward_policy(model: PlanarModel, magnitude: float = 1.0) -> ConstantPolicy:
    """The paper's worst case: full magnitude straight ahead (m/s, or m/s^2 when accelerating)."""
    return ConstantPolicy(model, body_command(model, magnitude, 0.0, 0.0), name="forward_policy")


@dataclass
class ScriptSegment:
    """From `start` seconds on, ask for `command` (until the next segment starts)."""

    start: float = option(0.0, help="seconds from the start of the run", range="[0, 1e6]")
    command: List[float] = option(
        default_factory=list,
        help="the plant's command (velocity and key scripts: [forward, left, yaw])",
    )


class _PiecewiseConstant:
    """Segments' values from their start times on; zero before the first (both script policies).

    `size_error(start, n)` words the one-line error for a segment with n entries, not `size`.
    """

    def __init__(
        self,
        segments: Sequence[ScriptSegment],
        size: int,
        what: str,
        size_error: Callable[[float, int], str],
    ) -> None:
        segments = sorted(segments, key=lambda s: s.start)
        if not segments:
            raise ValueError(f"{what} needs at least one segment")
        for segment in segments:
            if len(segment.command) != size:
                raise ValueError(size_error(segment.start, len(segment.command)))
        self._starts = np.array([s.start for s in segments])
        self._values = np.array([s.command for s in segments], dtype=np.float64)
        self._size = size

    def at(self, t: float) -> np.ndarray:
        k = np.searchsorted(self._starts, t + 1e-9, side="right") - 1
        return self._values[k] if k >= 0 else np.zeros(self._size)


class ScriptedPolicy(_PolicyBase):
    """Piecewise-constant commands; zero before the first segment."""

    def __init__(
        self, model: PlanarModel, segments: Sequence[ScriptSegment], name: str = "scripted_policy"
    ) -> None:
        super().__init__(model, name)
        self._script = _PiecewiseConstant(
            segments,
            model.command_size,
            "a scripted policy",
            lambda start, n: (
                f"script segment at t={start} has {n} entries; {model.name} commands have "
                f"{model.command_size} {model.command_names}"
            ),
        )

    def _calc(self, context, output):
        output.SetFromVector(self._script.at(context.get_time()))


def velocity_tracking_command(
    model: PlanarModel,
    state: np.ndarray,
    forward: float,
    left: float,
    yaw_rate: float,
    up: float = 0.0,
) -> np.ndarray:
    """The command that asks `model` for body velocity (forward, left, and up for a model
    that climbs) and `yaw_rate`.

    A model whose command is a velocity takes it itself (the kinematic models, and the
    rate-limited ones, whose velocity slews to it); one whose command is an acceleration (the
    double integrators) gets the acceleration of a proportional law on the body-frame velocity
    error, which is how a person's keys drive it.
    """
    if model.command_is_acceleration:
        c, s = np.cos(state[3]), np.sin(state[3])
        v_body = np.array([c * state[4] + s * state[5], -s * state[4] + c * state[5]])
        if model.can_climb:
            error = np.array([forward, left, up]) - np.append(v_body, state[6])
            return np.append(TELEOP_VELOCITY_GAIN * error, yaw_rate)
        accel = TELEOP_VELOCITY_GAIN * (np.array([forward, left]) - v_body)
        return np.array([accel[0], accel[1], yaw_rate])
    return body_command(model, forward, left, yaw_rate, up)


class VelocityScriptPolicy(_PolicyBase):
    """Piecewise-constant desired body velocities [forward, left, yaw_rate] (m/s, rad/s;
    [forward, left, up, yaw_rate] for a model that climbs), zero before the first segment,
    whatever the plant (the Dubins car ignores `left`)."""

    def __init__(
        self,
        model: PlanarModel,
        segments: Sequence[ScriptSegment],
        name: str = "velocity_script_policy",
    ) -> None:
        super().__init__(model, name)
        names = intent_names(model)
        self._script = _PiecewiseConstant(
            segments,
            len(names),
            "a velocity script",
            lambda start, n: (
                f"velocity script segment at t={start} has {n} entries; {model.name} needs "
                f"{len(names)} [{', '.join(names)}]"
            ),
        )

    def _calc(self, context, output):
        forward, left, yaw, up = split_intent(self.model, self._script.at(context.get_time()))
        x = self.get_input_port(0).Eval(context)
        output.SetFromVector(velocity_tracking_command(self.model, x, forward, left, yaw, up))


class TeleopPolicy(_PolicyBase):
    """Drive with Meshcat keys or buttons: arrows/WASD to drive, strafe and turn, R / F to
    climb and descend (a model that climbs), Space stops.

    Each press keeps its motion going for `hold_s` seconds (a held key repeats, so holding it
    keeps driving). For the double integrators the keys ask for velocities, turned into
    accelerations by a proportional law on the velocity error.
    """

    def __init__(
        self,
        model: PlanarModel,
        meshcat: Buttons,
        speed: float = TELEOP_SPEED,
        yaw_rate: float = TELEOP_YAW_RATE,
        hold_s: float = TELEOP_HOLD_S,
        name: str = "teleop_policy",
    ) -> None:
        super().__init__(model, name)
        self._meshcat = meshcat
        self._speed, self._yaw_rate, self._hold_s = speed, yaw_rate, hold_s
        self._climb_keys = TELEOP_CLIMB_KEYS if model.can_climb else ()
        for label, key, _ in TELEOP_KEYS + self._climb_keys:
            meshcat.AddButton(label, key)
        meshcat.AddButton(*TELEOP_STOP)
        labels = [label for label, _, _ in TELEOP_KEYS + self._climb_keys] + [TELEOP_STOP[0]]
        self._clicks = {label: 0 for label in labels}
        self._active_until = {label: -np.inf for label in self._clicks}
        # The command reads the outside world (button clicks): never serve a cached value.
        # The port is a LeafOutputPort (pydrake's stub for DeclareVectorOutputPort says OutputPort).
        self._output.disable_caching_by_default()  # type: ignore[attr-defined]

    def _poll(self, now: float) -> None:
        for label in self._clicks:
            clicks = self._meshcat.GetButtonClicks(label)
            if clicks != self._clicks[label]:
                self._clicks[label] = clicks
                self._active_until[label] = now + self._hold_s
        if self._active_until[TELEOP_STOP[0]] > now:
            # Stop cancels every motion key pressed before it.
            self._active_until = {label: -np.inf for label in self._active_until}

    def desired_velocity(self, now: float) -> np.ndarray:
        """The intent the keys ask for at time `now`: (forward, left, yaw_rate), or
        (forward, left, up, yaw_rate) for a model that climbs (`intent_names`)."""
        self._poll(now)
        intent = np.zeros(3)
        for label, _, direction in TELEOP_KEYS:
            if self._active_until[label] > now:
                intent += direction
        intent = np.clip(intent, -1.0, 1.0) * np.array([self._speed, self._speed, self._yaw_rate])
        if not self._climb_keys:
            return intent
        up = sum(d for label, _, d in self._climb_keys if self._active_until[label] > now)
        return np.array([intent[0], intent[1], self._speed * float(np.clip(up, -1, 1)), intent[2]])

    def _calc(self, context, output):
        forward, left, yaw, up = split_intent(self.model, self.desired_velocity(context.get_time()))
        x = self.get_input_port(0).Eval(context)
        output.SetFromVector(velocity_tracking_command(self.model, x, forward, left, yaw, up))


# Key labels held for each sign of a (forward, left, yaw) intent component...
_INTENT_KEYS = (
    ("Forward (Up)", "Back (Down)"),
    ("Strafe left (A)", "Strafe right (D)"),
    ("Turn left (Left)", "Turn right (Right)"),
)
# ...and of a (forward, left, up, yaw) one.
_CLIMB_INTENT_KEYS = _INTENT_KEYS[:2] + (("Up (R)", "Down (F)"),) + _INTENT_KEYS[2:]


class ScriptedKeyboard:
    """A stand-in for Meshcat's button API (`AddButton`, `GetButtonClicks`) that plays a script.

    Each script segment ScriptSegment(start, [forward, left, yaw]) with entries in {-1, 0, 1}
    holds the matching keys (Up/Down, A/D, Left/Right) from `start` to the next segment's start;
    [0, 0, 0] releases everything. A segment of 4, [forward, left, up, yaw], also holds R / F.
    A held key clicks when pressed, then auto-repeats after KEY_REPEAT_DELAY_S every
    KEY_REPEAT_PERIOD_S, as a browser's keydown events do. The clicks seen are those up to
    `now` (set by the policy before it polls).
    """

    def __init__(self, segments: Sequence[ScriptSegment]) -> None:
        segments = sorted(segments, key=lambda s: s.start)
        clicks: dict[str, list[float]] = {}
        for k, segment in enumerate(segments):
            intent = np.asarray(segment.command, dtype=np.float64)
            if intent.shape not in ((3,), (4,)) or not np.all(np.isin(intent, (-1.0, 0.0, 1.0))):
                raise ValueError(
                    f"key script segment at t={segment.start}: command must be 3 "
                    f"entries in {{-1, 0, 1}} [forward, left, yaw] (4 with up: [forward, "
                    f"left, up, yaw]), got {list(segment.command)}"
                )
            keys = _CLIMB_INTENT_KEYS if len(intent) == 4 else _INTENT_KEYS
            end = segments[k + 1].start if k + 1 < len(segments) else np.inf
            first_repeat = segment.start + KEY_REPEAT_DELAY_S
            repeats: np.ndarray | list[float] = (
                np.arange(first_repeat, min(end, first_repeat + 3600.0), KEY_REPEAT_PERIOD_S)
                if first_repeat < end
                else []
            )
            for component, (plus, minus) in zip(intent, keys):
                if component != 0.0:
                    label = plus if component > 0 else minus
                    clicks.setdefault(label, []).extend([segment.start, *repeats])
        self._clicks = {label: np.sort(np.asarray(t)) for label, t in clicks.items()}
        self.buttons: list[tuple[str, str]] = []
        self.now = -np.inf

    def AddButton(self, name: str, keycode: str = "") -> None:  # noqa: N802 (Meshcat's API)
        """Records the button (the script, not clicks, drives it)."""
        self.buttons.append((name, keycode))

    def GetButtonClicks(self, name: str) -> int:  # noqa: N802 (Meshcat's API)
        """Clicks of button `name` up to `now`."""
        times = self._clicks.get(name)
        return 0 if times is None else int(np.searchsorted(times, self.now + 1e-9, side="right"))


class KeyScriptPolicy(TeleopPolicy):
    """`TeleopPolicy` driven by a `ScriptedKeyboard` playing `segments` (synthetic teleop)."""

    def __init__(
        self, model: PlanarModel, segments: Sequence[ScriptSegment], name: str = "key_script_policy"
    ) -> None:
        if not segments:
            raise ValueError("a key script needs at least one segment")
        self.keyboard = ScriptedKeyboard(segments)
        super().__init__(model, self.keyboard, name=name)

    def desired_velocity(self, now: float) -> np.ndarray:
        self.keyboard.now = now
        return super().desired_velocity(now)
