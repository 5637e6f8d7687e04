"""The min-depth margin refreshed online from live frames (`nerf.online_margin`)."""

import numpy as np
import pytest

from nerfcbf_drake.nerf.calibration import conformal_rank
from nerfcbf_drake.slam.online_margin import OnlineMargin, OnlineMarginConfig, live_score


def test_live_score_uses_the_pixels_with_a_return():
    observed = np.array([[1.0, 0.0, np.inf, 2.0], [np.nan, 1.5, 3.0, 0.8]])
    rendered = np.array([[1.1, 0.2, 0.1, 2.0], [0.05, 1.5, 3.0, 0.9]])
    # Holes (0, inf, NaN) in the frame say nothing: the map's 0.05-0.2 m there is not compared.
    np.testing.assert_allclose(live_score(rendered, observed, 10.0), 0.9 - 0.8)
    # Capped at depth_max like the barrier; a NaN render counts as 0 (the unsafe side).
    np.testing.assert_allclose(
        live_score(np.full((1, 2), 50.0), np.array([[20.0, 30.0]]), 10.0), 0.0
    )
    np.testing.assert_allclose(
        live_score(np.array([[np.nan, 2.0]]), np.array([[1.0, 2.0]]), 10.0), -1.0
    )
    assert np.isnan(live_score(rendered, np.zeros_like(observed), 10.0))


def test_the_margin_only_rises_above_the_checkpoints():
    rng = np.random.default_rng(0)
    monitor = OnlineMargin(0.05, OnlineMarginConfig(window=300), delta=0.01, confidence=0.95)
    for score in rng.normal(0.0, 0.005, 100):  # A good map: errors well inside 5 cm.
        monitor.update(score)
    assert monitor.margin == 0.05 and monitor.bound < 0.05
    assert monitor.update(np.nan) == 0.05  # No score (no return): nothing changes.
    # Too few scores for a 1 % bound at 95 % (rank > n): the envelope, the largest score.
    assert conformal_rank(101, 0.01, 0.95) > 101
    np.testing.assert_allclose(monitor.update(0.12), 0.12)
    # A full window: the rolling conformal quantile (the k-th smallest of 300).
    for score in rng.normal(0.10, 0.01, 300):
        monitor.update(score)
    k = conformal_rank(300, 0.01, 0.95)
    if k <= 300:
        np.testing.assert_allclose(monitor.margin, np.sort(list(monitor.scores))[k - 1])
    else:
        np.testing.assert_allclose(monitor.margin, max(monitor.scores))
    assert monitor.margin > 0.1 and monitor.max_margin >= monitor.margin
    # The bad views leave the window: back to the checkpoint's, never below it.
    for score in np.zeros(300):
        monitor.update(score)
    assert monitor.margin == 0.05 and monitor.bound == 0.0
    assert monitor.max_margin > 0.1


def test_lowering_needs_the_opt_in_and_many_scores():
    config = OnlineMarginConfig(window=600, allow_lower=True, min_scores_to_lower=400)
    monitor = OnlineMargin(0.10, config, delta=0.01, confidence=0.95)
    for score in np.linspace(-0.01, 0.01, 399):
        monitor.update(score)
    assert monitor.margin == 0.10  # 399 < 400 scores: still the checkpoint's.
    monitor.update(0.0)
    k = conformal_rank(400, 0.01, 0.95)
    np.testing.assert_allclose(monitor.margin, np.sort(list(monitor.scores))[k - 1])
    assert monitor.margin < 0.02
    with pytest.raises(ValueError, match="window"):
        OnlineMargin(0.1, OnlineMarginConfig(window=0))
