"""The density CBF (the paper's ablation, Section V-C): the CBF search over a density barrier.

h(x) = d_c + sigma(x_hat), sigma (1/m) the density at the robot's estimated position, safe when
h(x_t+1) <= alpha * h(x_t), with exactly the visual CBF's bounded candidate search
(`search.CandidateSearch`: nominal first, line search towards braking, Gaussian batches,
least-unsafe fallback flagged infeasible). Only the barrier differs; d_c is in 1/m here, not
meters (the paper's d_c in {-20, -30, -40}).
"""

from typing import TYPE_CHECKING, Optional

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.baselines.density import DensityField
from nerfcbf_drake.options import required
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.safety.barrier import Barrier, check_depth_image, min_depth
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.safety.filter import CbfFilter
from nerfcbf_drake.safety.search import CandidateSearch
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.safety.predictors import ObservationPredictor


class DensityBarrier(Barrier):
    """h(x) = d_c + sigma(x) at the robot's position (safe when h <= 0).

    The current image is still read for its minimum depth (a diagnostic only); the barrier
    uses the density at the robot's position alone, as in the paper.

    Args:
        density: a `density.DensityField`.
        config: a `cbf.CbfConfig` (its d_c in 1/m, and max_invalid_fraction).
        camera_config: the camera of the depth images (for `depth_max`).
    """

    def __init__(
        self, density: DensityField, config: CbfConfig, camera_config: PinholeCameraConfig
    ) -> None:
        self.density = density
        self.d_c = required(config.d_c, "cbf.d_c")
        self.max_invalid_fraction = config.max_invalid_fraction
        self.camera = camera_config

    def of_states(self, states: npt.ArrayLike) -> np.ndarray:
        """h for states (N, S); +inf where the position or its density is not finite."""
        positions = np.atleast_2d(np.asarray(states, dtype=np.float64))[:, :3]
        finite = np.all(np.isfinite(positions), axis=1)
        sigma = np.asarray(
            self.density(np.where(finite[:, None], positions, 0.0)), dtype=np.float64
        ).reshape(-1)
        if sigma.shape != (len(positions),):
            raise ValueError(f"density returned shape {sigma.shape} for {len(positions)} points")
        h = self.d_c + sigma
        return np.where(finite & np.isfinite(h), h, np.inf)

    def current(self, depth: np.ndarray, state: npt.ArrayLike) -> tuple[float, float]:
        depth = check_depth_image(depth, self.camera)
        mins = min_depth(depth, self.camera.depth_max, self.max_invalid_fraction)
        return float(self.of_states(np.asarray(state, dtype=np.float64)[None])[0]), float(mins[0])

    def predict(
        self, state: npt.ArrayLike, next_states: np.ndarray, depth_now: Optional[np.ndarray] = None
    ) -> np.ndarray:
        return self.of_states(next_states)


def make_density_cbf(
    model: PlanarModel,
    density: DensityField,
    config: CbfConfig,
    camera_config: PinholeCameraConfig,
    dt: float = CONTROL_PERIOD_S,
) -> CandidateSearch:
    """The density CBF: `CandidateSearch` over a `DensityBarrier`."""
    config = config.validate()
    return CandidateSearch(model, DensityBarrier(density, config, camera_config), config, dt)


class DensityCbfFilter(CbfFilter):
    """The density CBF as a LeafSystem with `VisualCbfFilter`'s ports, state and timing.

    Args:
        model: the plant's `dynamics.PlanarModel`.
        predictor: the foresight model; only its camera is read (the density CBF needs no
            predicted images).
        density: a `density.DensityField`.
        config: a `cbf.CbfConfig`.
    """

    def __init__(
        self,
        model: PlanarModel,
        predictor: "ObservationPredictor",
        density: DensityField,
        config: Optional[CbfConfig] = None,
        period: float = CONTROL_PERIOD_S,
        offset: float = FILTER_OFFSET_S,
    ) -> None:
        camera = predictor.camera_config
        super().__init__(
            make_density_cbf(model, density, config or CbfConfig(), camera, period),
            "density_cbf_filter",
            period,
            offset,
        )
