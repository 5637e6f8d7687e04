"""The visual-foresight CBF (the paper's Algorithm 1): its configuration, barrier and search.

`VisualCbf` is `search.CandidateSearch` over `barrier.VisualBarrier`: h(y) = d_c - min depth(y)
(+ beta ||v|| for a model with a velocity state), safe when h(y_t+1) <= alpha * h(y_t), with the
next image predicted by an `ObservationPredictor`. `CbfConfig` holds the barrier's and the
search's parameters. The pixel rules (`min_depth`) and the barrier formula (`barrier`) live in
`barrier`; they are importable from here too.
"""

import math
import numbers
from dataclasses import dataclass

from nerfcbf_drake.safety.barrier import VisualBarrier, barrier, min_depth  # noqa: F401 (re-exported)
from nerfcbf_drake.safety.search import (  # noqa: F401 (re-exported)
    SEARCHES,
    CandidateSearch,
    FilterResult,
)
from nerfcbf_drake.timing import CONTROL_PERIOD_S


@dataclass
class CbfConfig:
    """Parameters of the barrier and of the candidate search (paper defaults)."""

    d_c: float = 0.1  # meters; minimum safe clearance.
    alpha: float = 0.5  # in (0, 1); allowed rate of approach to the boundary.
    beta: float = 1.0  # seconds; velocity weight of the double-integrator barrier.
    batch_size: int = 10  # candidates rendered per batch.
    max_batches: int = 5  # search budget: at most this many batches per step.
    # Which search proposes the candidates (search.SEARCHES): "boundary", deterministic and
    # warm-started, refining towards the least certified change; or "paper", the paper's
    # line and Gaussian batches (the paper experiments use it).
    search: str = "boundary"
    # The boundary search stops once its best certified change is within this fraction of
    # max(||u0||, 0.1) of its model's lower bound; of the certified commands that near the
    # best, the one nearest last tick's answer is applied.
    refine_tolerance: float = 0.01
    candidate_std: float = 1.0  # candidates ~ N(0, candidate_std^2 I), as in the paper.
    # The paper search: of the first batch, this many candidates lie on the segment from the
    # nominal command to the braking command (evenly spaced, braking last).
    line_search_candidates: int = 5
    max_invalid_fraction: float = 0.5  # images with more NaN pixels than this are unusable.
    seed: int = 0
    # Wall-clock budget of one filter step (ms): a step that overruns it brakes and is flagged
    # (a watchdog, not a real-time target: generous enough for a loaded 2-core machine).
    step_budget_ms: float = 2000.0
    # With a predictor that takes a margin off its depths (the NeRF map), the rate condition
    # is on the predicted barrier: its reference is the prediction at the current state when
    # that is worse than the observation and still safe (search.py: "robust reference").
    robust_reference: bool = True

    def validate(self):
        """Checks every number (finite, in range); raises ValueError naming the key.

        d_c's range depends on the barrier (meters for the visual CBF, 1/m and negative for the
        density CBF): `validate_for_camera` checks it for the visual barrier.
        """
        for name in (
            "d_c",
            "alpha",
            "beta",
            "candidate_std",
            "refine_tolerance",
            "max_invalid_fraction",
            "step_budget_ms",
        ):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, numbers.Real)
                or not math.isfinite(value)
            ):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        for name in ("batch_size", "max_batches", "line_search_candidates", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise ValueError(f"{name} must be an integer, got {value!r}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha}")
        if self.beta < 0.0:
            raise ValueError(f"beta must be non-negative, got {self.beta}")
        if self.batch_size < 1 or self.max_batches < 1:
            raise ValueError(
                f"batch_size and max_batches must be >= 1, got {self.batch_size}, "
                f"{self.max_batches}"
            )
        if not 0 <= self.line_search_candidates <= self.batch_size:
            raise ValueError(
                "line_search_candidates must lie in [0, batch_size], got "
                f"{self.line_search_candidates}"
            )
        if self.search not in SEARCHES:
            raise ValueError(f"search must be one of {', '.join(SEARCHES)}, got {self.search!r}")
        if self.refine_tolerance < 0.0:
            raise ValueError(f"refine_tolerance must be non-negative, got {self.refine_tolerance}")
        if self.candidate_std <= 0.0:
            raise ValueError(f"candidate_std must be positive, got {self.candidate_std}")
        if not 0.0 <= self.max_invalid_fraction < 1.0:
            raise ValueError(
                f"max_invalid_fraction must lie in [0, 1), got {self.max_invalid_fraction}"
            )
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {self.seed}")
        if not self.step_budget_ms > 0.0:
            raise ValueError(f"step_budget_ms must be positive, got {self.step_budget_ms}")
        return self

    def validate_for_camera(self, camera_config=None):
        """`validate`, plus the visual barrier's d_c (meters): 0 <= d_c < the camera's depth_max.

        A d_c at or beyond depth_max could never be met (every image reads at most depth_max);
        a negative one lets the robot's centre reach a surface. Without a camera only d_c >= 0
        is checked.
        """
        self.validate()
        if self.d_c < 0.0:
            raise ValueError(f"d_c must be non-negative (meters of clearance), got {self.d_c}")
        if camera_config is not None and not self.d_c < camera_config.depth_max:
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

    def __init__(self, model, predictor, config=None, dt=CONTROL_PERIOD_S):
        config = (config or CbfConfig()).validate_for_camera(predictor.camera_config)
        super().__init__(model, VisualBarrier(model, predictor, config), config, dt)
        self.predictor = predictor
