"""Discrete-time control barrier functions on depth images (the paper's Algorithm 1).

Barriers (h <= 0 is safe):
  * single integrator / Dubins car: h(y) = d_c - min_ij depth(y);
  * double integrator: h(y, v) = d_c - min_ij depth(y) + beta * ||v||.
A command u is safe when the predicted next image satisfies h(y_t+1) <= alpha * h(y_t).

Depth pixels are read deliberately:
  * +inf (nothing within the sensor's range) counts as `depth_max`: free space at least that far;
  * 0 (nearer than the sensor's near range) counts as 0: an obstacle touching the lens;
  * NaN (no measurement) carries no information and is left out of the minimum, unless more than
    `max_invalid_fraction` of the image is NaN: then the image is unusable and its h is +inf, so
    nothing can be certified safe from it and the filter falls back to braking.

A candidate whose straight path from the current camera position to the next one passes through a
surface seen in the current image is never certified, whatever its predicted image says: from
behind a single-sided wall a renderer sees nothing (+inf), which would otherwise look safe.

The search is bounded: the nominal command first, then at most `max_batches` batches of
candidates. When no candidate is safe the filter returns the evaluated candidate with the lowest
predicted h (braking is always among them) and flags the step infeasible. It never returns the
unfiltered nominal command unless that command was certified safe.
"""

import time
from dataclasses import dataclass

import numpy as np

from nerfcbf_drake.camera import planar_poses_to_X_WC
from nerfcbf_drake.timing import CONTROL_PERIOD_S


@dataclass
class CbfConfig:
    """Parameters of the barrier and of the candidate search (paper defaults)."""

    d_c: float = 0.1  # meters; minimum safe clearance.
    alpha: float = 0.5  # in (0, 1); allowed rate of approach to the boundary.
    beta: float = 1.0  # seconds; velocity weight of the double-integrator barrier.
    batch_size: int = 10  # candidates rendered per batch.
    max_batches: int = 5  # search budget: at most this many batches per step.
    candidate_std: float = 1.0  # candidates ~ N(0, candidate_std^2 I), as in the paper.
    # Of the first batch, this many candidates lie on the segment from the nominal command to the
    # braking command (evenly spaced, braking last). They find the least intervention along the
    # most natural direction (slow down) so the search rarely needs a second batch.
    line_search_candidates: int = 5
    max_invalid_fraction: float = 0.5  # images with more NaN pixels than this are unusable.
    seed: int = 0

    def validate(self):
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha}")
        if self.beta < 0.0:
            raise ValueError(f"beta must be non-negative, got {self.beta}")
        if self.batch_size < 1 or self.max_batches < 1:
            raise ValueError(f"batch_size and max_batches must be >= 1, got {self.batch_size}, "
                             f"{self.max_batches}")
        if not 0 <= self.line_search_candidates <= self.batch_size:
            raise ValueError("line_search_candidates must lie in [0, batch_size], got "
                             f"{self.line_search_candidates}")
        if self.candidate_std <= 0.0:
            raise ValueError(f"candidate_std must be positive, got {self.candidate_std}")
        if not 0.0 <= self.max_invalid_fraction < 1.0:
            raise ValueError(f"max_invalid_fraction must lie in [0, 1), got "
                             f"{self.max_invalid_fraction}")
        return self


def min_depth(depth, depth_max, max_invalid_fraction=0.5):
    """Minimum depth of each image (N, h, w) -> (N,), with the pixel rules of this module.

    Returns NaN for an unusable image (too many NaN pixels).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim == 2:
        depth = depth[None]
    flat = depth.reshape(depth.shape[0], -1)
    invalid = np.isnan(flat)
    clean = np.where(invalid, np.inf, np.minimum(flat, depth_max))
    clean = np.where(clean < 0.0, 0.0, clean)  # Negative depth is not physical: treat as 0.
    result = clean.min(axis=1)
    result = np.minimum(result, depth_max)
    unusable = invalid.mean(axis=1) > max_invalid_fraction
    return np.where(unusable, np.nan, result)


def barrier(min_depths, speeds, d_c, beta):
    """h = d_c - min_depth + beta * speed; +inf where the image was unusable (NaN)."""
    h = d_c - np.asarray(min_depths, dtype=np.float64) + beta * np.asarray(speeds)
    return np.where(np.isnan(h), np.inf, h)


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


class VisualCbf:
    """The visual-foresight CBF safety filter, independent of Drake's systems framework.

    Args:
        model: a `dynamics.PlanarModel` for f(x, u).
        predictor: an `ObservationPredictor` (camera poses -> depth images).
        config: a `CbfConfig`.
        dt: the control period in seconds.
    """

    def __init__(self, model, predictor, config=None, dt=CONTROL_PERIOD_S):
        self.model = model
        self.predictor = predictor
        self.config = (config or CbfConfig()).validate()
        self.dt = dt
        self._depth_max = predictor.camera_config.depth_max
        self._beta = self.config.beta if model.name == "double" else 0.0

    def barrier_of_images(self, depth, states):
        """h for depth images (N, h, w) seen from states (N, S)."""
        mins = min_depth(depth, self._depth_max, self.config.max_invalid_fraction)
        return self.barrier_of_min_depths(mins, states), mins

    def barrier_of_min_depths(self, mins, states):
        """h from the images' minimum depths (N,) seen from states (N, S)."""
        speeds = np.linalg.norm(self.model.velocity_world(states), axis=-1)
        return barrier(mins, speeds, self.config.d_c, self._beta)

    def predict_barrier(self, state, commands, depth_now=None):
        """Predicted h after each command (N, C) from `state`.

        With `depth_now` (the current image), commands whose path crosses a surface seen in
        it get h = +inf.
        """
        next_states = self.model.step(state, commands, self.dt)
        X_WC = planar_poses_to_X_WC(self.model.planar_pose(next_states))
        # Only each image's minimum enters h: predictors may find it without whole images.
        mins = self.predictor.predict_min_depth(X_WC, self.config.max_invalid_fraction)
        h = self.barrier_of_min_depths(mins, next_states)
        if depth_now is not None:
            h = np.where(self.crosses_observed_surface(depth_now, state, next_states), np.inf, h)
        return h

    def crosses_observed_surface(self, depth_now, state, next_states, window=2):
        """True where the straight move state -> next state runs into the current image's surface.

        The move's direction is projected into the current image; the observed range there
        (the nearest of a (2*window+1)^2 pixel patch) must exceed the move's length. And the move
        may not advance along the optical axis as far as the nearest surface in view, which
        catches sideways moves whose direction leaves the image but still reach a wall that
        fills it. Moves away from everything in view cannot be checked from the image (the
        paper's blind-spot limitation).
        """
        cam = self.predictor.camera_config
        X_WC = planar_poses_to_X_WC(self.model.planar_pose(np.asarray(state)[None]))[0]
        delta_W = self.model.planar_pose(next_states)[:, :3] - X_WC[:3, 3]
        delta_C = delta_W @ X_WC[:3, :3]  # Rows are R_CW @ delta.
        length = np.linalg.norm(delta_C, axis=1)
        ahead = delta_C[:, 2] > 1e-9
        z = np.where(ahead, delta_C[:, 2], 1.0)
        x_n, y_n = delta_C[:, 0] / z, delta_C[:, 1] / z
        u = np.floor(cam.fx * x_n + cam.cx).astype(np.int64)
        v = np.floor(cam.fy * y_n + cam.cy).astype(np.int64)
        visible = ahead & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        depth_now = np.asarray(depth_now, dtype=np.float64)
        nearest = min_depth(depth_now, self._depth_max, self.config.max_invalid_fraction)[0]
        crosses = delta_C[:, 2] >= nearest
        for i in np.flatnonzero(visible & (length > 0)):
            patch = depth_now[max(v[i] - window, 0):v[i] + window + 1,
                              max(u[i] - window, 0):u[i] + window + 1]
            if np.all(np.isnan(patch)):
                crosses[i] = True  # No measurement where we are heading: do not assume free.
                continue
            observed_range = np.nanmin(patch) * np.sqrt(1.0 + x_n[i] ** 2 + y_n[i] ** 2)
            crosses[i] = length[i] >= observed_range
        return crosses

    def _candidate_batch(self, rng, u0, u_brake, first):
        cfg = self.config
        n_line = cfg.line_search_candidates if first else 0
        fractions = np.arange(1, n_line + 1) / max(n_line, 1)
        line = u0[None, :] + fractions[:, None] * (u_brake - u0)[None, :]
        gaussian = rng.normal(0.0, cfg.candidate_std, size=(cfg.batch_size - n_line, u0.size))
        return self.model.clip_command(np.vstack([line, gaussian]))

    def solve(self, depth, u0, state, step_index=0):
        """Filters nominal command `u0` given the current depth image and state estimate.

        `step_index` seeds this step's candidate draw so runs are reproducible regardless of how
        often the filter is evaluated.
        """
        start = time.perf_counter()
        cfg = self.config
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        u0 = np.asarray(u0, dtype=np.float64).reshape(-1)
        if u0.size != self.model.command_size:
            raise ValueError(f"nominal command must have {self.model.command_size} entries, "
                             f"got {u0.size}")
        u_brake = self.model.brake_command(state, self.dt)
        h_now_arr, mins = self.barrier_of_images(depth, state[None])
        h_now, observed_min = float(h_now_arr[0]), float(mins[0])

        def finish(command, h_next, candidates, infeasible):
            intervention = float(np.linalg.norm(command - u0))
            return FilterResult(
                command=np.asarray(command, dtype=np.float64), h=h_now, h_next=float(h_next),
                intervention=intervention, intervened=bool(intervention > 1e-9),
                infeasible=infeasible, candidates=candidates,
                compute_ms=1e3 * (time.perf_counter() - start), min_depth=observed_min)

        if not np.all(np.isfinite(u0)):
            # A broken nominal command is never passed through: brake and say so. A NaN
            # nominal has no distance to anything, so the intervention is reported against 0.
            u0 = np.zeros_like(u0)
            return finish(u_brake, np.nan, 0, True)
        if not np.isfinite(h_now):
            # Nothing can be certified from an unusable image: brake.
            return finish(u_brake, np.inf, 0, True)

        # Saturation is the plant's business, not an intervention: compare against the command
        # the plant would actually execute.
        u0 = self.model.clip_command(u0)[0]
        threshold = cfg.alpha * h_now
        h_nominal = self.predict_barrier(state, u0[None], depth)[0]
        if h_nominal <= threshold:
            return finish(u0, h_nominal, 1, False)

        rng = np.random.default_rng([cfg.seed, int(step_index)])
        evaluated = 1
        best_unsafe = (np.inf, u_brake)
        for batch_index in range(cfg.max_batches):
            candidates = self._candidate_batch(rng, u0, u_brake, first=batch_index == 0)
            h_next = self.predict_barrier(state, candidates, depth)
            evaluated += len(candidates)
            safe = h_next <= threshold
            if np.any(safe):
                distance = np.linalg.norm(candidates - u0[None, :], axis=1)
                distance[~safe] = np.inf
                k = int(np.argmin(distance))
                return finish(candidates[k], h_next[k], evaluated, False)
            k = int(np.argmin(h_next))
            if h_next[k] < best_unsafe[0]:
                best_unsafe = (h_next[k], candidates[k])
        if cfg.line_search_candidates == 0:
            # Braking was not among the candidates: weigh it too before falling back.
            h_brake = self.predict_barrier(state, u_brake[None], depth)[0]
            evaluated += 1
            if h_brake <= best_unsafe[0]:
                best_unsafe = (h_brake, u_brake)
        # Infeasible within budget: the least unsafe candidate seen, never the bare nominal.
        return finish(best_unsafe[1], best_unsafe[0], evaluated, True)
