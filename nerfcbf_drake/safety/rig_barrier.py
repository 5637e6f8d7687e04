"""The visual barrier over a camera rig: h from the nearest surface any rig camera sees.

`RigBarrier` is `barrier.VisualBarrier`'s barrier over the K cameras of a `rig.CameraRig`:

  * h(y) = d_c - min_k min_ij m_k(y)_ij (+ beta ||v|| with a velocity state), where m is the
    rig's `metric` of a pixel: *range* (distance along the pixel ray) for a multi-camera rig, so
    d_c is the clearance between the camera centre and the nearest surface seen, the same in
    every direction; z-depth for the paper's one camera (`front` uses `VisualBarrier` itself,
    unchanged, see `cbf.make_visual_cbf`).
  * the pixel rules of `barrier.min_depth` per camera image; if any camera's image is unusable
    (too many NaN pixels) the rig's h is +inf: the direction that camera watches is unobserved,
    so nothing is certified.
  * foresight: one batched predictor call for all candidates x cameras
    (`ObservationPredictor.predict_group_min` on N * K poses: per candidate the minimum over
    its K cameras, no more than the observation cap). The NeRF predictor searches a
    candidate's cameras together, with one best-so-far that starts from the cap; candidates
    the crossing check refuses are not predicted at all (their h is +inf either way). The
    values are those of N * K separate minima, capped.
  * the observation cap runs over the rig: the surface points seen now by any camera (the
    `OBSERVED_POINTS` nearest) bound each candidate camera that sees them
    (+ `barrier.OBSERVATION_SLACK`).
  * the crossing check runs over the rig: a move is refused when, in some current camera, it
    advances to within max(d_c, body radius) of the nearest surface along that camera's axis,
    or its direction lands in a camera's image where the observed range is not longer than the
    move plus that margin; and a move whose direction no current camera observes is never
    certified.

The current image is a (K, h, w) stack of the rig's z-depth images, in the rig's camera order.
"""

from typing import TYPE_CHECKING, Any, Optional

import numpy as np
import numpy.typing as npt
from scipy.ndimage import maximum_filter, minimum_filter

from nerfcbf_drake.options import required
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.safety.barrier import (
    OBSERVATION_SLACK,
    Barrier,
    barrier,
    min_depth,
    observed_tile_points_C,
)
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.safety.search import CandidateSearch
from nerfcbf_drake.sensing.rig import CameraRig, range_factors
from nerfcbf_drake.timing import CONTROL_PERIOD_S

if TYPE_CHECKING:  # Annotations only: the predictors load scenes and renderers.
    from nerfcbf_drake.safety.predictors import ObservationPredictor

# The observation cap projects at most this many of the current images' points (the nearest)
# into the candidates' cameras: its cost is candidates x cameras x points.
OBSERVED_POINTS = 256


def check_rig_images(depth: npt.ArrayLike, rig: CameraRig) -> np.ndarray:
    """`depth` as a float64 (K, h, w) stack of the rig's images, or ValueError saying why."""
    array = np.asarray(depth)
    k, (h, w) = len(rig), rig.camera.shape
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(
            f"rig depth images have dtype {array.dtype}; expected float z-depth in meters"
        )
    if array.shape != (k, h, w):
        raise ValueError(
            f"rig depth images have shape {array.shape}; rig '{rig.name}' expects "
            f"{(k, h, w)} (one {w}x{h} image per camera)"
        )
    return array.astype(np.float64, copy=False)


class RigBarrier(Barrier):
    """The visual barrier over the cameras of a rig (see the module docstring).

    Args:
        model: a `dynamics.PlanarModel`.
        predictor: an `ObservationPredictor` whose camera has the rig's image size.
        config: a `cbf.CbfConfig` (d_c, beta, max_invalid_fraction).
        rig: a `rig.CameraRig`.
        body_radius: radius (m) of the body around the cameras, for the crossing check.
    """

    def __init__(
        self,
        model: PlanarModel,
        predictor: "ObservationPredictor",
        config: CbfConfig,
        rig: CameraRig,
        body_radius: float = BODY_RADIUS,
    ) -> None:
        self.model = model
        self.predictor = predictor
        self.rig = rig.validate()
        self.camera = rig.camera
        if tuple(predictor.camera_config.shape) != tuple(self.camera.shape):
            raise ValueError(
                f"predictor renders {predictor.camera_config.shape} images but rig "
                f"'{rig.name}' has {self.camera.shape}"
            )
        self.d_c = required(config.d_c, "cbf.d_c")
        self.beta = required(config.beta, "cbf.beta") if model.has_velocity_state else 0.0
        self.max_invalid_fraction = config.max_invalid_fraction
        self.margin = max(self.d_c, float(body_radius))
        self._depth_max = rig.depth_max
        self.use_range = rig.metric == "range"
        self._factors = range_factors(self.camera) if self.use_range else np.ones(self.camera.shape)
        self.X_BC = rig.X_BC_matrices()
        self.last_min_camera = -1  # the camera holding the current image's minimum (-1: none).
        # The search predicts several batches from one image and state per step: what depends
        # on them alone is computed once (`_image_terms`).
        self._terms_key: Optional[tuple[np.ndarray, np.ndarray, int]] = None
        self._terms: dict[str, Any] = {}

    # -- the pixel metric ------------------------------------------------------------------
    def camera_minima(self, depth: np.ndarray) -> np.ndarray:
        """(K,) minimum of each camera image's metric, with `barrier.min_depth`'s rules."""
        return min_depth(
            np.asarray(depth) * self._factors, self._depth_max, self.max_invalid_fraction
        )

    def _h(self, mins: npt.ArrayLike, states: np.ndarray) -> np.ndarray:
        mins = np.asarray(mins, dtype=np.float64)
        mins = np.where(mins < 0.0, 0.0, np.minimum(mins, self._depth_max))
        speeds = np.linalg.norm(self.model.velocity_world(states), axis=-1)
        return barrier(mins, speeds, self.d_c, self.beta)

    def current(self, depth: np.ndarray, state: npt.ArrayLike) -> tuple[float, float]:
        depth = check_rig_images(depth, self.rig)
        per_camera = self.camera_minima(depth)
        if np.any(np.isnan(per_camera)):
            self.last_min_camera = -1
            return float("inf"), float("nan")
        k = int(np.argmin(per_camera))
        self.last_min_camera = k
        h = self._h(per_camera[k : k + 1], np.asarray(state, dtype=np.float64)[None])
        return float(h[0]), float(per_camera[k])

    def candidate_X_WC(self, states: np.ndarray) -> np.ndarray:
        """(N, K, 4, 4) camera poses of the rig at states (N, S)."""
        return self.rig.X_WC(self.model.planar_pose(states))

    def predict_minima(self, next_states: np.ndarray) -> np.ndarray:
        """(N, K) predicted minimum metric of each camera at each candidate: one batched
        predictor call for all N * K poses."""
        X = self.candidate_X_WC(next_states)
        n, k = X.shape[:2]
        flat = X.reshape(n * k, 4, 4)
        if self.use_range:
            mins = self.predictor.predict_min_range(flat, self.max_invalid_fraction)
        else:
            mins = self.predictor.predict_min_depth(flat, self.max_invalid_fraction)
        mins = np.asarray(mins, dtype=np.float64)
        if mins.shape != (n * k,):
            raise ValueError(f"predictor returned minima of shape {mins.shape} for {n * k} poses")
        return mins.reshape(n, k)

    def predict_rig_minima(
        self, next_states: np.ndarray, upper: Optional[np.ndarray] = None
    ) -> np.ndarray:
        """(N,) predicted minimum metric over the rig's cameras at each candidate, and no more
        than `upper` ((N,), optional): one batched predictor call
        (`ObservationPredictor.predict_group_min`), in which a candidate's cameras share
        their best-so-far, starting from `upper`. NaN where a camera's image is unusable.
        Equal to `predict_minima(next_states).min(axis=1)`, then min with `upper`."""
        return self._rig_minima_at(self.candidate_X_WC(next_states), upper)

    def _rig_minima_at(self, X: np.ndarray, upper: Optional[np.ndarray]) -> np.ndarray:
        n, k = X.shape[:2]
        mins = self.predictor.predict_group_min(
            X.reshape(n * k, 4, 4), k, self.use_range, upper, self.max_invalid_fraction
        )
        mins = np.asarray(mins, dtype=np.float64)
        if mins.shape != (n,):
            raise ValueError(
                f"predictor returned minima of shape {mins.shape} for {n} candidates of {k} cameras"
            )
        return mins

    def predict(
        self, state: npt.ArrayLike, next_states: np.ndarray, depth_now: Optional[np.ndarray] = None
    ) -> np.ndarray:
        next_states = np.atleast_2d(np.asarray(next_states, dtype=np.float64))
        if depth_now is None:
            return self._h(self.predict_rig_minima(next_states), next_states)
        depth_now = check_rig_images(depth_now, self.rig)
        # The crossing check first: a refused candidate's h is +inf whatever its prediction,
        # so it is not rendered. The cap, min over cameras of (nearest observed point +
        # slack), bounds each candidate's minimum: the search starts from it.
        crosses = self.crosses_observed_surface(depth_now, state, next_states)
        upper = (self.observed_bound(depth_now, state, next_states) + OBSERVATION_SLACK).min(axis=1)
        mins = np.zeros(len(next_states))  # Refused candidates: any value, +inf below.
        keep = np.flatnonzero(~crosses)
        if len(keep):
            X = self.candidate_X_WC(next_states)  # All rows, then the kept ones.
            mins[keep] = self._rig_minima_at(X[keep], upper[keep])
        h = self._h(mins, next_states)  # Any NaN camera: NaN -> h = +inf.
        return np.where(crosses, np.inf, h)

    # -- what the current images give, once per image and state ------------------------------
    def _image_terms(
        self, depth_now: np.ndarray, state: npt.ArrayLike, window: int
    ) -> dict[str, Any]:
        """The cap's points and the crossing check's per-camera images for `depth_now` at
        `state`, computed once for an image and state (the search predicts several batches
        per step from the same ones) and reused while both are equal."""
        depth_now = np.asarray(depth_now, dtype=np.float64)
        state = np.asarray(state, dtype=np.float64)
        key = self._terms_key
        if (
            key is not None
            and key[2] == window
            and key[0].shape == depth_now.shape
            and key[1].shape == state.shape
            and np.array_equal(key[1], state)
            and np.array_equal(key[0], depth_now, equal_nan=True)
        ):
            return self._terms
        X_WC = self.candidate_X_WC(state[None])[0]
        size = 2 * window + 1
        nearest, patch_min, measured = [], [], []
        for image in depth_now:
            value = min_depth(image, self._depth_max, self.max_invalid_fraction)[0]
            # An unusable image shows nothing to advance towards safely.
            nearest.append(0.0 if np.isnan(value) else value)
            # The nearest observed depth of each pixel's (2 window + 1)^2 patch (clipped at the
            # image edge; NaN left out), and whether the patch holds any measurement at all.
            finite = np.where(np.isnan(image), np.inf, image)
            patch_min.append(minimum_filter(finite, size=size, mode="constant", cval=np.inf))
            measured.append(
                maximum_filter(~np.isnan(image), size=size, mode="constant", cval=False)
            )
        points_W = self._points_W(depth_now, X_WC)
        if len(points_W) > OBSERVED_POINTS:
            # The nearest points only: fewer points can only loosen the cap (it stays an upper
            # bound), and with the rig all around, the nearest seen now stay in some view.
            centre = self.model.planar_pose(state[None])[0, :3]
            distance = np.linalg.norm(points_W - centre, axis=1)
            points_W = points_W[np.argpartition(distance, OBSERVED_POINTS)[:OBSERVED_POINTS]]
        self._terms = {
            "X_WC": X_WC,
            "nearest": nearest,
            "patch_min": patch_min,
            "measured": measured,
            "points_W": points_W,
        }
        self._terms_key = (depth_now.copy(), state.copy(), window)
        return self._terms

    # -- the observation cap over the rig --------------------------------------------------
    def _points_W(self, depth_now: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
        cam = self.camera
        out = []
        for k, depth in enumerate(np.asarray(depth_now, dtype=np.float64)):
            points_C = observed_tile_points_C(depth, cam, self._depth_max)
            out.append(points_C @ X_WC[k, :3, :3].T + X_WC[k, :3, 3])
        return np.concatenate(out) if out else np.zeros((0, 3))

    def observed_points_W(self, depth_now: np.ndarray, state: npt.ArrayLike) -> np.ndarray:
        """(P, 3) world points of the current images: each camera's nearest pixel per
        `OBSERVATION_TILE`-square tile (`barrier.observed_tile_points_C`)."""
        X_WC = self.candidate_X_WC(np.asarray(state, dtype=np.float64)[None])[0]
        return self._points_W(depth_now, X_WC)

    def observed_bound(
        self, depth_now: np.ndarray, state: npt.ArrayLike, next_states: np.ndarray
    ) -> np.ndarray:
        """(N, K) metric of the nearest currently observed point inside each candidate camera's
        view (+inf where none): what is seen now does not vanish after the move."""
        points_W = self._image_terms(depth_now, state, 2)["points_W"]
        n, k = len(next_states), len(self.rig)
        if len(points_W) == 0:
            return np.full((n, k), np.inf)
        cam = self.camera
        # Points in each candidate's body frame (one planar rotation), then in every camera
        # frame with one matrix product: (N * P, 3) @ (3, 3K).
        poses = self.model.planar_pose(next_states)
        c, s_ = np.cos(poses[:, 3]), np.sin(poses[:, 3])
        rel = points_W[None, :, :] - poses[:, None, :3]  # (N, P, 3)
        p_B = np.stack(
            [
                c[:, None] * rel[..., 0] + s_[:, None] * rel[..., 1],
                -s_[:, None] * rel[..., 0] + c[:, None] * rel[..., 1],
                rel[..., 2],
            ],
            axis=-1,
        ).reshape(-1, 3)
        R = self.X_BC[:, :3, :3]  # (K, 3, 3) R_BC
        offsets = np.einsum("kji,kj->ki", R, self.X_BC[:, :3, 3])  # R_CB p_BC per camera.
        p = (p_B @ R.transpose(1, 0, 2).reshape(3, 3 * k)).reshape(-1, k, 3) - offsets[None]
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * p[..., 0] / z + cam.cx
            v = cam.fy * p[..., 1] / z + cam.cy
        in_view = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        metric = np.sqrt(np.einsum("mki,mki->mk", p, p)) if self.use_range else z
        return np.where(in_view, metric, np.inf).reshape(n, -1, k).min(axis=1)

    # -- the crossing check over the rig ---------------------------------------------------
    def crosses_observed_surface(
        self, depth_now: np.ndarray, state: npt.ArrayLike, next_states: np.ndarray, window: int = 2
    ) -> np.ndarray:
        """True where the straight move state -> next state may bring the body onto a surface
        seen now by some rig camera, or heads where no current camera observes (see the
        module docstring; per camera the tests of `VisualBarrier.crosses_observed_surface`)."""
        cam = self.camera
        terms = self._image_terms(depth_now, state, window)
        X_WC = terms["X_WC"]
        delta_W = self.model.planar_pose(next_states)[:, :3] - X_WC[0, :3, 3]
        length = np.linalg.norm(delta_W, axis=1)
        moving = length > 1e-6
        crosses = np.zeros(len(delta_W), dtype=bool)
        observed = np.zeros(len(delta_W), dtype=bool)
        for k in range(len(self.rig)):
            delta_C = (delta_W - (X_WC[k, :3, 3] - X_WC[0, :3, 3])) @ X_WC[k, :3, :3]
            ahead = delta_C[:, 2] > 1e-9
            crosses |= ahead & (delta_C[:, 2] + self.margin >= terms["nearest"][k])
            z = np.where(ahead, delta_C[:, 2], 1.0)
            x_n, y_n = delta_C[:, 0] / z, delta_C[:, 1] / z
            u = np.floor(cam.fx * x_n + cam.cx).astype(np.int64)
            v = np.floor(cam.fy * y_n + cam.cy).astype(np.int64)
            visible = ahead & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
            observed |= visible
            patch_min, measured = terms["patch_min"][k], terms["measured"][k]
            i = np.flatnonzero(visible & ~crosses)
            vi, ui = v[i], u[i]
            observed_range = patch_min[vi, ui] * np.sqrt(1.0 + x_n[i] ** 2 + y_n[i] ** 2)
            # No measurement where we are heading: do not assume free.
            crosses[i] = ~measured[vi, ui] | (length[i] + self.margin >= observed_range)
        return crosses | (moving & ~observed)


class RigVisualCbf(CandidateSearch):
    """The visual-foresight CBF over a camera rig: `search.CandidateSearch` over `RigBarrier`.

    Args:
        model: a `dynamics.PlanarModel`.
        predictor: an `ObservationPredictor` with the rig cameras' optics.
        rig: a `rig.CameraRig`.
        config: a `cbf.CbfConfig`.
        dt: the control period in seconds.
    """

    def __init__(
        self,
        model: PlanarModel,
        predictor: "ObservationPredictor",
        rig: CameraRig,
        config: Optional[CbfConfig] = None,
        dt: float = CONTROL_PERIOD_S,
    ) -> None:
        config = (config or CbfConfig()).validate_for_camera(predictor.camera_config)
        super().__init__(model, RigBarrier(model, predictor, config, rig), config, dt)
        self.predictor = predictor
        self.rig = rig
