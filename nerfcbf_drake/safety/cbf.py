"""The visual-foresight CBF (the paper's Algorithm 1): its configuration, barrier and search.

`VisualCbf` is `search.CandidateSearch` over `barrier.VisualBarrier`: h(y) = d_c - min depth(y)
(+ beta ||v|| for a model with a velocity state), safe when h(y_t+1) <= alpha * h(y_t), with the
next image predicted by an `ObservationPredictor`. `CbfConfig` holds the barrier's and the
search's parameters. The pixel rules (`min_depth`) and the barrier formula (`barrier`) live in
`barrier`; they are importable from here too.
"""

from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

from nerfcbf_drake.options import check_options, option, required
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.safety.barrier import VisualBarrier, barrier, min_depth  # noqa: F401 (re-exported)
from nerfcbf_drake.safety.search import (  # noqa: F401 (re-exported)
    SEARCHES,
    CandidateSearch,
    FilterResult,
    Search,
)
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.timing import CONTROL_PERIOD_S

if TYPE_CHECKING:  # Annotations only: the predictors load scenes and renderers.
    from nerfcbf_drake.safety.predictors import ObservationPredictor


@dataclass
class CbfConfig:
    """Parameters of the barrier and of the candidate search (paper defaults)."""

    # Optional: a run's config leaves both null, for its robot's defaults
    # (`config.TeleopConfig.resolved`); a barrier is always given numbers.
    d_c: Optional[float] = option(
        0.1,
        help="minimum safe clearance, m (the density CBF: a density level in 1/m, negative; "
        "null: the robot's, from its body and measured tracking bound, 0.1 for the planar "
        "robots)",
        flag=True,
    )
    alpha: float = option(
        0.5, help="allowed rate of approach to the boundary", range="(0, 1)", flag=True
    )
    beta: Optional[float] = option(
        1.0,
        help="velocity weight of the barrier of a model with a velocity state, s (null: the "
        "robot's, the paper's 1 for the planar double integrator, v_max / (2 a_max) for a "
        "tracked robot's model)",
        range="[0, 1e3]",
        flag=True,
    )
    batch_size: int = option(
        10, help="candidate commands rendered per batch", range="[1, 10000]", flag=True
    )
    max_batches: int = option(
        5, help="search budget: batches per filter step at most", range="[1, 1000]"
    )
    search: Search = option(
        "boundary",
        help="which search proposes the candidates: boundary, deterministic and warm-started, "
        "refining towards the least certified change; or paper, the paper's line and Gaussian "
        "batches (the paper experiments use it)",
        flag=True,
    )
    refine_tolerance: float = option(
        0.01,
        help="the boundary search stops once its best certified change is within this fraction "
        "of max(||u0||, 0.1) of its model's lower bound; of the certified commands that near "
        "the best, the one nearest last tick's answer is applied",
        range="[0, 1]",
    )
    candidate_std: float = option(
        1.0, help="candidates ~ N(0, candidate_std^2 I), as in the paper", range="(0, 1e3]"
    )
    # Of the first batch, this many candidates lie on the segment from the nominal command to the
    # braking command (evenly spaced, braking last). They find the least intervention along the
    # most natural direction (slow down) so the search rarely needs a second batch.
    line_search_candidates: int = option(
        5,
        help="candidates of the first batch on the line from the nominal command to braking "
        "(at most batch_size)",
        range="[0, 10000]",
    )
    max_invalid_fraction: float = option(
        0.5, help="an image with more NaN pixels than this is unusable", range="[0, 1)"
    )
    seed: int = option(0, help="seed of the candidate draws", range="[0, 4294967296)")
    # A watchdog, not a real-time target: generous enough for a loaded 2-core machine.
    step_budget_ms: float = option(
        2000.0,
        help="wall-clock budget of one filter step, ms: a step that overruns it brakes (flagged)",
        range="(0, 1e9]",
    )
    # With a predictor that takes a margin off its depths (the NeRF map), the rate condition
    # is on the predicted barrier: its reference is the prediction at the current state when
    # that is worse than the observation and still safe (search.py: "robust reference").
    robust_reference: bool = option(
        True,
        help="with a margin-taking predictor, the rate condition's reference is the "
        "prediction at the current state when that is worse and still safe",
    )

    def validate(self) -> "CbfConfig":
        """Checks every number (finite, in range); raises ValueError naming the key.

        d_c's range depends on the barrier (meters for the visual CBF, 1/m and negative for the
        density CBF): `validate_for_camera` checks it for the visual barrier.
        """
        check_options(self)
        if self.d_c is None or self.beta is None:
            raise ValueError("d_c and beta must be numbers here (a run's robot resolves null)")
        if not self.line_search_candidates <= self.batch_size:
            raise ValueError(
                "line_search_candidates must lie in [0, batch_size], got "
                f"{self.line_search_candidates}"
            )
        return self

    def validate_for_camera(
        self, camera_config: Optional[PinholeCameraConfig] = None
    ) -> "CbfConfig":
        """`validate`, plus the visual barrier's d_c (meters): 0 <= d_c < the camera's depth_max.

        A d_c at or beyond depth_max could never be met (every image reads at most depth_max);
        a negative one lets the robot's centre reach a surface. Without a camera only d_c >= 0
        is checked.
        """
        self.validate()
        d_c = required(self.d_c, "d_c")
        if d_c < 0.0:
            raise ValueError(f"d_c must be non-negative (meters of clearance), got {self.d_c}")
        if camera_config is not None and not d_c < camera_config.depth_max:
            raise ValueError(
                f"d_c must be below the camera's depth_max "
                f"({camera_config.depth_max} m), got {self.d_c}"
            )
        return self


class VisualCbf(CandidateSearch):
    """The visual-foresight CBF safety filter, independent of Drake's systems framework.

    Args:
        model: a `dynamics.PlanarModel` for f(x, u).
        predictor: an `ObservationPredictor` (camera poses -> depth images).
        config: a `CbfConfig`.
        dt: the control period in seconds.
    """

    def __init__(
        self,
        model: PlanarModel,
        predictor: "ObservationPredictor",
        config: Optional[CbfConfig] = None,
        dt: float = CONTROL_PERIOD_S,
    ) -> None:
        config = (config or CbfConfig()).validate_for_camera(predictor.camera_config)
        super().__init__(model, VisualBarrier(model, predictor, config), config, dt)
        self.predictor = predictor
