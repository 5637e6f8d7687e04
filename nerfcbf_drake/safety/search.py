"""The bounded candidate search of a discrete-time CBF (the paper's Algorithm 1), for any barrier.

A command u is safe when the predicted barrier after it satisfies h(x_t+1) <= alpha * h(x_t).
`CandidateSearch.solve` checks the nominal command first (one prediction); if it is not safe,
it evaluates at most `max_batches` batches of candidates (the first batch starts with a line
search from the nominal towards braking, the rest are Gaussian) and applies the certified one
nearest to the nominal. When no candidate is safe it returns the evaluated candidate with the
lowest predicted h, braking always among them and winning ties (a predictor that gives every
candidate the same h, or +inf to all, brakes), and flags the step infeasible. It never returns
the unfiltered nominal command unless that command was certified safe.

Faults brake, are flagged (`infeasible`, and `fault` says why) and logged, and the loop goes on:
a state estimate or nominal that is not finite, a state estimate whose tracking is unhealthy
(`tracking_ok=False`: fault "tracking unhealthy"), an unusable current image, a predictor that
raises or returns the wrong shape, a step that overruns `step_budget_ms`. The braking command is
always finite. A malformed current image (wrong size, dtype or axes) is a wiring error and
raises ValueError (`barrier.check_depth_image`).

Robust reference (`CbfConfig.robust_reference`): when the barrier's predictor takes a margin m
off its depths (the NeRF map's calibrated bound on its own error), a predicted h is a robust
upper bound of the true one and the condition is h_pred(x_t+1) <= alpha * h_ref with
h_ref = max(h(x_t), min(h_pred(x_t), 0)): the same prediction at the current state (no motion)
when it is the worse and still safe. Safety is kept -- true h(x_t+1) <= h_pred(x_t+1) <=
alpha * h_ref <= 0 -- and the margin enters the stopping distance once, not twice: against the
observed h, even standing still predicts h + m (more with the rig's range scale), so the
condition admitted nothing within (m + bias) / (1 - alpha) of d_c, and a double integrator
resting near a surface (a step away from it means speed, which its barrier charges) found
every candidate infeasible for the whole episode. Without a margin (ground-truth foresight)
the condition is the paper's, on the observed h.

The barrier (`barrier.Barrier`: h now from the observation, predicted h at candidate next
states) is a separate piece: the visual CBF (`cbf.VisualCbf`) and the density CBF
(`baselines.density_cbf`) are this search with different barriers.
"""

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.timing import CONTROL_PERIOD_S

if TYPE_CHECKING:  # Annotations only: the search imports no Drake.
    from nerfcbf_drake.robots.dynamics import PlanarModel
    from nerfcbf_drake.safety.barrier import Barrier

LOGGER = logging.getLogger(__name__)

# Predicted h within this of the best candidate's counts as a tie, which braking wins.
TIE_TOLERANCE = 1e-9


class SearchConfig(Protocol):
    """The search's parameters (a `cbf.CbfConfig` has them)."""

    alpha: float
    batch_size: int
    max_batches: int
    candidate_std: float
    line_search_candidates: int
    seed: int
    step_budget_ms: float
    robust_reference: bool


@dataclass
class FilterResult:
    """One control step of the filter."""

    command: np.ndarray
    h: float  # barrier at the current image.
    h_next: float  # predicted barrier after the chosen command.
    intervention: float  # ||u - u0||.
    intervened: bool
    infeasible: bool
    candidates: int  # predicted images rendered this step (nominal included).
    compute_ms: float
    min_depth: float  # minimum depth of the current image (NaN if unusable).
    fault: str = ""  # why the step braked without a complete search; "" when it searched.
    foresight_ms: float = 0.0  # wall-clock share of `compute_ms` in the barrier's predictions.


class CandidateSearch:
    """Nominal first, bounded batches, fallback: the search half of a CBF safety filter.

    Args:
        model: a `dynamics.PlanarModel` for f(x, u), saturation and braking.
        barrier: a `barrier.Barrier`.
        config: a `cbf.CbfConfig` (alpha and the search budget: `SearchConfig`).
        dt: the control period in seconds.
    """

    def __init__(
        self,
        model: "PlanarModel",
        barrier: "Barrier",
        config: SearchConfig,
        dt: float = CONTROL_PERIOD_S,
    ) -> None:
        self.model = model
        self.barrier = barrier
        self.config = config
        self.dt = dt

    def predict_barrier(
        self,
        state: np.ndarray,
        commands: np.ndarray,
        depth_now: np.ndarray | None = None,
        frame_state: np.ndarray | None = None,
    ) -> np.ndarray:
        """Predicted h after each command (N, C) from `state` (see `Barrier.predict`).

        `frame_state`: the state the current image `depth_now` was taken at, when older than
        `state` (a late or dropped frame); the barrier places that image's surfaces from it
        (observation cap, crossing check). None: the image shows `state`."""
        next_states = self.model.step(state, commands, self.dt)
        return self.barrier.predict(
            state if frame_state is None else frame_state, next_states, depth_now
        )

    def prediction_margin(self) -> float:
        """The margin (m) the barrier's predictor takes off its depths (0 without one)."""
        margin = getattr(getattr(self.barrier, "predictor", None), "margin", 0.0)
        try:
            return float(margin) if margin is not None and np.isfinite(margin) else 0.0
        except (TypeError, ValueError):
            return 0.0

    def candidate_batch(
        self, rng: np.random.Generator, u0: np.ndarray, u_brake: np.ndarray, first: bool
    ) -> np.ndarray:
        """One batch of candidate commands (the first opens with the line search)."""
        cfg = self.config
        n_line = cfg.line_search_candidates if first else 0
        fractions = np.arange(1, n_line + 1) / max(n_line, 1)
        line = u0[None, :] + fractions[:, None] * (u_brake - u0)[None, :]
        gaussian = rng.normal(0.0, cfg.candidate_std, size=(cfg.batch_size - n_line, u0.size))
        return self.model.clip_command(np.vstack([line, gaussian]))

    def brake(self, state: npt.ArrayLike) -> np.ndarray:
        """The braking command at `state`, finite whatever the state holds."""
        try:
            command = np.asarray(self.model.brake_command(state, self.dt), dtype=np.float64)
        except (ValueError, FloatingPointError):
            command = np.zeros(self.model.command_size)
        return command if np.all(np.isfinite(command)) else np.zeros(self.model.command_size)

    def solve(
        self,
        depth: np.ndarray,
        u0: npt.ArrayLike,
        state: npt.ArrayLike,
        step_index: int = 0,
        tracking_ok: bool = True,
        frame_state: npt.ArrayLike | None = None,
    ) -> FilterResult:
        """Filters nominal command `u0` given the current depth image and state estimate.

        `step_index` seeds this step's candidate draw so runs are reproducible regardless of how
        often the filter is evaluated. `tracking_ok=False` (the estimator says its estimate is
        not to be trusted) brakes with the fault "tracking unhealthy". `frame_state`: the
        state estimate at the time the image shows (see `predict_barrier`; None: `state`).
        """
        start = time.perf_counter()
        cfg = self.config
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        u0 = np.asarray(u0, dtype=np.float64).reshape(-1)
        if u0.size != self.model.command_size:
            raise ValueError(
                f"nominal command must have {self.model.command_size} entries, got {u0.size}"
            )
        if state.size != self.model.state_size:
            raise ValueError(
                f"state estimate must have {self.model.state_size} entries, got {state.size}"
            )
        h_now, observed_min = self.barrier.current(depth, state)  # Raises on a malformed image.
        u_brake = self.brake(state)
        nominal_ok = bool(np.all(np.isfinite(u0)))
        # Saturation is the plant's business, not an intervention: compare against the command
        # the plant would actually execute. A broken nominal has no distance to anything, so
        # the intervention is reported against 0 (and the step counts as intervened).
        u0 = self.model.clip_command(u0)[0] if nominal_ok else np.zeros_like(u0)
        evaluated = 0
        foresight_s = 0.0

        def foresee(predict_fn, *args):
            nonlocal foresight_s
            started = time.perf_counter()
            try:
                return predict_fn(*args)
            finally:
                foresight_s += time.perf_counter() - started

        def elapsed_ms():
            return 1e3 * (time.perf_counter() - start)

        def finish(command, h_next, infeasible, fault=""):
            if fault:
                LOGGER.warning("step %d: %s; braking", step_index, fault)
            intervention = float(np.linalg.norm(command - u0))
            return FilterResult(
                command=np.asarray(command, dtype=np.float64),
                h=h_now,
                h_next=float(h_next),
                intervention=intervention,
                intervened=bool(intervention > 1e-9 or not nominal_ok),
                infeasible=infeasible,
                candidates=evaluated,
                compute_ms=elapsed_ms(),
                min_depth=observed_min,
                fault=fault,
                foresight_ms=1e3 * foresight_s,
            )

        def overran():
            return elapsed_ms() > cfg.step_budget_ms

        def overrun_brake():
            return finish(
                u_brake,
                np.nan,
                True,
                f"step took {elapsed_ms():.0f} ms, over its budget of {cfg.step_budget_ms:g} ms",
            )

        def predict(commands):
            nonlocal evaluated
            evaluated += len(commands)
            h = np.asarray(
                foresee(self.predict_barrier, state, commands, depth, frame_state),
                dtype=np.float64,
            )
            if h.shape != (len(commands),):
                raise ValueError(f"barrier returned shape {h.shape} for {len(commands)} candidates")
            return np.where(np.isnan(h), np.inf, h)

        if not np.all(np.isfinite(state)):
            return finish(u_brake, np.nan, True, "state estimate is not finite")
        if frame_state is not None:
            frame_state = np.asarray(frame_state, dtype=np.float64).reshape(-1)
            if frame_state.size != state.size or not np.all(np.isfinite(frame_state)):
                return finish(u_brake, np.nan, True, "frame state estimate is not finite")
        if not nominal_ok:
            return finish(u_brake, np.nan, True, "nominal command is not finite")
        if not tracking_ok:
            return finish(u_brake, np.nan, True, "tracking unhealthy")
        if not np.isfinite(h_now):
            # Nothing can be certified from an unusable image.
            return finish(u_brake, np.inf, True, "current image is unusable")

        try:
            h_ref = h_now
            if cfg.robust_reference and self.prediction_margin() > 0.0:
                # The rate condition on the robust prediction (module docstring).
                here = frame_state if frame_state is not None else state
                evaluated += 1
                h_here = float(
                    np.asarray(
                        foresee(self.barrier.predict, here, state[None], depth), dtype=np.float64
                    ).reshape(-1)[0]
                )
                if np.isfinite(h_here):
                    h_ref = max(h_now, min(h_here, 0.0))
            threshold = cfg.alpha * h_ref
            h_nominal = predict(u0[None])[0]
            if overran():
                return overrun_brake()
            if h_nominal <= threshold:
                return finish(u0, h_nominal, False)
            rng = np.random.default_rng([cfg.seed, int(step_index)])
            best_h, best_u, h_brake = np.inf, u_brake, None
            for batch_index in range(cfg.max_batches):
                first = batch_index == 0
                candidates = self.candidate_batch(rng, u0, u_brake, first)
                h_next = predict(candidates)
                if first and cfg.line_search_candidates > 0:
                    h_brake = h_next[cfg.line_search_candidates - 1]  # The line ends at braking.
                if overran():
                    return overrun_brake()
                safe = h_next <= threshold
                if np.any(safe):
                    distance = np.linalg.norm(candidates - u0[None, :], axis=1)
                    distance[~safe] = np.inf
                    k = int(np.argmin(distance))
                    return finish(candidates[k], h_next[k], False)
                k = int(np.argmin(h_next))
                if h_next[k] < best_h:
                    best_h, best_u = h_next[k], candidates[k]
            if h_brake is None:
                # Braking was not among the candidates: weigh it too before falling back.
                h_brake = predict(u_brake[None])[0]
        except Exception as error:  # noqa: BLE001 -- any predictor fault brakes; the loop goes on.
            LOGGER.debug("step %d: prediction failed", step_index, exc_info=True)
            return finish(
                u_brake, np.nan, True, f"prediction failed ({type(error).__name__}: {error})"
            )
        if overran():
            return overrun_brake()
        # Infeasible within budget: the least unsafe candidate seen, braking winning ties (and
        # whenever nothing had a finite prediction), never the bare nominal.
        if h_brake <= best_h + TIE_TOLERANCE or not np.isfinite(best_h):
            return finish(u_brake, h_brake, True)
        return finish(best_u, best_h, True)
