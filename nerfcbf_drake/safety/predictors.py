"""Visual foresight: predicting the depth image the robot would see at candidate poses.

The safety filter asks an `ObservationPredictor` for depth images at a batch of candidate
camera poses. `GroundTruthPredictor` renders the true room with Drake: a "perfect map" and the
upper bound any learned map (the NeRF predictor) is measured against.
"""

import abc
from typing import Optional

import numpy as np
import numpy.typing as npt
from pydrake.geometry import RenderEngine

from nerfcbf_drake.safety.barrier import min_depth
from nerfcbf_drake.scenes.scene import Scene
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.sensing.rig import range_factors


class ObservationPredictor(abc.ABC):
    """Batched foresight: camera poses X_WC (N, 4, 4) -> z-depth images (N, h, w).

    Implementations must return float32 z-depth in meters at `camera_config`'s resolution, with
    the sensor's conventions: +inf where nothing is in range, 0 where the surface is nearer than
    the near range, NaN only where the prediction is genuinely undefined.
    """

    camera_config: PinholeCameraConfig  # Set by every implementation.

    @abc.abstractmethod
    def predict_depth(self, X_WC: np.ndarray) -> np.ndarray:
        """Returns (N, h, w) float32 depth images for camera poses X_WC (N, 4, 4)."""

    def predict_min_depth(self, X_WC: np.ndarray, max_invalid_fraction: float = 0.5) -> np.ndarray:
        """(N,) minimum depth of the image at each pose, with `barrier.min_depth`'s pixel rules
        (NaN for an unusable image). The CBF needs only this; a predictor that can find it
        without rendering whole images overrides it and must return the same numbers.

        Raises ValueError when `predict_depth` does not return one image per pose of the
        camera's size (one image for N poses must not broadcast to all of them)."""
        depth = np.asarray(self.predict_depth(X_WC))
        expected = (len(X_WC),) + tuple(self.camera_config.shape)
        if depth.shape != expected:
            raise ValueError(
                f"{type(self).__name__}.predict_depth returned shape {depth.shape} "
                f"for {len(X_WC)} poses; expected {expected}"
            )
        return min_depth(depth, self.camera_config.depth_max, max_invalid_fraction)

    def predict_min_range(self, X_WC: np.ndarray, max_invalid_fraction: float = 0.5) -> np.ndarray:
        """(N,) minimum *range* (distance along the pixel ray, not z-depth) of the image at
        each pose, with `barrier.min_depth`'s pixel rules (+inf reads depth_max, 0 reads 0):
        what a rig's barrier reads (`rig_barrier`). A predictor that can find it without
        whole images overrides it and must return the same numbers."""
        depth = np.asarray(self.predict_depth(X_WC))
        expected = (len(X_WC),) + tuple(self.camera_config.shape)
        if depth.shape != expected:
            raise ValueError(
                f"{type(self).__name__}.predict_depth returned shape {depth.shape} "
                f"for {len(X_WC)} poses; expected {expected}"
            )
        return min_depth(
            depth * range_factors(self.camera_config),
            self.camera_config.depth_max,
            max_invalid_fraction,
        )

    def predict_group_min(
        self,
        X_WC: npt.ArrayLike,
        group: int,
        use_range: bool,
        upper: Optional[np.ndarray] = None,
        max_invalid_fraction: float = 0.5,
    ) -> np.ndarray:
        """(N / group,) minimum over each group of `group` consecutive poses (a rig's cameras
        at one candidate) of `predict_min_range` (`use_range`) or `predict_min_depth`, and no
        more than `upper` ((N / group,), optional): NaN where an image of the group is
        unusable. A predictor that can use the group and the upper bound to render less
        overrides it and must return the same numbers."""
        X = np.asarray(X_WC, dtype=np.float64)
        if group < 1 or len(X) % group:
            raise ValueError(f"cannot split {len(X)} poses into groups of {group}")
        per_pose = (self.predict_min_range if use_range else self.predict_min_depth)(
            X, max_invalid_fraction
        )
        mins = np.asarray(per_pose, dtype=np.float64).reshape(-1, group).min(axis=1)
        return mins if upper is None else np.minimum(mins, upper)  # NaN stays NaN.


class GroundTruthPredictor(ObservationPredictor):
    """Renders the true scene at the candidate poses (Drake VTK, private SceneGraph).

    `render_engine`: `drake_render.make_scene_render_engine(scene)` to reuse the scene's loaded
    meshes (same images); None loads them here."""

    def __init__(
        self,
        scene: Scene,
        camera_config: PinholeCameraConfig,
        render_engine: Optional[RenderEngine] = None,
    ) -> None:
        self.camera_config = camera_config
        self._renderer = SceneRenderer(scene, camera_config, render_engine)

    def predict_depth(self, X_WC: np.ndarray) -> np.ndarray:
        return self._renderer.render_depth(np.asarray(X_WC))
