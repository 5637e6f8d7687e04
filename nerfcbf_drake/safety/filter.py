"""CBF safety filters as Drake LeafSystems: `CbfFilter` (any barrier), `VisualCbfFilter`.

At each tick's "filter" phase (see `timing`) a filter reads the current depth image, the nominal
command and the state estimate, runs its `search.CandidateSearch` (`cbf.VisualCbf` for the
visual CBF), and stores the filtered command and the step's diagnostics in its discrete state,
so the plant applies it over the coming period. The stored command is also the next tick's
warm start of the search (`CbfFilter.warm_start`). `SafetyController` is the ports/state/timing
base shared with the baselines.

Ports:
  input  `depth_image`      ImageDepth32F at the predictor's camera resolution;
  input  `nominal_command`  the command the human (or policy) asked for;
  input  `state_estimate`   the plant state as the robot believes it (never ground truth
                            unless the diagram deliberately wires it so);
  input  `tracking_ok`      [1.0] while the estimator trusts its estimate (`NerfSlam`'s
                            output of that name); below 0.5 the filter brakes and flags the
                            fault "tracking unhealthy". Unconnected: healthy (ground-truth
                            state needs no tracking);
  input  `frame_state`      (`CbfFilter`) optional: the state estimate at the tick the depth
                            image shows (`NerfSlam`'s `frame_state_estimate`, or
                            `frame_state.FrameStateHistory`); a late or dropped frame's
                            surfaces are then placed from where it was taken (observation
                            cap, crossing check). Unconnected: the image shows the current
                            state;
  output `command`          the filtered command;
  output `nominal_command`  the nominal this tick's decision was made for (the policy may
                            change between ticks, e.g. a key press; loggers and viewers read
                            this so they never pair a command with the wrong nominal);
  output `diagnostics`      vector named by `DIAGNOSTIC_NAMES`;
  output `timing`           the step's wall-clock parts, ms (`timing.FILTER_TIMING_NAMES`: the
                            image reads, the foresight renders, the whole step).
"""

import logging
import time
from typing import TYPE_CHECKING, Any, Optional, cast

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, Context, LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.safety.cbf import CbfConfig, VisualCbf
from nerfcbf_drake.safety.search import CandidateSearch, FaultLog, FilterResult
from nerfcbf_drake.sensing.rig import CameraRig
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S, FILTER_TIMING_NAMES

if TYPE_CHECKING:  # Annotations only: the predictors load scenes and renderers.
    from nerfcbf_drake.safety.predictors import ObservationPredictor

LOGGER = logging.getLogger(__name__)

DIAGNOSTIC_NAMES = (
    "h",  # barrier at the current image.
    "h_next",  # predicted barrier after the chosen command.
    "intervention",  # ||u - u0||.
    "intervened",  # 1 when u != u0.
    "infeasible",  # 1 when no candidate was certified safe (fallback applied).
    "candidates",  # predicted images this step, nominal included.
    "compute_ms",  # wall-clock time of the filter step.
    "min_depth",  # minimum depth of the current image (meters; NaN if unusable).
    "fault",  # 1 when the step braked on a fault (state, nominal, image, predictor, time).
)


def depth_image_to_array(image: ImageDepth32F) -> np.ndarray:
    """ImageDepth32F -> (h, w) float32 array (a copy)."""
    return np.array(image.data, dtype=np.float32, copy=True)[:, :, 0]


class SafetyController(LeafSystem):
    """The ports, state and timing every system between the policy and the plant shares.

    Subclasses implement `decide(depth, u0, state, step_index)`, returning the command and the
    diagnostics vector (`DIAGNOSTIC_NAMES`); this base calls it in the tick's filter phase and
    stores the command, the nominal it was decided for, and the diagnostics.
    """

    def __init__(
        self,
        model: PlanarModel,
        name: str,
        period: float = CONTROL_PERIOD_S,
        offset: float = FILTER_OFFSET_S,
    ) -> None:
        super().__init__()
        self.set_name(name)
        self.model = model
        self.period = period
        self._offset = offset
        self._tracking_faults = FaultLog()  # "tracking unhealthy", said once per spell.
        self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F()))
        self.DeclareVectorInputPort("nominal_command", model.command_size)
        self.DeclareVectorInputPort("state_estimate", model.state_size)
        self._tracking_port = self.DeclareVectorInputPort("tracking_ok", 1)
        self._command_index = self.DeclareDiscreteState(model.command_size)
        self._nominal_index = self.DeclareDiscreteState(model.command_size)
        diagnostics0 = np.zeros(len(DIAGNOSTIC_NAMES))
        diagnostics0[DIAGNOSTIC_NAMES.index("min_depth")] = np.nan
        # pydrake's stubs mistype numpy arguments (the shape read as float64).
        self._diagnostics_index = self.DeclareDiscreteState(BasicVector(diagnostics0))  # type: ignore[arg-type]
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._update)
        self.DeclareStateOutputPort("command", self._command_index)
        self.DeclareStateOutputPort("nominal_command", self._nominal_index)
        self.DeclareStateOutputPort("diagnostics", self._diagnostics_index)
        self._timing_index = self.DeclareDiscreteState(len(FILTER_TIMING_NAMES))
        self.DeclareStateOutputPort("timing", self._timing_index)
        # The foresight renders' share of the last `decide` (ms; NaN: not measured).
        self.last_foresight_ms = np.nan

    def decide(
        self, depth: np.ndarray, u0: np.ndarray, state: np.ndarray, step_index: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Returns (command, diagnostics) for one tick."""
        raise NotImplementedError

    def episode_metrics(self) -> dict[str, Any]:
        """What the controller itself knows about the episode beyond the logged diagnostics
        (JSON-able; `episode.run_episode` puts it in metrics.json under "controller").
        None here; a baseline reports its planner's history."""
        return {}

    def tracking_fault(
        self, depth: np.ndarray, u0: np.ndarray, state: np.ndarray, step_index: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """(command, diagnostics) of a tick whose state estimate is untrusted: braking, the
        step flagged infeasible and fault. Subclasses with a barrier report its h too."""
        try:
            command = np.asarray(self.model.brake_command(state, self.period), np.float64)
        except (ValueError, FloatingPointError):
            command = np.zeros(self.model.command_size)
        if not np.all(np.isfinite(command)):
            command = np.zeros(self.model.command_size)
        self._tracking_faults.log(step_index, "tracking unhealthy")
        u = self.model.clip_command(u0)[0] if np.all(np.isfinite(u0)) else np.zeros_like(u0)
        diagnostics = np.full(len(DIAGNOSTIC_NAMES), np.nan)
        values = dict(
            intervention=float(np.linalg.norm(command - u)),
            intervened=1.0,
            infeasible=1.0,
            candidates=0.0,
            compute_ms=0.0,
            fault=1.0,
        )
        for name, value in values.items():
            diagnostics[DIAGNOSTIC_NAMES.index(name)] = value
        return command, diagnostics

    def tracking_ok(self, context: Context) -> bool:
        """The `tracking_ok` input (healthy when unconnected)."""
        if not self._tracking_port.HasValue(context):
            return True
        # A vector port's Eval gives an array (pydrake's stub says object).
        return bool(self._tracking_port.Eval(context)[0] >= 0.5)  # type: ignore[index]

    def _decide_checked(self, context, depth):
        u0 = np.asarray(self.get_input_port(1).Eval(context), dtype=np.float64)
        state = np.asarray(self.get_input_port(2).Eval(context), dtype=np.float64)
        step_index = int(round((context.get_time() - self._offset) / self.period))
        if not self.tracking_ok(context):
            return (*self.tracking_fault(depth, u0, state, step_index), u0)
        self._tracking_faults.clear()
        return (*self.decide(depth, u0, state, step_index), u0)

    def read_depth(self, context: Context) -> np.ndarray:
        """The depth image(s) this controller decides on (the first camera's here)."""
        return depth_image_to_array(cast(ImageDepth32F, self.get_input_port(0).Eval(context)))

    def _update(self, context, discrete_state):
        start = time.perf_counter()
        depth = self.read_depth(context)  # Drake renders the image on its first read.
        sensed = time.perf_counter()
        self.last_foresight_ms = np.nan
        command, diagnostics, u0 = self._decide_checked(context, depth)
        discrete_state.set_value(self._command_index, command)
        discrete_state.set_value(self._nominal_index, u0)
        discrete_state.set_value(self._diagnostics_index, diagnostics)
        discrete_state.set_value(
            self._timing_index,
            [
                1e3 * (sensed - start),
                self.last_foresight_ms,
                1e3 * (time.perf_counter() - start),
            ],
        )


class CbfFilter(SafetyController):
    """Filters the nominal command with a discrete-time CBF: a `search.CandidateSearch`.

    Args:
        search: the CBF (its model, barrier and search budget), e.g. a `cbf.VisualCbf`.
        name: the system's name.
        period, offset: the discrete update's timing in seconds.
    """

    def __init__(
        self,
        search: CandidateSearch,
        name: str,
        period: float = CONTROL_PERIOD_S,
        offset: float = FILTER_OFFSET_S,
    ) -> None:
        super().__init__(search.model, name, period, offset)
        self.cbf = search
        self._frame_state_port = self.DeclareVectorInputPort("frame_state", search.model.state_size)
        # Hand-offs from `_decide_checked` to `decide` within one update (read from the
        # context there, never carried between updates).
        self._frame_state: Optional[np.ndarray] = None
        self._warm_start: Optional[np.ndarray] = None

    def warm_start(self, context: Context) -> Optional[np.ndarray]:
        """The search's warm start: the command this filter applied last tick, read from its
        own discrete state, when a search decided it (the `candidates` diagnostic > 0); None
        before the first decision and after a fault. Being context state, it resets with the
        context (a new simulation starts cold) and never leaks between contexts, as a member
        would."""
        # pydrake's stub takes an int; a DiscreteStateIndex is what Drake accepts.
        index = self._diagnostics_index
        diagnostics = context.get_discrete_state(index).get_value()  # type: ignore[call-overload]
        if not diagnostics[DIAGNOSTIC_NAMES.index("candidates")] > 0:
            return None
        command = context.get_discrete_state(self._command_index)  # type: ignore[call-overload]
        return np.array(command.get_value(), np.float64)

    def _decide_checked(self, context, depth):
        self._frame_state = (
            np.asarray(self._frame_state_port.Eval(context), np.float64)
            if self._frame_state_port.HasValue(context)
            else None
        )
        self._warm_start = self.warm_start(context)
        return super()._decide_checked(context, depth)

    def tracking_fault(
        self, depth: np.ndarray, u0: np.ndarray, state: np.ndarray, step_index: int
    ) -> tuple[np.ndarray, np.ndarray]:
        return self._diagnose(
            self.cbf.solve(depth, u0, state, step_index=step_index, tracking_ok=False), step_index
        )

    def decide(
        self, depth: np.ndarray, u0: np.ndarray, state: np.ndarray, step_index: int
    ) -> tuple[np.ndarray, np.ndarray]:
        # The barrier checks the image (size, dtype, axes) against its camera; faults brake
        # and are logged by the search.
        return self._diagnose(
            self.cbf.solve(
                depth,
                u0,
                state,
                step_index=step_index,
                frame_state=self._frame_state,
                warm_start=self._warm_start,
            ),
            step_index,
        )

    def _diagnose(self, result: FilterResult, step_index: int) -> tuple[np.ndarray, np.ndarray]:
        self.last_foresight_ms = result.foresight_ms
        if result.infeasible and not result.fault:
            LOGGER.warning(
                "step %d: no safe command found (h=%.3f); applying fallback %s (predicted h=%.3f)",
                step_index,
                result.h,
                np.round(result.command, 3),
                result.h_next,
            )
        return result.command, np.array(
            [
                result.h,
                result.h_next,
                result.intervention,
                float(result.intervened),
                float(result.infeasible),
                result.candidates,
                result.compute_ms,
                result.min_depth,
                float(bool(result.fault)),
            ]
        )


class VisualCbfFilter(CbfFilter):
    """Filters the nominal command with the discrete-time visual CBF (`cbf.VisualCbf`).

    Args:
        model: the plant's `dynamics.PlanarModel` (for f(x, u) and braking).
        predictor: an `ObservationPredictor` for foresight.
        config: a `cbf.CbfConfig`.
        period, offset: the discrete update's timing in seconds.
    """

    def __init__(
        self,
        model: PlanarModel,
        predictor: "ObservationPredictor",
        config: Optional[CbfConfig] = None,
        period: float = CONTROL_PERIOD_S,
        offset: float = FILTER_OFFSET_S,
    ) -> None:
        super().__init__(
            VisualCbf(model, predictor, config, dt=period), "visual_cbf_filter", period, offset
        )


class RigCbfFilter(CbfFilter):
    """The visual CBF over a camera rig (`rig_barrier.RigVisualCbf`).

    Ports: those of `VisualCbfFilter`, with `depth_image` the rig's first camera, plus
      input  `depth_image_<name>`  ImageDepth32F of each further rig camera, in rig order;
      output `min_camera`          index (in the rig) of the camera whose image held the
                                   minimum at this tick's decision (-1: none, unusable).

    Args:
        model: the plant's `dynamics.PlanarModel`.
        predictor: an `ObservationPredictor` with the rig cameras' optics.
        rig: a `rig.CameraRig`.
        config: a `cbf.CbfConfig`.
        period, offset: the discrete update's timing in seconds.
    """

    def __init__(
        self,
        model: PlanarModel,
        predictor: "ObservationPredictor",
        rig: CameraRig,
        config: Optional[CbfConfig] = None,
        period: float = CONTROL_PERIOD_S,
        offset: float = FILTER_OFFSET_S,
    ) -> None:
        from nerfcbf_drake.safety.rig_barrier import RigVisualCbf

        super().__init__(
            RigVisualCbf(model, predictor, rig, config, dt=period),
            "visual_cbf_filter",
            period,
            offset,
        )
        self.rig = rig
        self._depth_ports = [self.get_input_port(0)] + [
            self.DeclareAbstractInputPort(
                f"depth_image_{c.name}", AbstractValue.Make(ImageDepth32F())
            )
            for c in rig.cameras[1:]
        ]
        # pydrake's stub takes only an ndarray; any sequence of numbers works.
        self._min_camera_index = self.DeclareDiscreteState(BasicVector([-1.0]))  # type: ignore[call-overload]
        self.DeclareStateOutputPort("min_camera", self._min_camera_index)

    def read_depth(self, context: Context) -> np.ndarray:
        """The rig's depth images (K, h, w), in rig order."""
        return np.stack(
            [
                depth_image_to_array(cast(ImageDepth32F, port.Eval(context)))
                for port in self._depth_ports
            ]
        )

    def _update(self, context, discrete_state):
        self.cbf.barrier.last_min_camera = -1
        super()._update(context, discrete_state)
        discrete_state.set_value(self._min_camera_index, [float(self.cbf.barrier.last_min_camera)])
