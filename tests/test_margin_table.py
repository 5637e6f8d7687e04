"""Margins calibrated per range of the predicted minimum (`nerf.calibration.MarginTable`)."""

import numpy as np
import pytest

from nerfcbf_drake.nerf.calibration import (
    CALIBRATION_KEY,
    TABLES_KEY,
    MarginTable,
    _bin_bounds,
    conformal_upper_bound,
)
from nerfcbf_drake.nerf.predictor import NerfPredictor
from nerfcbf_drake.sensing.camera import cbf_camera_config

DEPTH_MAX = 10.0
# A near bin with a small margin, a middle one with a large one (holes), a far one between.
TABLE = MarginTable("z-depth", 1, (68, 120), (0.0, 0.35, 1.0), (0.02, 0.3, 0.05))


def test_the_correction_is_non_decreasing_and_never_less_conservative():
    raw = np.linspace(0.0, 3.0, 30001)
    out = TABLE.apply(raw, DEPTH_MAX)
    assert np.all(np.diff(out) >= 0.0)  # So the minimum over pixels commutes with it.
    own = np.maximum(raw - np.asarray(TABLE.margins)[TABLE.bins(raw)], 0.0)
    assert np.all(out <= own + 1e-12)  # Each bin's margin at least.
    # Below the next bin's edge the envelope takes that bin's larger margin: from 0.07 m
    # (0.05 + the near margin) to 0.35 m everything reads 0.35 - 0.3.
    np.testing.assert_allclose(
        TABLE.apply([0.06, 0.1, 0.2, 0.34, 0.5, 2.0], DEPTH_MAX),
        [0.04, 0.05, 0.05, 0.05, 0.2, 1.95],
    )
    np.testing.assert_array_equal(TABLE.apply([0.01], DEPTH_MAX), [0.0])  # Floored at 0.
    kept = TABLE.apply(np.array([DEPTH_MAX, np.inf, np.nan], np.float32), DEPTH_MAX)
    assert kept[0] == DEPTH_MAX and np.isinf(kept[1])
    assert np.isnan(kept[2])


def test_the_raw_bound_is_the_least_raw_value_that_reaches_the_upper_bound():
    rng = np.random.default_rng(0)
    upper = np.r_[rng.uniform(-0.1, 2.5, 500), 0.0, 0.05, 0.2]
    b = TABLE.raw_bound(upper)
    assert np.all(TABLE.apply(b, DEPTH_MAX) >= upper)  # Exactly, not to a tolerance.
    below = np.maximum(b - 1e-7, 0.0)
    short = (b > 0) & (TABLE.apply(below, DEPTH_MAX) >= upper)
    assert not short.any()  # Least: just below it the corrected value is short of upper.
    np.testing.assert_allclose(TABLE.raw_bound([0.04, 0.2]), [0.06, 0.5])


def test_the_online_rise_shifts_every_bin():
    np.testing.assert_allclose(TABLE.shifted(0.01).margins, [0.03, 0.31, 0.06])
    assert TABLE.shifted(-1.0).margins == TABLE.margins  # Live evidence only raises.
    assert MarginTable.from_dict(TABLE.to_dict()) == TABLE


def test_a_bin_short_of_views_is_pooled_with_the_bins_above_it():
    rng = np.random.default_rng(1)
    scores = np.r_[rng.normal(0, 0.01, 50), rng.normal(0, 0.01, 400), rng.normal(0, 0.1, 400)]
    bins = np.r_[np.zeros(50, int), np.ones(400, int), np.full(400, 2)]
    bounds, views = _bin_bounds(scores, bins, 3, 0.01, 0.95)
    np.testing.assert_array_equal(views, [450, 450, 400])
    assert bounds[0] == bounds[1] == conformal_upper_bound(scores[:450], 0.01, 0.95)
    assert bounds[2] == conformal_upper_bound(scores[450:], 0.01, 0.95) > bounds[1]


class FakeMap:
    """Raw minima by pose index (the x of the camera position), with a calibration."""

    def __init__(self, raw, margin, table=None, live=None):
        self.raw = np.asarray(raw, np.float32)
        self.calibrated_margin = margin
        self.margin = margin if live is None else live
        self.metadata = {CALIBRATION_KEY: {"margin_m": margin}}
        if table is not None:
            self.metadata[CALIBRATION_KEY][TABLES_KEY] = {table.key: table.to_dict()}
        self.bounds = None

    def _query(self, X_WC, group, bound):
        raw = self.raw[np.asarray(X_WC)[:, 0, 3].astype(int)].reshape(-1, group).min(axis=1)
        self.bounds = bound
        return raw if bound is None else np.minimum(raw, bound)  # Nothing beats it: the bound.

    def render_min_depth(self, X_WC, camera_config, num_threads=None, group=1, bound=None):
        return self._query(X_WC, group, bound)

    render_min_range = render_min_depth


def _poses(n):
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, 0, 3] = np.arange(n)
    return X


def test_the_predictor_applies_the_table_and_the_online_rise():
    raw = [0.15, 0.5, 2.0, 0.3]
    cam = cbf_camera_config()
    predictor = NerfPredictor(FakeMap(raw, 0.1, TABLE), cam)
    np.testing.assert_allclose(
        predictor.predict_min_depth(_poses(4)), TABLE.apply(np.float32(raw), DEPTH_MAX), atol=1e-6
    )
    # Without a table (or with an explicit margin): the one margin, as before.
    np.testing.assert_allclose(
        NerfPredictor(FakeMap(raw, 0.1), cam).predict_min_depth(_poses(4)),
        np.float32(raw) - np.float32(0.1),
        atol=1e-6,
    )
    np.testing.assert_allclose(
        NerfPredictor(FakeMap(raw, 0.1, TABLE), cam, margin=0.0).predict_min_depth(_poses(4)),
        raw,
        atol=1e-6,
    )
    risen = NerfPredictor(FakeMap(raw, 0.1, TABLE, live=0.13), cam)
    np.testing.assert_allclose(
        risen.predict_min_depth(_poses(4)),
        TABLE.shifted(0.03).apply(np.float32(raw), DEPTH_MAX),
        atol=1e-6,
    )


@pytest.mark.parametrize("use_range", [False, True])
def test_the_group_query_with_a_bound_equals_the_unbounded_one(use_range):
    """min(upper, G(group minimum)) exactly, the kernel told to ignore raw minima beyond
    `raw_bound(upper)` (rounded up to float32)."""
    rng = np.random.default_rng(3)
    raw = rng.uniform(0.0, 2.5, 400)
    table = MarginTable(
        "range" if use_range else "z-depth", 4, (68, 120), TABLE.edges, TABLE.margins
    )
    fake = FakeMap(raw, 0.1, table)
    predictor = NerfPredictor(fake, cbf_camera_config())
    X = _poses(400)
    expected = predictor.predict_group_min(X, 4, use_range)
    np.testing.assert_allclose(
        expected, table.apply(np.float32(raw).reshape(-1, 4).min(axis=1), DEPTH_MAX)
    )
    upper = expected + rng.uniform(-0.4, 0.4, 100)
    upper[:3] = [np.inf, np.nan, expected[2]]
    got = predictor.predict_group_min(X, 4, use_range, upper)
    np.testing.assert_array_equal(got[2:], np.minimum(expected, upper)[2:])
    assert got[0] == expected[0] and np.isnan(got[1])
    assert np.all(fake.bounds[2:] >= table.raw_bound(upper[2:]) - 1e-7)
