"""The bounded command search of a discrete-time CBF (the paper's Algorithm 1), for any barrier.

A command u is safe when the predicted barrier after it satisfies h(x_t+1) <= alpha * h(x_t).
`CandidateSearch.solve` checks the nominal command first (one prediction); if it is not safe,
it evaluates at most `max_batches` batches of at most `batch_size` candidates and applies the
certified one nearest to the nominal. Two searches propose the candidates
(`CbfConfig.search`):

  * `boundary` (the default, `BoundarySearch`): deterministic. The first batch holds braking
    (and twice it: with a velocity state, the command that ends the step where it began), the
    last tick's answer (the warm start, `solve(warm_start=)`) and finite-difference probes
    of h around it (without a warm start: probes around the nominal and points on the segment
    from the nominal to braking);
    later batches project the nominal onto the cutting-plane model of the certified set built
    from those probes (the least change the model allows), evaluate a short radial bracket
    beyond that point and probe there again, until the best certified change is within
    `refine_tolerance` of the model's bound or the budget is spent. Seeded Gaussian candidates
    are drawn only when the model has nothing to offer (no finite gradient). The warm start
    wins over a candidate that is not nearer by more than the tolerance, so a held nominal in
    a fixed scene settles on one command.
  * `paper` (`PaperSearch`): the paper's batches, unchanged: the first batch opens with
    `line_search_candidates` points from the nominal towards braking, the rest are
    N(0, candidate_std^2 I) draws seeded by (seed, step index); the first batch with a
    certified candidate ends the search.

When no candidate is safe the step returns the evaluated candidate with the lowest predicted
h, braking always among them and winning ties (a predictor that gives every candidate the
same h, or +inf to all, brakes), and is flagged infeasible. It never returns the unfiltered
nominal command unless that command was certified safe.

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
observed h, even standing still predicts h + m, so the condition admitted nothing within
(m + bias) / (1 - alpha) of d_c, and a double integrator resting near a surface (a step away
from it means speed, which its barrier charges) found every candidate infeasible for the whole
episode. Without a margin (ground-truth foresight) the condition is the paper's, on the
observed h.

The barrier (`barrier.Barrier`: h now from the observation, predicted h at candidate next
states) is a separate piece: the visual CBF (`cbf.VisualCbf`) and the density CBF
(`baselines.density_cbf`) are this search with different barriers.
"""

import itertools
import logging
import re
import time
import typing
from dataclasses import dataclass
from functools import partial
from typing import (
    TYPE_CHECKING,
    Any,
    Callable,
    Dict,
    List,
    Literal,
    Optional,
    Protocol,
    Sequence,
    Set,
    Tuple,
)

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.timing import CONTROL_PERIOD_S

if TYPE_CHECKING:  # Annotations only: the search imports no Drake.
    from nerfcbf_drake.robots.dynamics import PlanarModel
    from nerfcbf_drake.safety.barrier import Barrier

LOGGER = logging.getLogger(__name__)

# Predicted h within this of the best candidate's counts as a tie, which braking wins.
TIE_TOLERANCE = 1e-9
# The searches `CbfConfig.search` names.
# The candidate searches (`CbfConfig.search`): the deterministic warm-started one, and the
# paper's line and Gaussian batches.
Search = Literal["boundary", "paper"]
SEARCHES = typing.get_args(Search)
# Command step of the boundary search's finite-difference probes (m/s, m/s^2 or rad/s).
PROBE_STEP = 0.02
# Radial bracket of the boundary search: points u0 + (1 + tau) (q - u0) beyond the model's
# projection q (tau 0: q itself). The model is an outer approximation of the certified set, so
# q itself is often just outside it; the bracket finds the boundary along the same direction.
BRACKET = (0.0, 0.01, 0.03, 0.1, 0.3)
# The projection uses at most this many cutting planes (the most recent ones).
MAX_CUTS = 8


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
    refine_tolerance: float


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


class _Overrun(Exception):
    """A batch ended past the step's time budget."""


class Evaluations:
    """Every candidate a step's search has predicted: the nearest certified one, the least
    unsafe one, and braking's h.

    Args:
        predict: commands (N, C) -> predicted h (N,) (NaN already read as +inf).
        threshold: alpha * h_ref; a command with h <= threshold is certified.
        u0: the (clipped) nominal, the point distances are measured from.
        overran: () -> True once the step is over its time budget.
        h_nominal: the nominal's predicted h (already known: the search does not repeat it).
    """

    def __init__(
        self,
        predict: Callable[[np.ndarray], np.ndarray],
        threshold: float,
        u0: np.ndarray,
        overran: Callable[[], bool],
        h_nominal: float = np.nan,
    ) -> None:
        self._predict = predict
        self._overran = overran
        self.threshold = float(threshold)
        self.u0 = u0
        self.h_nominal = h_nominal
        self.commands: List[np.ndarray] = []
        self.h: List[float] = []
        self.best_h: float = np.inf  # The least unsafe candidate so far.
        self.best_u: Optional[np.ndarray] = None
        self.safe_u: Optional[np.ndarray] = None  # The nearest certified candidate so far.
        self.safe_h = np.inf
        self.safe_distance = np.inf

    def __call__(self, candidates: np.ndarray) -> np.ndarray:
        """Predicts h for `candidates` (N, C) and records them; raises `_Overrun` past the
        time budget."""
        candidates = np.atleast_2d(candidates)
        h_next = self._predict(candidates)
        if self._overran():
            raise _Overrun()
        self.commands.extend(candidates)
        self.h.extend(h_next)
        k = int(np.argmin(h_next))
        if h_next[k] < self.best_h:
            self.best_h, self.best_u = h_next[k], candidates[k]
        safe = h_next <= self.threshold
        if np.any(safe):
            distance = np.linalg.norm(candidates - self.u0[None, :], axis=1)
            distance[~safe] = np.inf
            k = int(np.argmin(distance))
            if distance[k] < self.safe_distance:
                self.safe_u, self.safe_h, self.safe_distance = candidates[k], h_next[k], distance[k]
        return h_next


class CommandSearch(Protocol):
    """What proposes a step's candidates (`CbfConfig.search` picks one)."""

    def search(
        self,
        evaluate: Evaluations,
        u0: np.ndarray,
        u_brake: np.ndarray,
        warm_start: npt.ArrayLike | None,
        step_index: int,
    ) -> Optional[float]:
        """Runs the batches through `evaluate`; returns braking's predicted h (None when a
        certified candidate ended the search before braking was predicted)."""
        ...


class PaperSearch:
    """The paper's search: a line towards braking in the first batch, then Gaussian batches;
    the first batch with a certified candidate ends it (module docstring)."""

    def __init__(self, model: "PlanarModel", config: SearchConfig) -> None:
        self.model = model
        self.config = config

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

    def search(
        self,
        evaluate: Evaluations,
        u0: np.ndarray,
        u_brake: np.ndarray,
        warm_start: npt.ArrayLike | None,
        step_index: int,
    ) -> Optional[float]:
        """Runs the batches through `evaluate` (`Evaluations`); returns braking's h (None when
        a certified candidate ended the search before braking was predicted)."""
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, int(step_index)])
        h_brake = None
        for batch_index in range(cfg.max_batches):
            first = batch_index == 0
            candidates = self.candidate_batch(rng, u0, u_brake, first)
            h_next = evaluate(candidates)
            if first and cfg.line_search_candidates > 0:
                h_brake = h_next[cfg.line_search_candidates - 1]  # The line ends at braking.
            if evaluate.safe_u is not None:
                return h_brake
        if h_brake is None:
            # Braking was not among the candidates: weigh it too before falling back.
            h_brake = evaluate(u_brake[None])[0]
        return h_brake


def _project(
    u0: np.ndarray, cuts: Sequence[Tuple[np.ndarray, float]], free: Optional[np.ndarray] = None
) -> Optional[np.ndarray]:
    """The point nearest `u0` with g . u <= b for every cut (g, b), moving only the `free`
    axes (boolean mask; None: all), by enumerating the active sets of at most that many cuts
    (exact for the few cuts of one step); None if there is none."""
    if not cuts:
        return None
    free = np.ones(u0.size, bool) if free is None else np.asarray(free, bool)
    G = np.array([g for g, _ in cuts])
    b = np.array([b for _, b in cuts])
    if np.all(G @ u0 <= b + 1e-12):
        return u0.copy()
    Gf = G[:, free]
    best, best_d = None, np.inf
    for size in range(1, min(len(cuts), int(free.sum())) + 1):
        for active in itertools.combinations(range(len(cuts)), size):
            A = Gf[list(active)]
            gram = A @ A.T
            if abs(np.linalg.det(gram)) < 1e-12:
                continue
            lam = np.linalg.solve(gram, G[list(active)] @ u0 - b[list(active)])
            if np.any(lam < -1e-12):
                continue
            u = u0.copy()
            u[free] -= A.T @ lam
            if np.all(G @ u <= b + 1e-9):
                d = float(np.linalg.norm(u - u0))
                if d < best_d:
                    best, best_d = u, d
    return best


# A command's identity within a step (`_key`).
_Key = Tuple[float, ...]
# A bisection line of the boundary search: [direction, lo, hi], its bracket narrowed in place.
_Line = List[Any]


def _key(u: np.ndarray) -> _Key:
    """A command's identity within a step (rounded, so clipping noise is the same point)."""
    return tuple(np.round(np.asarray(u, dtype=np.float64), 12).tolist())


class BoundarySearch:
    """Deterministic search on the certified boundary, warm-started (module docstring).

    h is modelled by cutting planes: at an anchor p with finite h and a finite-difference
    gradient g, h(u) >= h(p) + g (u - p) wherever h is convex (a minimum depth over planar
    surfaces moved by the command, and a velocity norm, are), so the certified set lies inside
    every cut's half-space and the projection q of u0 onto their intersection bounds the least
    certified change from below. Each later batch evaluates q, its probes (the next cut), the
    projection that keeps the nominal's yaw rate (a wall seen head-on makes min depth kinked
    in yaw, where a linear model trades a little yaw for a lot of speed that the kink then
    refuses) and short radial brackets beyond both. Where h is not convex the model only
    proposes: every command applied is certified by its own prediction.

    Among the certified candidates within `refine_tolerance` of the nearest, the one nearest
    the warm start is applied: the distance to u0 is flat along the certified boundary near
    its optimum, so without that rule near-equal commands far apart would alternate.
    """

    def __init__(self, model: "PlanarModel", config: SearchConfig) -> None:
        self.model = model
        self.config = config
        # The axes that move the robot (all but the yaw rate).
        self.translation = np.array([n != "yaw_rate" for n in model.command_names])

    def _clip(self, commands: npt.ArrayLike) -> np.ndarray:
        return self.model.clip_command(np.atleast_2d(commands))

    def _probes(self, p: np.ndarray) -> np.ndarray:
        """Two probes per command axis, `PROBE_STEP` either side of p (central differences:
        at a kink of h they give the mean slope, not one side's), clipped to the limits."""
        steps = np.diag(np.full(p.size, PROBE_STEP))
        return self._clip(np.vstack([p[None, :] + steps, p[None, :] - steps]))

    @staticmethod
    def _cut(
        p: np.ndarray, h_p: float, probes: np.ndarray, h_probes: np.ndarray, threshold: float
    ) -> Optional[Tuple[np.ndarray, float]]:
        """The cut g . u <= b of the linear model through p and its probes, or None. An axis
        with one probe refused (+inf, e.g. by the crossing check) takes the other side's
        one-sided slope."""
        if not np.isfinite(h_p):
            return None
        d = p.size
        g = np.zeros(d)
        for i in range(d):
            sides = [
                (probes[j, i] - p[i], h_probes[j])
                for j in (i, i + d)
                if np.isfinite(h_probes[j]) and abs(probes[j, i] - p[i]) > 1e-12
            ]
            if len(sides) == 2:
                g[i] = (sides[0][1] - sides[1][1]) / (sides[0][0] - sides[1][0])
            elif len(sides) == 1:
                g[i] = (sides[0][1] - h_p) / sides[0][0]
            else:
                return None
        if not np.all(np.isfinite(g)) or np.linalg.norm(g) < 1e-9:
            return None
        return g, float(threshold - h_p + g @ p)

    def search(
        self,
        evaluate: Evaluations,
        u0: np.ndarray,
        u_brake: np.ndarray,
        warm_start: npt.ArrayLike | None,
        step_index: int,
    ) -> float:
        """Runs the batches through `evaluate` (`Evaluations`); returns braking's h."""
        cfg = self.config
        budget = cfg.max_batches * cfg.batch_size
        tolerance = cfg.refine_tolerance * max(float(np.linalg.norm(u0)), 0.1)
        u_brake = self._clip(u_brake)[0]
        known: Dict[_Key, float] = {_key(u0): evaluate.h_nominal}  # Every h of this step.
        cuts: List[Tuple[np.ndarray, float]] = []
        anchored: Set[_Key] = set()
        lines: Optional[List[_Line]] = None  # Bisection lines from u0 to the first certified.
        warm = self._warm(warm_start, u0)
        anchor: Optional[np.ndarray] = warm if warm is not None else u0
        batch = self._fresh(self._first_rows(u0, u_brake, warm), known, budget)
        while batch:
            h_next = evaluate(np.array(batch))
            budget -= len(batch)
            known.update((_key(u), h) for u, h in zip(batch, h_next))
            if anchor is not None:
                anchored.add(_key(anchor))
                cut = self._cut_at(anchor, known, evaluate.threshold)
                if cut is not None:
                    cuts.append(cut)
            if budget <= 0:
                break
            q = _project(u0, cuts[-MAX_CUTS:])
            fooled = q is None or float(np.linalg.norm(q - u0)) <= 1e-9
            if q is not None and not fooled and evaluate.safe_u is not None:
                if evaluate.safe_distance <= float(np.linalg.norm(q - u0)) + tolerance:
                    break  # The best certified change is within tolerance of the bound.
            if fooled and lines is not None and self._narrow(lines, tolerance):
                break  # No model to follow, and the lines are bisected to the tolerance.
            target = evaluate.safe_u if evaluate.safe_u is not None else u_brake
            if evaluate.safe_u is not None and lines is None:
                lines = self._lines(u0, evaluate.safe_u)
            if q is not None and not fooled:
                anchor = self._clip(q)[0]
                rows = self._model_rows(u0, q, anchor, cuts)
            else:
                # No model (or one that a refused region, e.g. the crossing check's, fools
                # into offering the nominal): a cut at the best point with a finite h.
                anchor = self._fallback_anchor(evaluate, known, anchored)
                rows = list(self._probes(anchor)) if anchor is not None else []
            if lines is not None:
                rows.extend(self._bisect(lines, u0, known, evaluate.threshold))
            elif q is None:
                # Nothing certified and no model: the segment towards braking and, as the
                # fallback, the paper's seeded Gaussian draws.
                rows.extend(self._untargeted_rows(u0, target, step_index))
                rows = rows[: cfg.batch_size + 2 * u0.size]
            batch = self._fresh(rows, known, budget)
        self._settle(evaluate, warm, tolerance)
        h_brake = known.get(_key(u_brake))
        if h_brake is None:
            h_brake = evaluate(u_brake[None])[0]
        return h_brake

    def _warm(self, warm_start: npt.ArrayLike | None, u0: np.ndarray) -> Optional[np.ndarray]:
        """Last tick's command, clipped; None without one (or when it was the nominal)."""
        warm = None
        if warm_start is not None:
            w = np.asarray(warm_start, dtype=np.float64).reshape(-1)
            if w.size == u0.size and np.all(np.isfinite(w)):
                warm = self._clip(w)[0]
            if warm is not None and _key(warm) == _key(u0):
                warm = None  # Last tick applied this nominal unfiltered: nothing to start from.
        return warm

    def _first_rows(
        self, u0: np.ndarray, u_brake: np.ndarray, warm: Optional[np.ndarray]
    ) -> List[np.ndarray]:
        """Batch 1: braking, the warm start and probes around it; without a warm start, probes
        around the nominal (whose h is known) and points on the segment to braking."""
        anchor = warm if warm is not None else u0
        # Twice the braking command too: with a velocity state it reverses the velocity
        # within the step, so the robot ends where it is (no move for the crossing check to
        # refuse); without one it is braking again (dropped as a duplicate).
        rows = [u_brake, 2.0 * u_brake] + ([warm] if warm is not None else [])
        rows.extend(self._probes(anchor))
        if warm is None:
            fractions = np.arange(1, 4) / 4.0
            rows.extend(u0[None, :] + fractions[:, None] * (u_brake - u0)[None, :])
        return rows

    def _fresh(
        self, rows: Sequence[np.ndarray], known: Dict[_Key, float], budget: int
    ) -> List[np.ndarray]:
        """The clipped, finite `rows` not evaluated yet, without repeats, at most `budget`."""
        out: List[np.ndarray] = []
        keys: Set[_Key] = set()
        for u in self._clip(np.array(rows)) if len(rows) else []:
            k = _key(u)
            if k not in known and k not in keys and np.all(np.isfinite(u)):
                keys.add(k)
                out.append(u)
        return out[:budget]

    def _cut_at(
        self, anchor: np.ndarray, known: Dict[_Key, float], threshold: float
    ) -> Optional[Tuple[np.ndarray, float]]:
        """The cut through `anchor` once its h and its probes' are known, else None."""
        probes = self._probes(anchor)
        h_probes = [known.get(_key(q)) for q in probes]
        h_anchor = known.get(_key(anchor))
        if h_anchor is None or None in h_probes:
            return None
        return self._cut(anchor, h_anchor, probes, np.array(h_probes), threshold)

    def _model_rows(
        self,
        u0: np.ndarray,
        q: np.ndarray,
        anchor: np.ndarray,
        cuts: Sequence[Tuple[np.ndarray, float]],
    ) -> List[np.ndarray]:
        """The model's least change `q` (clipped: `anchor`) and its probes (the next cut); the
        same keeping the nominal's yaw rate; short brackets beyond both along their
        directions."""
        rows = [anchor] + list(self._probes(anchor))
        q_t = _project(u0, cuts[-MAX_CUTS:], self.translation)
        if q_t is not None:
            rows.extend(u0 + (1.0 + tau) * (q_t - u0) for tau in BRACKET[:2])
        rows.extend(u0 + (1.0 + tau) * (q - u0) for tau in BRACKET[1:3])
        return rows

    @staticmethod
    def _fallback_anchor(
        evaluate: Evaluations, known: Dict[_Key, float], anchored: Set[_Key]
    ) -> Optional[np.ndarray]:
        """The nearest certified, else the least unsafe, candidate with a finite h that no cut
        was anchored at yet; None if neither is."""
        for p in (evaluate.safe_u, evaluate.best_u):
            if p is not None and np.isfinite(known.get(_key(p), np.inf)):
                if _key(p) not in anchored:
                    return p
        return None

    def _untargeted_rows(
        self, u0: np.ndarray, target: np.ndarray, step_index: int
    ) -> List[np.ndarray]:
        """Points on the segment from u0 to `target` and the paper's seeded Gaussian draws."""
        cfg = self.config
        rows = [u0 + lam * (target - u0) for lam in (0.125, 0.25, 0.5, 0.75)]
        rng = np.random.default_rng([cfg.seed, int(step_index)])
        rows.extend(rng.normal(0.0, cfg.candidate_std, size=(cfg.batch_size, u0.size)))
        return rows

    @staticmethod
    def _lines(u0: np.ndarray, target: np.ndarray) -> List[_Line]:
        """Directions from u0 to a certified `target`: the whole change, and the change of
        each axis alone (the rest at the nominal's), each with its bracket [0, 1] of the
        fraction of the way (0: u0, not certified; 1: certified)."""
        change = target - u0
        directions = [change] + [
            np.where(np.arange(u0.size) == i, change, 0.0)
            for i in range(u0.size)
            if abs(change[i]) > 1e-9
        ]
        return [[d, 0.0, 1.0] for d in directions]

    @staticmethod
    def _narrow(lines: Sequence[_Line], tolerance: float) -> bool:
        """Whether every line's bracket is within `tolerance` of a change."""
        return all((hi - lo) * float(np.linalg.norm(d)) <= tolerance for d, lo, hi in lines)

    @staticmethod
    def _bisect(
        lines: Sequence[_Line], u0: np.ndarray, known: Dict[_Key, float], threshold: float
    ) -> List[np.ndarray]:
        """Two points inside each line's bracket (a third and two thirds of the way), after
        narrowing each bracket to what has been evaluated on it: the nearest certified point
        along a line is found to 3^-k of its length in k batches, whatever the model says
        (refused regions, kinks)."""
        rows: List[np.ndarray] = []
        for line in lines:
            d, lo, hi = line
            for lam in np.linspace(lo, hi, 4)[1:-1]:
                h = known.get(_key(u0 + lam * d))
                if h is None:
                    continue
                if h <= threshold:
                    hi = min(hi, lam)
                else:
                    lo = max(lo, lam) if lam < hi else lo
            line[1], line[2] = lo, hi
            if hi - lo > 1e-3:
                rows.extend(u0 + lam * d for lam in np.linspace(lo, hi, 4)[1:-1])
        return rows

    @staticmethod
    def _settle(evaluate: Evaluations, warm: Optional[np.ndarray], tolerance: float) -> None:
        """Of the certified candidates within `tolerance` of the nearest, the nearest to the
        warm start (the class docstring)."""
        if evaluate.safe_u is None or warm is None:
            return
        commands = np.array(evaluate.commands)
        h = np.array(evaluate.h)
        distance = np.linalg.norm(commands - evaluate.u0[None, :], axis=1)
        band = (h <= evaluate.threshold) & (distance <= evaluate.safe_distance + tolerance)
        index = np.flatnonzero(band)
        k = index[np.argmin(np.linalg.norm(commands[index] - warm[None, :], axis=1))]
        evaluate.safe_u, evaluate.safe_h, evaluate.safe_distance = commands[k], h[k], distance[k]


SEARCH_CLASSES: Dict[str, Callable[["PlanarModel", SearchConfig], CommandSearch]] = {
    "boundary": BoundarySearch,
    "paper": PaperSearch,
}


class FaultLog:
    """Logs a braking step's fault when it first appears and then every `every`-th repeat
    with the count, so a fault that lasts (a sensor that never came, a node waiting for its
    inputs) is said once a few seconds, not every tick. Faults that differ only in their
    numbers (an age, a time) are one fault."""

    def __init__(self, every: int = 50) -> None:
        self.every = every
        self.key = ""
        self.repeats = 0

    def log(self, step_index: int, fault: str) -> None:
        """Logs `fault` of step `step_index` (braking) where it is news."""
        key = re.sub(r"[-+]?[0-9][0-9.e+-]*", "#", fault)
        if key != self.key:
            self.key, self.repeats = key, 0
            LOGGER.warning("step %d: %s; braking", step_index, fault)
            return
        self.repeats += 1
        if self.repeats % self.every == 0:
            LOGGER.warning(
                "step %d: %s; braking (%d steps in a row)", step_index, fault, self.repeats + 1
            )

    def clear(self) -> None:
        """A step without a fault: the next fault is news again."""
        self.key, self.repeats = "", 0


class _Step:
    """One `CandidateSearch.solve` call's accounting: its clock and time budget, the
    predictions it made and their share of the time, and the `FilterResult` it ends with."""

    def __init__(
        self,
        start: float,
        step_index: int,
        budget_ms: float,
        u0: np.ndarray,
        nominal_ok: bool,
        h_now: float,
        min_depth: float,
        faults: Optional[FaultLog] = None,
    ) -> None:
        self.faults = faults or FaultLog()
        self.start = start
        self.step_index = step_index
        self.budget_ms = budget_ms
        self.u0 = u0  # The clipped nominal (zeros when it is not finite).
        self.nominal_ok = nominal_ok
        self.h_now = h_now
        self.min_depth = min_depth
        self.evaluated = 0  # Predicted images (the nominal's and the reference's included).
        self.foresight_s = 0.0

    def foresee(self, predict_fn: Callable[..., np.ndarray], *args: Any) -> np.ndarray:
        """`predict_fn(*args)`, its wall-clock time added to the foresight share."""
        started = time.perf_counter()
        try:
            return predict_fn(*args)
        finally:
            self.foresight_s += time.perf_counter() - started

    def elapsed_ms(self) -> float:
        """Milliseconds since the step began."""
        return 1e3 * (time.perf_counter() - self.start)

    def overran(self) -> bool:
        """Whether the step is over its time budget."""
        return self.elapsed_ms() > self.budget_ms

    def finish(
        self, command: np.ndarray, h_next: float, infeasible: bool, fault: str = ""
    ) -> FilterResult:
        """The step's result applying `command` (a fault is logged)."""
        if fault:
            self.faults.log(self.step_index, fault)
        else:
            self.faults.clear()
        intervention = float(np.linalg.norm(command - self.u0))
        return FilterResult(
            command=np.asarray(command, dtype=np.float64),
            h=self.h_now,
            h_next=float(h_next),
            intervention=intervention,
            intervened=bool(intervention > 1e-9 or not self.nominal_ok),
            infeasible=infeasible,
            candidates=self.evaluated,
            compute_ms=self.elapsed_ms(),
            min_depth=self.min_depth,
            fault=fault,
            foresight_ms=1e3 * self.foresight_s,
        )

    def overrun_brake(self, u_brake: np.ndarray) -> FilterResult:
        """Braking, flagged as over the time budget."""
        return self.finish(
            u_brake,
            np.nan,
            True,
            f"step took {self.elapsed_ms():.0f} ms, over its budget of {self.budget_ms:g} ms",
        )


class CandidateSearch:
    """Nominal first, bounded batches, fallback: the search half of a CBF safety filter.

    Args:
        model: a `dynamics.PlanarModel` for f(x, u), saturation and braking.
        barrier: a `barrier.Barrier`.
        config: a `cbf.CbfConfig` (alpha, the search and its budget).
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
        self.strategy = SEARCH_CLASSES[getattr(config, "search", "boundary")](model, config)
        self.faults = FaultLog()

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
        """One batch of the paper's candidates (`PaperSearch.candidate_batch`)."""
        return PaperSearch(self.model, self.config).candidate_batch(rng, u0, u_brake, first)

    def brake(self, state: npt.ArrayLike) -> np.ndarray:
        """The braking command at `state`, finite whatever the state holds."""
        try:
            command = np.asarray(self.model.brake_command(state, self.dt), dtype=np.float64)
        except (ValueError, FloatingPointError):
            command = np.zeros(self.model.command_size)
        return command if np.all(np.isfinite(command)) else np.zeros(self.model.command_size)

    def threshold(
        self,
        depth: np.ndarray,
        state: np.ndarray,
        frame_state: np.ndarray | None = None,
        h_now: float | None = None,
        timed: Callable[..., np.ndarray] | None = None,
    ) -> Tuple[float, float, int]:
        """(alpha * h_ref, h now, predictions made) of the CBF condition at `state` with the
        current image `depth` (the robust reference when the predictor has a margin).
        `h_now`: h of `depth` at `state` when the caller has it; `timed(fn, *args)` calls
        the barrier's prediction (the caller's foresight timer)."""
        if h_now is None:
            h_now, _ = self.barrier.current(depth, state)
        h_ref, made = h_now, 0
        if self.config.robust_reference and self.prediction_margin() > 0.0:
            # The rate condition on the robust prediction (module docstring).
            here = frame_state if frame_state is not None else state
            made = 1
            predict = (
                self.barrier.predict if timed is None else partial(timed, self.barrier.predict)
            )
            h_here = float(
                np.asarray(predict(here, state[None], depth), dtype=np.float64).reshape(-1)[0]
            )
            if np.isfinite(h_here):
                h_ref = max(h_now, min(h_here, 0.0))
        return self.config.alpha * h_ref, h_now, made

    def solve(
        self,
        depth: np.ndarray,
        u0: npt.ArrayLike,
        state: npt.ArrayLike,
        step_index: int = 0,
        tracking_ok: bool = True,
        frame_state: npt.ArrayLike | None = None,
        warm_start: npt.ArrayLike | None = None,
    ) -> FilterResult:
        """Filters nominal command `u0` given the current depth image and state estimate.

        `step_index` seeds this step's candidate draw so runs are reproducible regardless of how
        often the filter is evaluated. `tracking_ok=False` (the estimator says its estimate is
        not to be trusted) brakes with the fault "tracking unhealthy". `frame_state`: the
        state estimate at the time the image shows (see `predict_barrier`; None: `state`).
        `warm_start`: the command the filter applied last tick (the boundary search starts
        from it; None: no previous decision).
        """
        start = time.perf_counter()
        cfg = self.config
        state, u0 = self._checked(state, u0)
        h_now, observed_min = self.barrier.current(depth, state)  # Raises on a malformed image.
        u_brake = self.brake(state)
        nominal_ok = bool(np.all(np.isfinite(u0)))
        # Saturation is the plant's business, not an intervention: compare against the command
        # the plant would actually execute. A broken nominal has no distance to anything, so
        # the intervention is reported against 0 (and the step counts as intervened).
        u0 = self.model.clip_command(u0)[0] if nominal_ok else np.zeros_like(u0)
        step = _Step(
            start, step_index, cfg.step_budget_ms, u0, nominal_ok, h_now, observed_min, self.faults
        )
        fault = self._input_fault(state, frame_state, nominal_ok, tracking_ok, h_now)
        if fault is not None:
            return step.finish(u_brake, fault[1], True, fault[0])
        frame = None
        if frame_state is not None:
            frame = np.asarray(frame_state, dtype=np.float64).reshape(-1)

        def predict(commands: np.ndarray) -> np.ndarray:
            step.evaluated += len(commands)
            h = np.asarray(
                step.foresee(self.predict_barrier, state, commands, depth, frame),
                dtype=np.float64,
            )
            if h.shape != (len(commands),):
                raise ValueError(f"barrier returned shape {h.shape} for {len(commands)} candidates")
            return np.where(np.isnan(h), np.inf, h)

        try:
            threshold, _, made = self.threshold(
                depth, state, frame, h_now=h_now, timed=step.foresee
            )
            step.evaluated += made
            h_nominal = predict(u0[None])[0]
            if step.overran():
                return step.overrun_brake(u_brake)
            if h_nominal <= threshold:
                return step.finish(u0, h_nominal, False)
            evaluate = Evaluations(predict, threshold, u0, step.overran, h_nominal)
            h_brake = self.strategy.search(evaluate, u0, u_brake, warm_start, step_index)
        except _Overrun:
            return step.overrun_brake(u_brake)
        except Exception as error:  # noqa: BLE001 -- any predictor fault brakes; the loop goes on.
            LOGGER.debug("step %d: prediction failed", step_index, exc_info=True)
            return step.finish(
                u_brake, np.nan, True, f"prediction failed ({type(error).__name__}: {error})"
            )
        if step.overran():
            return step.overrun_brake(u_brake)
        if evaluate.safe_u is not None:
            return step.finish(evaluate.safe_u, evaluate.safe_h, False)
        # Infeasible within budget: the least unsafe candidate seen, braking winning ties (and
        # whenever nothing had a finite prediction), never the bare nominal.
        best_h, best_u = evaluate.best_h, evaluate.best_u
        assert h_brake is not None  # Without a certified candidate every search predicts it.
        if h_brake <= best_h + TIE_TOLERANCE or not np.isfinite(best_h):
            return step.finish(u_brake, h_brake, True)
        assert best_u is not None  # A finite best_h came with its command.
        return step.finish(best_u, best_h, True)

    def _checked(self, state: npt.ArrayLike, u0: npt.ArrayLike) -> Tuple[np.ndarray, np.ndarray]:
        """The state estimate and the nominal as flat float arrays; ValueError on a wrong
        size (a wiring error)."""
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
        return state, u0

    @staticmethod
    def _input_fault(
        state: np.ndarray,
        frame_state: npt.ArrayLike | None,
        nominal_ok: bool,
        tracking_ok: bool,
        h_now: float,
    ) -> Optional[Tuple[str, float]]:
        """(fault, the h reported with it) when the step must brake before any prediction;
        None when it can search."""
        if not np.all(np.isfinite(state)):
            return "state estimate is not finite", np.nan
        if frame_state is not None:
            frame = np.asarray(frame_state, dtype=np.float64).reshape(-1)
            if frame.size != state.size or not np.all(np.isfinite(frame)):
                return "frame state estimate is not finite", np.nan
        if not nominal_ok:
            return "nominal command is not finite", np.nan
        if not tracking_ok:
            return "tracking unhealthy", np.nan
        if not np.isfinite(h_now):
            # Nothing can be certified from an unusable image.
            return "current image is unusable", np.inf
        return None
