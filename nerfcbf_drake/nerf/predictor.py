"""NSPredict: the NeRF map behind the `ObservationPredictor` interface."""

from pathlib import Path
from typing import TYPE_CHECKING, Optional, Union

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.safety.predictors import ObservationPredictor
from nerfcbf_drake.sensing.camera import PinholeCameraConfig, cbf_camera_config
from nerfcbf_drake.sensing.rig import range_factors

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.nerf.calibration import MarginTable
    from nerfcbf_drake.nerf.map import NerfMap
    from nerfcbf_drake.scenes.scene import Scene


class NerfPredictor(ObservationPredictor):
    """Batched expected-depth renders of the map at candidate camera poses.

    Depth follows the sensor's conventions: float32 z-depth in meters, +inf where the ray
    meets nothing within range (or the map has no surface there), 0 nearer than depth_min.

    The map's calibrated min-depth margin (`nerf.calibration`) is taken off every predicted
    depth in range (and off the min-depth query alike, floored at 0): the barrier
    h = d_c - min depth thus carries the margin without knowing about maps, and the
    observation cap and crossing checks downstream only ever tighten it. Pixels with nothing
    in range stay +inf (read as depth_max). Pass `margin=0.0` to see the raw map (accuracy
    evaluation).

    Where the map holds a margin table for a query's metric and image size
    (`calibration.MarginTable`: calibrated per bin of the raw minimum, in the barrier's own
    metric and over its cameras: z-depth for the front camera, the range minimum over the
    default rig's cameras), the minimum queries take that bin's margin instead, raised by
    however much the online margin rose above the checkpoint's (`NerfMap.margin` minus
    `NerfMap.calibrated_margin`). Whole images (`predict_depth`) and queries without a table
    keep the one margin (scaled by the longest ray on range).
    """

    def __init__(
        self,
        nerf_map: "NerfMap",
        camera_config: Optional[PinholeCameraConfig] = None,
        num_threads: Optional[int] = None,
        margin: Optional[float] = None,
    ):
        """Args:
        nerf_map: NerfMap (online mapping, `NerfSlam`, updates the same object; renders
            read its last committed snapshot).
        camera_config: resolution to render at (default: the paper's 120x68 CBF camera).
        num_threads: renderer threads (default: torch's thread count).
        margin: meters taken off predicted depths (default: the map's calibrated
            `NerfMap.margin`, read at each prediction, so a recalibration applies at once).
        """
        if margin is not None and not margin >= 0.0:
            raise ValueError(f"margin must be >= 0 m, got {margin}")
        self._margin = margin
        self.map = nerf_map
        self.camera_config = (camera_config or cbf_camera_config()).validate()
        self.num_threads = num_threads

    @classmethod
    def from_checkpoint(
        cls,
        path: Union[str, Path],
        scene: Optional["Scene"] = None,
        camera_config: Optional[PinholeCameraConfig] = None,
        device: str = "cpu",
    ) -> "NerfPredictor":
        """A predictor on a saved map (validated against `scene` when given)."""
        from nerfcbf_drake.nerf.checkpoint import load_map

        return cls(load_map(path, scene=scene, device=device), camera_config)

    @property
    def margin(self) -> float:
        """Meters taken off each predicted depth (the map's calibrated margin by default)."""
        return self.map.margin if self._margin is None else self._margin

    def margin_table(self, metric: str) -> Optional["MarginTable"]:
        """The map's `calibration.MarginTable` for `metric` minima of this camera, raised by
        the online margin's rise; None with an explicit margin or without a table."""
        if self._margin is not None:
            return None
        from nerfcbf_drake.nerf.calibration import margin_table

        table = margin_table(self.map, metric, self.camera_config.shape)
        if table is None:
            return None
        return table.shifted(self.map.margin - self.map.calibrated_margin)

    def _with_margin(
        self, depth: np.ndarray, scale: float = 1.0, margin: Optional[float] = None
    ) -> np.ndarray:
        """depth - scale * margin (or the given `margin`), floored at 0, where
        depth < depth_max; the rest unchanged (a non-decreasing map, so the minimum of an
        image commutes with it)."""
        margin = scale * self.margin if margin is None else margin
        if margin == 0.0:
            return depth
        in_range = depth < self.camera_config.depth_max
        return np.where(in_range, np.maximum(depth - margin, 0.0), depth).astype(depth.dtype)

    def _corrected(self, raw: np.ndarray, metric: str, scale: float = 1.0) -> np.ndarray:
        """Raw `metric` depths (pixels or minima) corrected as the map says: its margin table
        for `metric` where it has one, else `scale` times the one margin."""
        table = self.margin_table(metric)
        if table is not None:
            return table.apply(raw, self.camera_config.depth_max)
        return self._with_margin(raw, scale)

    @staticmethod
    def _poses(X_WC: npt.ArrayLike) -> np.ndarray:
        X = np.asarray(X_WC, dtype=np.float64)
        if X.shape == (4, 4):
            X = X[None]
        if X.ndim != 3 or X.shape[1:] != (4, 4):
            raise ValueError(f"camera poses must have shape (N, 4, 4), got {X.shape}")
        return X

    def predict_depth(self, X_WC: npt.ArrayLike) -> np.ndarray:
        """(N, 4, 4) camera poses -> (N, h, w) float32 depth images, each pixel corrected as
        `predict_min_depth` corrects a minimum (the map's z-depth table where it has one; it
        is non-decreasing, so the minimum of an image is `predict_min_depth`'s value)."""
        X = self._poses(X_WC)
        if X.shape[0] == 0:
            return np.zeros((0,) + self.camera_config.shape, np.float32)
        raw = self.map.render_depth(X, self.camera_config, self.num_threads)
        return self._corrected(raw, "z-depth").astype(np.float32)

    def predict_min_depth(
        self, X_WC: npt.ArrayLike, max_invalid_fraction: float = 0.5
    ) -> np.ndarray:
        """(N,) minimum depth of each predicted image, without rendering the images whole
        (`FastDepthRenderer.render_min_depth`; equal to the minimum of `predict_depth`).
        Rendered images have no NaN pixels, so `max_invalid_fraction` never applies."""
        X = self._poses(X_WC)
        if X.shape[0] == 0:
            return np.zeros(0)
        raw = self.map.render_min_depth(X, self.camera_config, self.num_threads)
        return self._corrected(raw, "z-depth")

    def predict_min_range(
        self, X_WC: npt.ArrayLike, max_invalid_fraction: float = 0.5
    ) -> np.ndarray:
        """(N,) minimum range (distance along the ray) of each predicted image, without
        rendering the images whole (`FastDepthRenderer.render_min_range`). The map's range
        table applies where it has one; else the margin, calibrated on z-depth, is scaled by
        the longest pixel ray (an error e in a pixel's z-depth is e times its ray length)."""
        X = self._poses(X_WC)
        if X.shape[0] == 0:
            return np.zeros(0)
        raw = self.map.render_min_range(X, self.camera_config, self.num_threads)
        return self._corrected(raw, "range", float(np.max(range_factors(self.camera_config))))

    def predict_group_min(
        self,
        X_WC: npt.ArrayLike,
        group: int,
        use_range: bool,
        upper: Optional[np.ndarray] = None,
        max_invalid_fraction: float = 0.5,
    ) -> np.ndarray:
        """`ObservationPredictor.predict_group_min` in one kernel search per group: the
        group's cameras share one best-so-far, which starts from `upper` (plus the margin,
        rounded up to float32, so that the margin-reduced result is min(upper, the minimum)
        exactly), and tiles and rays that cannot beat it render nothing."""
        X = self._poses(X_WC)
        if group < 1 or len(X) % group:
            raise ValueError(f"cannot split {len(X)} poses into groups of {group}")
        if X.shape[0] == 0:
            return np.zeros(0)
        table = self.margin_table("range" if use_range else "z-depth")
        scale = float(np.max(range_factors(self.camera_config))) if use_range else 1.0
        margin = scale * self.margin  # Read once: the bound and the result use one margin.
        bound = None
        if upper is not None:
            upper = np.asarray(upper, dtype=np.float64)
            # Any raw bound b with margin(b) >= upper gives min(upper, result) exactly (the
            # margin map is non-decreasing); float32 rounded up keeps margin(b) >= upper.
            wanted = upper + margin if table is None else table.raw_bound(upper)
            bound = wanted.astype(np.float32)
            low = bound.astype(np.float64) < wanted
            bound[low] = np.nextafter(bound[low], np.float32(np.inf))
            bound[np.isnan(upper)] = np.inf  # No bound; the result is NaN below, as upper.
        render = self.map.render_min_range if use_range else self.map.render_min_depth
        raw = render(X, self.camera_config, self.num_threads, group=group, bound=bound)
        if table is not None:
            mins = table.apply(raw, self.camera_config.depth_max)
        else:
            mins = self._with_margin(raw, margin=margin)
        return mins if upper is None else np.minimum(mins, upper)
