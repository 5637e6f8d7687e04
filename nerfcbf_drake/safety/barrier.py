"""Barriers on depth images: h from the current observation, predicted h for candidate states.

A barrier is one half of a discrete-time CBF (h <= 0 is safe); `search.CandidateSearch` is the
other half, and searches commands for any barrier with this interface:

  * `current(depth, state) -> (h, min_depth)`: h now, from the current depth image and state
    estimate (and the image's minimum depth, a diagnostic);
  * `predict(state, next_states, depth_now) -> h (N,)`: predicted h at candidate next states.

`VisualBarrier` is the paper's barrier (the density barrier of the ablation lives in
`baselines.density_cbf`):
  * single integrator / Dubins car: h(y) = d_c - min_ij depth(y);
  * double integrator (a model with a velocity state): h(y, v) = d_c - min_ij depth(y) + beta ||v||.

Depth pixels are read deliberately (`min_depth`):
  * +inf (nothing within the sensor's range) counts as `depth_max`: free space at least that far;
  * 0 (nearer than the sensor's near range) counts as 0: an obstacle touching the lens;
  * NaN (no measurement) carries no information and is left out of the minimum, unless more than
    `max_invalid_fraction` of the image is NaN: then the image is unusable and its h is +inf, so
    nothing can be certified safe from it.

A candidate whose straight move from the current camera position to the next one would bring
the body onto a surface seen in the current image -- to within max(d_c, body radius) of the
nearest one, in z-depth -- is never certified, whatever its predicted image says: from behind a
single-sided wall, or from a camera whose near clip swallows the wall, a renderer sees nothing
(+inf), which would otherwise look safe.

A prediction may not be more optimistic than the current observation: the surfaces seen now are
still there after the move, so each candidate's predicted minimum depth is capped by the
nearest of them that lies in the candidate's view (`observed_min_depth_bound`), plus
`OBSERVATION_SLACK` for pixel sampling. A correct predictor never reaches the cap; a blind
(+inf) one, a map hole or a near-clip render falls back to the observed geometry instead of
certifying a move towards it (with inertia, one-step crossing checks alone come too late).

Inputs are checked, not trusted: the current image must be one float (h, w) image of the
predictor's camera (`check_depth_image`), and the predictor must return one minimum per pose
(else ValueError, which the search turns into a flagged brake).
"""

from typing import Optional, Protocol

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.options import required
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.sensing.camera import PinholeCameraConfig, planar_poses_to_X_WC

# Meters a predicted minimum depth may exceed the reprojected current observation (pixel
# sampling: a reprojected point falls between the pixel centres of the candidate's image).
OBSERVATION_SLACK = 0.02
# Side (pixels) of the tiles whose nearest pixel stands for the tile in that bound.
OBSERVATION_TILE = 4


class MinDepthPredictor(Protocol):
    """What `VisualBarrier` asks of its foresight (`predictors.ObservationPredictor` has it)."""

    camera_config: PinholeCameraConfig

    def predict_min_depth(self, X_WC: np.ndarray, max_invalid_fraction: float = 0.5) -> np.ndarray:
        """(N,) minimum depth of the image at each camera pose X_WC (N, 4, 4)."""
        ...


class BarrierConfig(Protocol):
    """The barrier's parameters (a `cbf.CbfConfig` has them)."""

    d_c: Optional[float]  # Numbers by the time a barrier reads them (`options.required`).
    beta: Optional[float]
    max_invalid_fraction: float


def check_depth_image(depth: npt.ArrayLike, camera_config: PinholeCameraConfig) -> np.ndarray:
    """Returns `depth` as a float64 (h, w) array, or raises ValueError saying what is wrong.

    The barrier compares the current image with predictions of `camera_config`'s camera: an
    image of another size (the paper's code mixed a 1200x680 current image with 120x68
    predictions), with a channel axis, or in integer units (uint16 millimetres) would be read
    wrongly, not just imprecisely.
    """
    array = np.asarray(depth)
    h, w = camera_config.shape
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(
            f"depth image has dtype {array.dtype}; expected float z-depth in meters "
            "(convert integer millimetres with depth / 1000.0)"
        )
    if array.ndim != 2:
        raise ValueError(
            f"depth image has shape {array.shape}; expected one ({h}, {w}) image "
            "(no batch or channel axis)"
        )
    if array.shape != (h, w):
        raise ValueError(
            f"depth image is {array.shape[1]}x{array.shape[0]} but the predictor renders {w}x{h}"
        )
    return array.astype(np.float64, copy=False)


def observed_tile_points_C(
    depth: npt.ArrayLike, camera: PinholeCameraConfig, depth_max: float
) -> np.ndarray:
    """(P, 3) surface points of one depth image in its camera frame: the nearest pixel of each
    `OBSERVATION_TILE`-square tile (the ones that bound a minimum depth).

    Pixels with nothing in range (+inf, or beyond `depth_max`) or no measurement (NaN) give no
    point; a pixel nearer than depth_min (0) stands for a point at depth_min.
    """
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth < depth_max)
    depth = np.where(valid, np.maximum(depth, camera.depth_min), np.inf)
    t = OBSERVATION_TILE
    th, tw = -(-camera.height // t), -(-camera.width // t)
    padded = np.full((th * t, tw * t), np.inf)
    padded[: camera.height, : camera.width] = depth
    tiles = padded.reshape(th, t, tw, t).transpose(0, 2, 1, 3).reshape(th * tw, t * t)
    k = np.argmin(tiles, axis=1)
    d = tiles[np.arange(len(k)), k]
    keep = np.isfinite(d)
    tile_index, k, d = np.flatnonzero(keep), k[keep], d[keep]
    v = (tile_index // tw) * t + k // t
    u = (tile_index % tw) * t + k % t
    rays = np.stack(
        [(u + 0.5 - camera.cx) / camera.fx, (v + 0.5 - camera.cy) / camera.fy, np.ones_like(d)],
        axis=1,
    )
    return rays * d[:, None]


def min_depth(
    depth: npt.ArrayLike, depth_max: float, max_invalid_fraction: float = 0.5
) -> np.ndarray:
    """Minimum depth of each image (N, h, w) -> (N,), with the pixel rules of this module.

    Returns NaN for an unusable image (too many NaN pixels).
    """
    depth = np.asarray(depth)
    if not np.issubdtype(depth.dtype, np.floating):
        depth = depth.astype(np.float64)
    if depth.ndim == 2:
        depth = depth[None]
    flat = depth.reshape(depth.shape[0], -1)
    # Two passes in the images' own dtype (the filter calls this on every candidate image):
    # NaN counts, and the minimum ignoring NaN (all NaN: nothing in range, depth_max).
    invalid = np.count_nonzero(np.isnan(flat), axis=1)
    result = np.fmin.reduce(flat, axis=1).astype(np.float64)
    result = np.where(np.isnan(result), depth_max, result)
    # Negative depth is not physical: 0; nothing nearer than depth_max: depth_max.
    result = np.minimum(np.maximum(result, 0.0), depth_max)
    unusable = invalid / max(flat.shape[1], 1) > max_invalid_fraction
    return np.where(unusable, np.nan, result)


def barrier(
    min_depths: npt.ArrayLike, speeds: npt.ArrayLike, d_c: float, beta: float
) -> np.ndarray:
    """h = d_c - min_depth + beta * speed; +inf where the image was unusable (NaN)."""
    h = d_c - np.asarray(min_depths, dtype=np.float64) + beta * np.asarray(speeds)
    return np.where(np.isnan(h), np.inf, h)


class Barrier:
    """Interface of a barrier searched by `search.CandidateSearch` (h <= 0 is safe)."""

    def current(self, depth: np.ndarray, state: npt.ArrayLike) -> tuple[float, float]:
        """(h, min depth) from the current depth image (h, w) and state estimate (S,)."""
        raise NotImplementedError

    def predict(
        self, state: npt.ArrayLike, next_states: np.ndarray, depth_now: np.ndarray | None
    ) -> np.ndarray:
        """Predicted h (N,) at candidate next states (N, S); `state` is where the current
        image `depth_now` was taken (the current state, or an older one for a late frame:
        its surfaces are placed from there, and moves are checked from there)."""
        raise NotImplementedError


class VisualBarrier(Barrier):
    """The paper's barrier on depth images, predicted with an `ObservationPredictor`.

    Args:
        model: a `dynamics.PlanarModel` (poses and velocities of states).
        predictor: an `ObservationPredictor` (camera poses -> depth images), or anything with
            its `camera_config` and `predict_min_depth` (`MinDepthPredictor`).
        config: a `cbf.CbfConfig` (d_c, beta, max_invalid_fraction: `BarrierConfig`).
        body_radius: radius (m) of the robot's body around the camera, for the crossing check.
    """

    def __init__(
        self,
        model: PlanarModel,
        predictor: MinDepthPredictor,
        config: BarrierConfig,
        body_radius: float = BODY_RADIUS,
    ) -> None:
        self.model = model
        self.predictor = predictor
        self.camera = predictor.camera_config
        self.d_c = required(config.d_c, "cbf.d_c")
        self.beta = required(config.beta, "cbf.beta") if model.has_velocity_state else 0.0
        self.max_invalid_fraction = config.max_invalid_fraction
        self.body_radius = float(body_radius)
        # A move may not end nearer than this to a surface seen along it (crossing check).
        self.margin = max(self.d_c, self.body_radius)
        self._depth_max = self.camera.depth_max

    def of_min_depths(self, mins: npt.ArrayLike, states: np.ndarray) -> np.ndarray:
        """h from the images' minimum depths (N,) seen from states (N, S).

        The minima get the pixel rules too (a predictor's +inf is depth_max, negative is 0,
        NaN is unusable: h = +inf), and a state whose velocity is not finite gets h = +inf.
        """
        mins = np.asarray(mins, dtype=np.float64)
        mins = np.where(mins < 0.0, 0.0, np.minimum(mins, self._depth_max))
        speeds = np.linalg.norm(self.model.velocity_world(states), axis=-1)
        return barrier(mins, speeds, self.d_c, self.beta)

    def of_images(self, depth: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h, minimum depths) of depth images (N, h, w) seen from states (N, S)."""
        mins = min_depth(depth, self._depth_max, self.max_invalid_fraction)
        return self.of_min_depths(mins, states), mins

    def current(self, depth: np.ndarray, state: npt.ArrayLike) -> tuple[float, float]:
        depth = check_depth_image(depth, self.camera)
        h, mins = self.of_images(depth, np.asarray(state, dtype=np.float64)[None])
        return float(h[0]), float(mins[0])

    def predict(
        self, state: npt.ArrayLike, next_states: np.ndarray, depth_now: np.ndarray | None = None
    ) -> np.ndarray:
        X_WC = planar_poses_to_X_WC(self.model.planar_pose(next_states))
        # Only each image's minimum enters h: predictors may find it without whole images.
        mins = np.asarray(
            self.predictor.predict_min_depth(X_WC, self.max_invalid_fraction), dtype=np.float64
        )
        if mins.shape != (len(X_WC),):
            # One image for N poses would otherwise broadcast to every candidate.
            raise ValueError(
                f"predictor returned minimum depths of shape {mins.shape} for {len(X_WC)} poses"
            )
        if depth_now is not None:
            bound = self.observed_min_depth_bound(depth_now, state, next_states)
            mins = np.minimum(mins, bound + OBSERVATION_SLACK)  # NaN (unusable) stays NaN.
        h = self.of_min_depths(mins, next_states)
        if depth_now is not None:
            h = np.where(self.crosses_observed_surface(depth_now, state, next_states), np.inf, h)
        return h

    def observed_points_C(self, depth_now: np.ndarray) -> np.ndarray:
        """(P, 3) surface points of the current image in its camera frame: the nearest pixel
        of each `OBSERVATION_TILE`-square tile (the ones that bound a minimum depth).

        Pixels with nothing in range (+inf) or no measurement (NaN) give no point; a pixel
        nearer than depth_min (0) stands for a point at depth_min.
        """
        return observed_tile_points_C(depth_now, self.camera, self._depth_max)

    def observed_min_depth_bound(
        self, depth_now: np.ndarray, state: npt.ArrayLike, next_states: np.ndarray
    ) -> np.ndarray:
        """(N,) z-depth of the nearest currently observed surface point inside each candidate's
        view (+inf where none is): the candidate's true minimum depth is at most this (what is
        seen now does not vanish; anything in front of it is nearer still)."""
        points_C = self.observed_points_C(depth_now)
        if len(points_C) == 0:
            return np.full(len(next_states), np.inf)
        cam = self.camera
        X_WC = planar_poses_to_X_WC(self.model.planar_pose(np.asarray(state)[None]))[0]
        points_W = points_C @ X_WC[:3, :3].T + X_WC[:3, 3]
        X_WCn = planar_poses_to_X_WC(self.model.planar_pose(next_states))
        # p_Cn = R_CnW (p_W - p_WCn) for every candidate: (N, P, 3).
        rel = points_W[None, :, :] - X_WCn[:, None, :3, 3]
        p = np.einsum("nji,npj->npi", X_WCn[:, :3, :3], rel)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * p[..., 0] / z + cam.cx
            v = cam.fy * p[..., 1] / z + cam.cy
        in_view = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        return np.where(in_view, z, np.inf).min(axis=1)

    def crosses_observed_surface(
        self, depth_now: np.ndarray, state: npt.ArrayLike, next_states: np.ndarray, window: int = 2
    ) -> np.ndarray:
        """True where the straight move state -> next state brings the body onto a surface of
        the current image: within `margin` = max(d_c, body radius) of it, or through it.

        A move that advances along the optical axis may not come within the margin of the
        nearest surface in view (in z-depth). This covers every direction at once, sideways
        moves whose direction leaves the image included: whatever lies along a move's direction
        is at least as far (in z) as the nearest surface, so a range test along the direction
        (observed range > length + margin) would never refuse a move this one allows. Where a
        move heads into the image at pixels with no measurement (an all-NaN
        (2*window+1)^2 patch), it is refused too: nothing seen is not free space.
        A move that does not advance along the axis (braking, backing away, turning on the spot)
        is left to the prediction. Moves away from everything in view cannot be checked from
        the image (the paper's blind-spot limitation).
        """
        cam = self.camera
        X_WC = planar_poses_to_X_WC(self.model.planar_pose(np.asarray(state)[None]))[0]
        delta_W = self.model.planar_pose(next_states)[:, :3] - X_WC[:3, 3]
        delta_C = delta_W @ X_WC[:3, :3]  # Rows are R_CW @ delta.
        ahead = delta_C[:, 2] > 1e-9
        z = np.where(ahead, delta_C[:, 2], 1.0)
        u = np.floor(cam.fx * delta_C[:, 0] / z + cam.cx).astype(np.int64)
        v = np.floor(cam.fy * delta_C[:, 1] / z + cam.cy).astype(np.int64)
        visible = ahead & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        depth_now = np.asarray(depth_now, dtype=np.float64)
        nearest = min_depth(depth_now, self._depth_max, self.max_invalid_fraction)[0]
        if np.isnan(nearest):
            nearest = 0.0  # An unusable image shows nothing to advance towards safely.
        crosses = ahead & (delta_C[:, 2] + self.margin >= nearest)
        for i in np.flatnonzero(visible & ~crosses):
            patch = depth_now[
                max(v[i] - window, 0) : v[i] + window + 1, max(u[i] - window, 0) : u[i] + window + 1
            ]
            # No measurement where we are heading: do not assume free.
            crosses[i] = bool(np.all(np.isnan(patch)))
        return crosses
