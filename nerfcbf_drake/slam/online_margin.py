"""The calibrated min-depth margin refreshed online from live frames (conservatively).

The checkpoint's margin (`nerf.calibration`) bounds the map's min-depth error on views drawn
at build time. The world and the map can drift from that: an object moved, a region the
build saw poorly, a map refined online on a wrong pose. Each healthy tracked frame gives one
live score of the same kind, s = (map min depth at the tracked pose) - (observed min depth),
both over the pixels where the frame has a return (a hole says nothing), capped at the
camera's depth_max: positive when the map puts the nearest surface farther than it is seen.

`OnlineMargin` keeps the last `window` live scores and their bound at the checkpoint's level:
  * with n scores, k = `calibration.conformal_rank(n, delta, confidence)` (the checkpoint's
    delta and confidence); when k <= n the bound is the k-th smallest score (the rolling
    split-conformal quantile), otherwise, too few scores for a 1 - delta bound, the largest
    score seen (the envelope: the map was at least that wrong on a live view);
  * the margin in effect is max(checkpoint margin, bound): live evidence can only raise it
    above the checkpoint's. It falls back as the bad views leave the window, never below the
    checkpoint's. With `allow_lower` (off by default) and a full window of at least
    `min_scores_to_lower` scores whose rank is valid, the bound alone is used, lower too.

The statistics, honestly: live scores are not exchangeable with the calibration views nor with
each other (consecutive frames along a trajectory are correlated, and they carry the tracked
pose's error and the sensor's noise: a noisy minimum over many pixels is biased low, i.e. the
score high), so the rolling quantile is no coverage guarantee; it is an upper envelope of
what was just observed, used only in the safe direction. That is why lowering needs an
explicit opt-in and many scores.

`NerfSlam` feeds it on every healthy frame and sets `NerfMap.live_margin`, which
`NerfMap.margin` (and so `NerfPredictor`) returns from then on.

What a live score measures is the map's surfaces being off, not the world having changed: the
pixels of the frame's stale region (`slam.health.stale_region`, with the disagreement
connected to it) whose observed points lie farther than the field's truncation from every
mapped surface -- an object standing in what the map holds as free space, e.g. a box put
down after mapping -- are left out of the score (`skip_new_objects`). The filter's foresight
predicts such an object from the live image while it is in view, and mapping takes the frame
first. Scored in, one box raised the margin of the whole map to 0.4-0.9 m and froze the robot
for the rest of the episode. A misplaced surface (observed within the truncation band of the
map's one, as with a shifted or mis-refined map) is scored as before.
"""

from collections import deque
from dataclasses import dataclass
from typing import Optional

import numpy as np

from nerfcbf_drake.nerf.calibration import DEFAULT_CONFIDENCE, DEFAULT_DELTA, conformal_rank


@dataclass
class OnlineMarginConfig:
    """The rolling rule of `OnlineMargin` (see the module docstring)."""

    enabled: bool = True
    window: int = 300  # live scores kept (30 s at 10 Hz).
    allow_lower: bool = False
    min_scores_to_lower: int = 1000
    # Stale pixels seen in what the map holds as free space are left out of the score
    # (module docstring).
    skip_new_objects: bool = True

    def validate(self) -> None:
        """Raises ValueError naming the key of a value out of range."""
        if self.window < 1:
            raise ValueError(f"online margin window must be >= 1, got {self.window}")
        if self.min_scores_to_lower < 1:
            raise ValueError(
                f"online margin min_scores_to_lower must be >= 1, got {self.min_scores_to_lower}"
            )


def live_score(
    rendered: np.ndarray,
    observed: np.ndarray,
    depth_max: float,
    ignore: Optional[np.ndarray] = None,
) -> float:
    """Map min depth minus observed min depth over the pixels with a return (finite, > 0) in
    `observed` and not in `ignore` (a bool mask, e.g. the frame's stale region), both capped
    at `depth_max` (NaN when no pixel is left)."""
    observed = np.asarray(observed, np.float64)
    valid = np.isfinite(observed) & (observed > 0)
    if ignore is not None:
        valid &= ~np.asarray(ignore, dtype=bool)
    if not valid.any():
        return float("nan")
    rendered = np.asarray(rendered, np.float64)[valid]
    rendered = np.where(np.isnan(rendered), 0.0, rendered)  # A NaN render: the unsafe side.
    return float(
        np.minimum(rendered.min(), depth_max) - np.minimum(observed[valid].min(), depth_max)
    )


class OnlineMargin:
    """Rolling live bound on the map's min-depth error; `margin` never below the checkpoint's
    unless `allow_lower` (see the module docstring)."""

    def __init__(
        self,
        checkpoint_margin: float,
        config: Optional[OnlineMarginConfig] = None,
        delta: float = DEFAULT_DELTA,
        confidence: Optional[float] = DEFAULT_CONFIDENCE,
    ) -> None:
        self.config = config or OnlineMarginConfig()
        self.config.validate()
        self.checkpoint_margin = float(checkpoint_margin)
        self.delta, self.confidence = delta, confidence
        self.scores: deque[float] = deque(maxlen=self.config.window)
        self.bound = float("nan")  # The window's bound (NaN until a score arrives).
        self.margin = self.checkpoint_margin
        self.max_margin = self.checkpoint_margin
        self._ranks: dict[int, int] = {}  # n -> conformal rank (the window is mostly full: one n).

    def update(self, score: float) -> float:
        """Adds one live score (NaN is ignored); returns the margin in effect."""
        if np.isfinite(score):
            self.scores.append(float(score))
        if not self.scores:
            return self.margin
        s = np.sort(np.asarray(self.scores))
        n = len(s)
        if n not in self._ranks:
            # Even the largest of n scores is no bound when (1 - delta)^n > 1 - confidence
            # (its Beta(n, 1) CDF at 1 - delta): skip the search over ranks.
            too_few = (
                self.confidence is not None and (1.0 - self.delta) ** n > 1.0 - self.confidence
            )
            self._ranks[n] = n + 1 if too_few else conformal_rank(n, self.delta, self.confidence)
        k = self._ranks[n]
        valid_rank = k <= len(s)
        self.bound = float(s[k - 1]) if valid_rank else float(s[-1])
        c = self.config
        if c.allow_lower and valid_rank and len(s) >= c.min_scores_to_lower:
            self.margin = max(self.bound, 0.0)
        else:
            self.margin = max(self.checkpoint_margin, self.bound, 0.0)
        self.max_margin = max(self.max_margin, self.margin)
        return self.margin
