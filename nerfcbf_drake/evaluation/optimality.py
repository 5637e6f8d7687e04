"""How far the filter's command is from the least certified change: a dense-grid reference.

At one step (state, current image, nominal u0) the filter applies a command u. The least
change it could have made is min ||u' - u0|| over the commands its own barrier certifies
(`CandidateSearch.predict_barrier` against the step's threshold `CandidateSearch.threshold`).
`least_certified_change` searches that on a grid: a coarse lattice of `grid`^d points over the
ball of radius rho around u0 (rho = ||u - u0||: nothing farther can be nearer), nearest first,
then `zooms` finer lattices of the same size around the best certified point, each spanning
one cell of the previous. The grid's best certified point is a certified command, so its
distance is an upper bound on the true least change: the measured gap
(||u - u0|| - ||u* - u0||) / ||u0|| is a lower bound on the true one, short of it by at most
about one final cell (2 rho / (grid - 1)^(zooms + 1) per axis) where the certified set near
the optimum is not thinner than the coarse cell (2 rho / (grid - 1)). The zooms start from the
grid's best certified point, or from the filter's own command when that is nearer (a thin
certified set, e.g. a double integrator's small disc of accelerations, can fall between the
coarse points): then the grid measures the local improvement the filter left.

`optimality_gaps` replays a ground-truth run's log at a sample of its intervened steps: the
filter read the true state, so the image it saw is the scene rendered there (the
ground-truth predictor renders it again) and the step is reproduced exactly.
"""

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Dict, List, Optional, Sequence, Set, Tuple

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from nerfcbf_drake.safety.predictors import ObservationPredictor
    from nerfcbf_drake.safety.search import CandidateSearch

# The default lattice: 9 points per axis (729 in 3-D, about half of them inside the ball),
# zoomed three times: a final cell of 2 rho / 8^4 per axis.
GRID_POINTS = 9
GRID_ZOOMS = 3
GRID_BATCH = 128


@dataclass
class GridOptimum:
    """The grid's nearest certified command at one step."""

    command: Optional[np.ndarray]  # None: nothing on the grid was certified.
    distance: float  # ||command - u0|| (inf when None).
    predictions: int  # barrier predictions the grid cost.


def _lattice(centre: np.ndarray, half_width: float, n: int) -> np.ndarray:
    axis = np.linspace(-half_width, half_width, n)
    mesh = np.meshgrid(*([axis] * centre.size), indexing="ij")
    return centre[None, :] + np.stack([m.reshape(-1) for m in mesh], axis=1)


def least_certified_change(
    search: "CandidateSearch",
    depth: np.ndarray,
    u0: npt.ArrayLike,
    state: npt.ArrayLike,
    radius: float,
    frame_state: Optional[np.ndarray] = None,
    incumbent: Optional[npt.ArrayLike] = None,
    grid: int = GRID_POINTS,
    zooms: int = GRID_ZOOMS,
    batch: int = GRID_BATCH,
) -> GridOptimum:
    """The grid's certified command nearest `u0` within `radius` (module docstring).

    `search`: the filter's `CandidateSearch` (its barrier, model and alpha). `incumbent`: a
    command known to be certified (the filter's own), which the zooms start around when the
    coarse lattice finds nothing nearer (a thin certified set can fall between its points)."""
    if grid < 2:
        raise ValueError(f"grid must have at least 2 points per axis, got {grid}")
    u0 = search.model.clip_command(np.asarray(u0, dtype=np.float64))[0]
    state = np.asarray(state, dtype=np.float64)
    threshold, _, predictions = search.threshold(depth, state, frame_state)
    best: Optional[np.ndarray] = None
    best_d = math.inf
    seen: Set[Tuple[float, ...]] = set()

    def evaluate(points: np.ndarray, limit: float) -> None:
        nonlocal best, best_d, predictions
        points = search.model.clip_command(points)
        distance = np.linalg.norm(points - u0[None, :], axis=1)
        keep = []
        for i in np.argsort(distance, kind="stable"):
            key = tuple(np.round(points[i], 12))
            if distance[i] <= limit and key not in seen:
                seen.add(key)
                keep.append(i)
        for start in range(0, len(keep), batch):
            rows = np.array(keep[start : start + batch])
            if distance[rows[0]] >= best_d:
                return  # Nearest first: nothing left can be nearer.
            h = np.asarray(
                search.predict_barrier(state, points[rows], depth, frame_state), np.float64
            )
            predictions += len(rows)
            safe = np.flatnonzero(np.nan_to_num(h, nan=np.inf) <= threshold)
            if len(safe):
                k = rows[safe[np.argmin(distance[rows[safe]])]]
                if distance[k] < best_d:
                    best, best_d = points[k].copy(), float(distance[k])

    half = float(radius) * (1.0 + 1e-9)
    evaluate(_lattice(u0, half, grid), half)
    if incumbent is not None:
        incumbent = search.model.clip_command(np.asarray(incumbent, dtype=np.float64))[0]
        d_inc = float(np.linalg.norm(incumbent - u0))
        if d_inc < best_d:
            best, best_d = incumbent, d_inc
    for _ in range(zooms):
        if best is None:
            break
        half = 2.0 * half / (grid - 1)  # One cell of the previous lattice either side.
        evaluate(_lattice(best, half, grid), best_d)
    return GridOptimum(best, best_d, predictions)


def _sample(indices: np.ndarray, n: int) -> np.ndarray:
    """At most n of `indices`, evenly spread (all of them when there are fewer)."""
    if n <= 0 or len(indices) <= n:
        return indices if n > 0 else indices[:0]
    return indices[np.round(np.linspace(0, len(indices) - 1, n)).astype(int)]


def optimality_gaps(
    search: "CandidateSearch",
    predictor: "ObservationPredictor",
    table: Dict[str, np.ndarray],
    steps: int,
    grid: int = GRID_POINTS,
) -> List[Dict[str, float]]:
    """The gap at up to `steps` intervened, non-fault steps of a ground-truth run's log
    (`StepLogger.table()`), evenly spread; one dict per step (t, chosen and grid distance,
    gap, whether the replayed command was certified).

    `search`: the run's `CandidateSearch`; `predictor`: its `GroundTruthPredictor` (renders
    the current images at the logged states: the rig's cameras for a rig barrier)."""
    model = search.model
    names_u0 = [f"nominal_{n}" for n in model.command_names]
    names_u = [f"command_{n}" for n in model.command_names]
    intervened = np.asarray(table["intervened"], float) > 0.5
    fault = np.asarray(table.get("fault", np.zeros(len(intervened))), float) > 0.5
    rows = _sample(np.flatnonzero(intervened & ~fault), steps)
    out = []
    for i in rows:
        state = np.array([table[n][i] for n in model.state_names], dtype=np.float64)
        u0 = model.clip_command(np.array([table[n][i] for n in names_u0]))[0]
        u = np.array([table[n][i] for n in names_u], dtype=np.float64)
        depth = current_images(search, predictor, state)
        threshold, _, _ = search.threshold(depth, state)
        h_u = float(search.predict_barrier(state, u[None], depth)[0])
        chosen = float(np.linalg.norm(u - u0))
        certified = bool(h_u <= threshold)
        optimum = least_certified_change(
            search,
            depth,
            u0,
            state,
            max(chosen, 1e-6),
            incumbent=u if certified else None,
            grid=grid,
        )
        scale = float(np.linalg.norm(u0))
        out.append(
            {
                "t": float(table["t"][i]),
                "chosen": chosen,
                "grid": optimum.distance,
                "gap": (chosen - optimum.distance) / scale if scale > 1e-9 else math.nan,
                "certified": certified,
                "predictions": optimum.predictions,
            }
        )
    return out


def current_images(
    search: "CandidateSearch", predictor: "ObservationPredictor", state: np.ndarray
) -> np.ndarray:
    """The depth image(s) the filter saw at `state`: its predictor rendered there (one image
    for the paper's camera, the (K, h, w) stack of a rig barrier's cameras)."""
    barrier = search.barrier
    if hasattr(barrier, "candidate_X_WC"):
        return np.asarray(predictor.predict_depth(barrier.candidate_X_WC(state[None])[0]))
    from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC

    return np.asarray(predictor.predict_depth(planar_poses_to_X_WC(state[None, :4])))[0]


def gap_summary(gaps: Sequence[Dict[str, float]]) -> Dict[str, object]:
    """metrics.json's optimality-gap entries from `optimality_gaps`' rows."""
    values = np.array([g["gap"] for g in gaps if np.isfinite(g["gap"])])
    return {
        "gap_steps": len(values),
        "gap_p50": float(np.percentile(values, 50)) if len(values) else math.nan,
        "gap_p95": float(np.percentile(values, 95)) if len(values) else math.nan,
        "gap_max": float(values.max()) if len(values) else math.nan,
        "gap_uncertified_steps": int(sum(not g["certified"] for g in gaps)),
        "gap_values": [round(float(v), 5) for v in values],
    }
