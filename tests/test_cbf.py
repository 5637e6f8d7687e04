"""The visual CBF on synthetic depth images: safe, unsafe, infeasible, inf/0/NaN pixels."""

import numpy as np
import pytest
from conftest import ConstantDepthPredictor, WallPredictor

from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.safety.cbf import SEARCHES, CbfConfig, VisualCbf, barrier, min_depth

DEPTH_MAX = 10.0


def image(value, shape=(68, 120)):
    return np.full(shape, value, np.float32)


def test_min_depth_pixel_rules():
    img = image(3.0)
    img[0, 0] = np.inf
    np.testing.assert_allclose(min_depth(img, DEPTH_MAX), [3.0])  # inf means far.
    np.testing.assert_allclose(min_depth(image(np.inf), DEPTH_MAX), [DEPTH_MAX])
    img[5, 5] = 0.0
    np.testing.assert_allclose(min_depth(img, DEPTH_MAX), [0.0])  # 0 means touching.
    img = image(2.0)
    img[:10] = np.nan
    img[20, 20] = 1.5
    np.testing.assert_allclose(min_depth(img, DEPTH_MAX), [1.5])  # NaN is skipped.
    img = image(np.nan)
    img[0, :5] = 1.0
    assert np.isnan(min_depth(img, DEPTH_MAX, max_invalid_fraction=0.5)[0])  # Unusable.


def test_barrier_values():
    np.testing.assert_allclose(barrier([2.0, 0.05], [0.0, 0.0], 0.1, 1.0), [-1.9, 0.05])
    np.testing.assert_allclose(barrier([2.0], [0.5], 0.1, 1.0), [-1.4])
    assert barrier([np.nan], [0.0], 0.1, 1.0)[0] == np.inf


def wall_filter(dynamics="single", wall_x=3.0, **cfg):
    predictor = WallPredictor(wall_x)
    return VisualCbf(make_model(dynamics), predictor, CbfConfig(**cfg)), predictor


def wall_image(predictor, state):
    from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC

    return predictor.predict_depth(planar_poses_to_X_WC(np.atleast_2d(state)[:, :4]))[0]


def test_safe_nominal_passes_unchanged_with_one_prediction():
    cbf, predictor = wall_filter()
    state = np.array([0.0, 0.0, 0.0, 0.0])  # 3 m from the wall, facing it.
    r = cbf.solve(wall_image(predictor, state), [1.0, 0.0, 0.0], state)
    np.testing.assert_allclose(r.command, [1.0, 0.0, 0.0])
    assert not r.intervened and not r.infeasible and r.candidates == 1
    np.testing.assert_allclose(r.h, 0.1 - 3.0, atol=1e-5)
    np.testing.assert_allclose(r.h_next, 0.1 - 2.9, atol=1e-5)


@pytest.mark.parametrize("search", SEARCHES)
def test_unsafe_nominal_is_replaced_by_nearest_certified_candidate(search):
    cbf, predictor = wall_filter(d_c=0.1, alpha=0.5, search=search)
    state = np.array([2.8, 0.0, 0.0, 0.0])  # 0.2 m from the wall.
    u0 = np.array([1.0, 0.0, 0.0])
    r = cbf.solve(wall_image(predictor, state), u0, state)
    assert r.intervened and not r.infeasible
    assert r.h_next <= 0.5 * r.h + 1e-9
    # Check the certificate against the analytic wall, not the filter's own number.
    true_next = wall_image(predictor, cbf.model.step(state, r.command, 0.1)[0])
    assert 0.1 - true_next.min() <= 0.5 * (0.1 - 0.2) + 1e-6
    # At most 0.5 m/s is allowed here (the paper's line search offers 0.8, 0.6, ... of the
    # nominal; the boundary search finds 0.5 itself, certified at equality).
    assert r.command[0] <= 0.5 + 1e-9
    np.testing.assert_allclose(r.intervention, np.linalg.norm(r.command - u0))
    budget = cbf.config.batch_size * (1 if search == "paper" else cbf.config.max_batches)
    assert r.candidates == 1 + budget if search == "paper" else r.candidates <= 1 + budget


@pytest.mark.parametrize("search", SEARCHES)
def test_search_is_bounded_and_infeasible_falls_back_to_lowest_h_not_nominal(search):
    # Already inside the margin and every prediction is worse: nothing can be certified.
    cfg = CbfConfig(d_c=0.5, batch_size=6, max_batches=3, line_search_candidates=2, search=search)
    cbf = VisualCbf(make_model("single"), ConstantDepthPredictor(0.2), cfg)
    u0 = np.array([1.0, 0.0, 0.0])
    r = cbf.solve(image(0.3), u0, np.zeros(4))
    assert r.infeasible and r.intervened
    assert r.candidates == 1 + 6 * 3
    assert not np.allclose(r.command, u0)
    np.testing.assert_allclose(r.h_next, 0.5 - 0.2)


def test_infeasible_fallback_weighs_braking_without_line_search():
    cfg = CbfConfig(d_c=0.5, batch_size=4, max_batches=2, line_search_candidates=0, search="paper")
    cbf = VisualCbf(make_model("single"), ConstantDepthPredictor(0.2), cfg)
    r = cbf.solve(image(0.3), [1.0, 0.0, 0.0], np.zeros(4))
    assert r.infeasible and r.candidates == 1 + 8 + 1


def test_nan_image_brakes_and_flags_infeasible():
    cbf, _ = wall_filter("double")
    state = np.array([0, 0, 0, 0, 1.0, 0.0])
    r = cbf.solve(image(np.nan), [1.0, 0.0, 0.0], state)
    assert r.infeasible and r.candidates == 0
    np.testing.assert_allclose(r.command, cbf.model.brake_command(state, 0.1))


def test_nan_nominal_is_never_passed_through():
    cbf, predictor = wall_filter()
    state = np.zeros(4)
    r = cbf.solve(wall_image(predictor, state), [np.nan, 0.0, 0.0], state)
    assert r.infeasible
    np.testing.assert_allclose(r.command, np.zeros(3))


@pytest.mark.parametrize("search", SEARCHES)
def test_zero_depth_pixels_count_as_contact_and_force_backing_away(search):
    cbf, predictor = wall_filter(d_c=0.1, alpha=0.5, search=search)
    state = np.array([2.995, 0.0, 0.0, 0.0])  # 5 mm from the wall: nearer than depth_min.
    img = wall_image(predictor, state)
    assert np.all(img == 0.0)
    r = cbf.solve(img, [1.0, 0.0, 0.0], state)
    np.testing.assert_allclose(r.h, 0.1)  # h = d_c - 0.
    # Braking keeps h = d_c > alpha * d_c: only backing off by >= 4.5 cm is certified.
    assert not r.infeasible and r.command[0] < -0.45 + 1e-9


@pytest.mark.parametrize("search", SEARCHES)
def test_double_integrator_barrier_uses_speed(search):
    cbf, predictor = wall_filter("double", beta=1.0, search=search)
    state = np.array([1.0, 0.0, 0.0, 0.0, 1.5, 0.0])  # 2 m away at 1.5 m/s.
    r = cbf.solve(wall_image(predictor, state), [1.0, 0.0, 0.0], state)
    np.testing.assert_allclose(r.h, 0.1 - 2.0 + 1.5, atol=1e-5)
    assert r.intervened  # Full acceleration would raise h past alpha * h.
    # h' = -0.25 + 0.105 a <= alpha * h = -0.2 allows at most a = 0.476 m/s^2.
    assert r.command[0] <= 0.476


def test_candidate_draw_is_reproducible_per_step():
    cbf, predictor = wall_filter(line_search_candidates=0, search="paper")
    state = np.array([2.8, 0.0, 0.0, 0.0])
    img = wall_image(predictor, state)
    a = cbf.solve(img, [1.0, 0.0, 0.0], state, step_index=7).command
    b = cbf.solve(img, [1.0, 0.0, 0.0], state, step_index=7).command
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "bad",
    [
        dict(alpha=1.0),
        dict(alpha=0.0),
        dict(batch_size=0),
        dict(line_search_candidates=11),
        dict(beta=-1.0),
    ],
)
def test_bad_config_is_named(bad):
    with pytest.raises(ValueError, match=list(bad)[0]):
        CbfConfig(**bad).validate()


@pytest.mark.parametrize("search", SEARCHES)
def test_move_through_a_single_sided_wall_is_not_certified(search):
    # From behind, the analytic wall is invisible (+inf): a step through it would look safe.
    cbf, predictor = wall_filter(d_c=0.1, alpha=0.5, search=search)
    state = np.array([2.85, 0.0, 0.0, 0.0])  # 0.15 m from the wall.
    nominal = np.array([2.0, 0.0, 0.0])  # 0.2 m per step: ends up behind the wall.
    behind = cbf.model.step(state, nominal, 0.1)
    assert np.all(np.isinf(wall_image(predictor, behind[0])))
    r = cbf.solve(wall_image(predictor, state), nominal, state)
    assert r.intervened
    assert cbf.model.step(state, r.command, 0.1)[0, 0] < 3.0 - 0.1 + 1e-6


# -- tests that bite: each was written against a deliberate bug (docs/safety_filter.md) --------


class MotionPenaltyPredictor(ConstantDepthPredictor):
    """Depth shrinks with the distance moved from `origin`: braking is the least unsafe."""

    def __init__(self, value, origin):
        super().__init__(value)
        self.origin = np.asarray(origin, float)

    def predict_depth(self, X_WC):
        moved = np.linalg.norm(np.asarray(X_WC)[:, :3, 3] - self.origin, axis=1)
        out = super().predict_depth(X_WC)
        return out - moved[:, None, None].astype(np.float32)


@pytest.mark.parametrize("line_search", [0, 3])
@pytest.mark.parametrize("search", SEARCHES)
def test_infeasible_fallback_is_the_least_unsafe_and_weighs_braking(line_search, search):
    # M1: a fallback that picks the most unsafe candidate, or never weighs braking.
    cfg = CbfConfig(
        d_c=0.5, batch_size=6, max_batches=2, line_search_candidates=line_search, search=search
    )
    cbf = VisualCbf(make_model("single"), MotionPenaltyPredictor(0.3, [0.0, 0.0, 0.0]), cfg)
    r = cbf.solve(image(0.3), [1.0, 0.0, 0.0], np.zeros(4))
    assert r.infeasible
    np.testing.assert_allclose(r.command, np.zeros(3))  # Braking: every move lowers depth.
    np.testing.assert_allclose(r.h_next, 0.5 - 0.3, atol=1e-6)


@pytest.mark.parametrize("search", SEARCHES)
def test_infeasible_fallback_prefers_a_candidate_better_than_braking(search):
    # Already too close (d_c = 5 m, wall 2 m away): backing away lowers h more than braking.
    cbf, predictor = wall_filter(d_c=5.0, line_search_candidates=2, search=search)
    state = np.array([1.0, 0.0, 0.0, 0.0])
    r = cbf.solve(wall_image(predictor, state), [1.0, 0.0, 0.0], state)
    h_brake = cbf.predict_barrier(state, np.zeros((1, 3)))[0]
    assert r.infeasible and r.h_next < h_brake - 0.05
    assert cbf.model.step(state, r.command, 0.1)[0, 0] < state[0] - 0.05  # It backs away.


@pytest.mark.parametrize("search", SEARCHES)
def test_infeasible_ties_brake(search):
    # Every candidate predicts the same h: the first candidate (0.8 * u0) must not win.
    cfg = CbfConfig(d_c=0.5, batch_size=6, max_batches=2, line_search_candidates=3, search=search)
    cbf = VisualCbf(make_model("single"), ConstantDepthPredictor(0.2), cfg)
    r = cbf.solve(image(0.3), [1.0, 0.0, 0.0], np.zeros(4))
    assert r.infeasible
    np.testing.assert_allclose(r.command, np.zeros(3))


def test_candidate_draw_depends_on_the_step_index():
    # M4: a seed that ignores the step index repeats one draw every step.
    cbf, predictor = wall_filter(line_search_candidates=0, search="paper")
    state = np.array([2.8, 0.0, 0.0, 0.0])
    img = wall_image(predictor, state)
    commands = [cbf.solve(img, [1.0, 0.0, 0.0], state, step_index=k).command for k in range(4)]
    assert len({tuple(np.round(c, 9)) for c in commands}) == 4
    np.testing.assert_array_equal(
        commands[2], cbf.solve(img, [1.0, 0.0, 0.0], state, step_index=2).command
    )


class BlindPredictor(ConstantDepthPredictor):
    def __init__(self):
        super().__init__(np.inf)


@pytest.mark.parametrize("search", SEARCHES)
def test_sideways_move_out_of_view_through_a_wall_is_refused(search):
    # M3: the crossing check without its optical-axis branch. The move (0.14 m forward, 0.141 m
    # left) leaves the 90-degree image and passes the wall 0.12 m ahead, where the observed wall
    # is behind the camera (no observation cap) and the blind predictor sees nothing.
    cbf = VisualCbf(make_model("single"), BlindPredictor(), CbfConfig(search=search))
    predictor = WallPredictor(3.0)
    state = np.array([2.88, 0.0, 0.0, 0.0])
    nominal = np.array([1.4, 1.41, 0.0])
    img = wall_image(predictor, state)
    end = cbf.model.step(state, nominal, 0.1)
    assert end[0, 0] > 3.0  # Behind the wall.
    assert cbf.barrier.crosses_observed_surface(img, state, end)[0]
    r = cbf.solve(img, nominal, state)
    assert r.intervened
    assert cbf.model.step(state, r.command, 0.1)[0, 0] < 3.0 - cbf.barrier.margin + 1e-9


@pytest.mark.parametrize("search", SEARCHES)
def test_all_nan_patch_where_the_move_heads_is_an_obstacle(search):
    # M3: an all-NaN patch read as free. The wall is 2 m ahead, but nothing was measured where
    # the move heads; the blind predictor (and the observation cap) would certify it.
    cbf = VisualCbf(make_model("single"), BlindPredictor(), CbfConfig(search=search))
    state = np.array([1.0, 0.0, 0.0, 0.0])
    img = wall_image(WallPredictor(3.0), state)
    img[28:40, 54:66] = np.nan  # Around the image centre, where a forward move projects.
    end = cbf.model.step(state, [1.0, 0.0, 0.0], 0.1)
    assert cbf.barrier.crosses_observed_surface(img, state, end)[0]
    r = cbf.solve(img, [1.0, 0.0, 0.0], state)
    assert r.intervened and not np.allclose(r.command, [1.0, 0.0, 0.0])


# -- tests for the mutants mutmut found surviving (docs/safety_filter.md, mutation testing) ----


def test_min_depth_negative_pixels_batches_and_the_default_nan_limit():
    img = image(2.0)
    img[3, 3] = -0.4
    np.testing.assert_allclose(min_depth(img, DEPTH_MAX), [0.0])  # Negative is 0, not less.
    half = image(2.0)
    half[:34] = np.nan  # Exactly half NaN: still usable ("more than" half is unusable).
    np.testing.assert_allclose(min_depth(half, DEPTH_MAX), [2.0])
    half[34, 0] = np.nan
    assert np.isnan(min_depth(half, DEPTH_MAX)[0])  # Default limit: 0.5.
    batch = np.stack([image(np.nan), image(1.5)])
    out = min_depth(batch, DEPTH_MAX)
    assert np.isnan(out[0]) and out[1] == 1.5  # Each image judged on its own pixels.


def _min_depth_reference(depth, depth_max, max_invalid_fraction=0.5):
    """The pixel rules written out element by element (min_depth's earlier form)."""
    flat = np.asarray(depth, np.float64).reshape(len(depth), -1)
    invalid = np.isnan(flat)
    clean = np.where(invalid, np.inf, np.minimum(flat, depth_max))
    clean = np.where(clean < 0.0, 0.0, clean)
    result = np.minimum(clean.min(axis=1), depth_max)
    return np.where(invalid.mean(axis=1) > max_invalid_fraction, np.nan, result)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_min_depth_equals_the_pixel_rules_on_random_batches(dtype):
    """NaN, +-inf, 0 and negative pixels, all-NaN images, every NaN limit: the same numbers
    as the element-wise rules (bit for bit), in either dtype."""
    rng = np.random.default_rng(0)
    for trial in range(200):
        depth = (rng.random((int(rng.integers(1, 6)), 7, 9)) * 12 - 1).astype(dtype)
        for p, value in ((rng.random(), np.nan), (0.1, np.inf), (0.05, -np.inf), (0.05, 0.0)):
            depth[rng.random(depth.shape) < p] = value
        if trial % 7 == 0:
            depth[0] = np.nan
        limit = float(rng.choice([0.0, 0.5, 1.0]))
        np.testing.assert_array_equal(
            min_depth(depth, DEPTH_MAX, limit), _min_depth_reference(depth, DEPTH_MAX, limit)
        )


class FixedMinimum(WallPredictor):
    def __init__(self, value):
        super().__init__(3.0)
        self.value = value

    def predict_min_depth(self, X_WC, max_invalid_fraction=0.5):
        return np.full(len(X_WC), self.value) if np.ndim(self.value) == 0 else self.value


def test_predicted_minima_get_the_pixel_rules():
    state = np.array([1.0, 0.0, 0.0, 0.0])
    nxt = make_model("single").step(state, [1.0, 0.0, 0.0], 0.1)
    cbf = VisualCbf(make_model("single"), FixedMinimum(-0.5), CbfConfig())
    np.testing.assert_allclose(cbf.barrier.predict(state, nxt), [0.1])  # Negative: contact.
    cbf = VisualCbf(make_model("single"), FixedMinimum(np.array([1.0, 2.0])), CbfConfig())
    with pytest.raises(ValueError, match=r"minimum depths of shape \(2,\) for 1 poses"):
        cbf.barrier.predict(state, nxt)


def test_max_invalid_fraction_reaches_the_current_image_and_the_predictions():
    cfg = CbfConfig(max_invalid_fraction=0.2)
    state = np.array([1.0, 0.0, 0.0, 0.0])
    img = wall_image(WallPredictor(3.0), state)
    img[:20] = np.nan  # 29% NaN: unusable at 0.2, usable at the default 0.5.
    cbf, _ = wall_filter(max_invalid_fraction=0.2)
    r = cbf.solve(img, [1.0, 0.0, 0.0], state)
    assert r.fault == "current image is unusable" and r.h_next == np.inf and r.infeasible is True

    class HoledPredictor(WallPredictor):
        def predict_depth(self, X_WC):
            out = super().predict_depth(X_WC)
            out[:, :20] = np.nan
            return out

    cbf = VisualCbf(make_model("single"), HoledPredictor(3.0), cfg)
    nxt = cbf.model.step(state, [1.0, 0.0, 0.0], 0.1)
    assert cbf.barrier.predict(state, nxt)[0] == np.inf
    assert np.isfinite(
        VisualCbf(make_model("single"), HoledPredictor(3.0)).barrier.predict(state, nxt)[0]
    )


def test_normal_steps_carry_no_fault():
    cbf, predictor = wall_filter()
    for x, u0 in ((0.0, [1.0, 0.0, 0.0]), (2.8, [1.0, 0.0, 0.0]), (2.5, [0.0, 0.0, 1.0])):
        state = np.array([x, 0.0, 0.0, 0.0])
        r = cbf.solve(wall_image(predictor, state), u0, state)
        assert r.fault == ""


def test_wrong_sizes_of_nominal_and_state_are_named():
    cbf, predictor = wall_filter()
    img = wall_image(predictor, np.zeros(4))
    with pytest.raises(ValueError, match="nominal command must have 3 entries, got 2"):
        cbf.solve(img, [1.0, 0.0], np.zeros(4))
    with pytest.raises(ValueError, match="state estimate must have 4 entries, got 6"):
        cbf.solve(img, [1.0, 0.0, 0.0], np.zeros(6))


def test_nan_nominal_intervention_is_finite():
    cbf, predictor = wall_filter("double")
    state = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    r = cbf.solve(wall_image(predictor, state), [np.nan, 0.0, 0.0], state)
    np.testing.assert_allclose(r.intervention, np.linalg.norm(r.command))  # Against 0.
    assert r.intervened and np.isfinite(r.intervention) and np.linalg.norm(r.command) > 0


class StepPredictor(ConstantDepthPredictor):
    """Depth `near` for poses that moved less than `radius` from `origin`, `far` beyond."""

    def __init__(self, origin, radius, near, far):
        super().__init__(far)
        self.origin, self.radius, self.near, self.far = np.asarray(origin), radius, near, far

    def predict_depth(self, X_WC):
        moved = np.linalg.norm(np.asarray(X_WC)[:, :3, 3] - self.origin, axis=1)
        values = np.where(moved < self.radius, self.near, self.far).astype(np.float32)
        return np.broadcast_to(
            values[:, None, None], (len(X_WC),) + self.camera_config.shape
        ).copy()


def test_a_prediction_exactly_at_alpha_h_is_certified():
    # h <= alpha h_t, equality included (binary-exact numbers: d_c 1/8, depths 1/4 and 3/16;
    # the predictions stay nearer than what the current image shows, so the cap never binds).
    cfg = CbfConfig(d_c=0.125, alpha=0.5)
    cbf = VisualCbf(make_model("single"), ConstantDepthPredictor(0.1875), cfg)
    r = cbf.solve(image(0.25), np.zeros(3), np.zeros(4))
    assert not r.infeasible and not r.intervened and r.candidates == 1  # The nominal itself.
    assert r.h_next == -0.0625 == 0.5 * r.h


def test_the_first_batch_opens_with_the_line_search():
    # Only braking-like moves (< 1 cm) reach the threshold, exactly: the line search's last
    # point finds one in the first batch; Gaussian candidates (N(0, 1)) almost never would.
    cfg = CbfConfig(
        d_c=0.125,
        alpha=0.5,
        batch_size=6,
        max_batches=3,
        line_search_candidates=3,
        search="paper",
    )
    cbf = VisualCbf(make_model("single"), StepPredictor(np.zeros(3), 0.01, 0.1875, 0.1), cfg)
    r = cbf.solve(image(0.25), [1.0, 0.0, 0.0], np.zeros(4))
    assert not r.infeasible and r.candidates == 1 + 6 and r.h_next == -0.0625
    np.testing.assert_allclose(r.command, np.zeros(3))


def test_candidate_batches():
    cbf, _ = wall_filter(batch_size=4, line_search_candidates=1)
    u0, u_brake = np.array([1.0, 0.5, 0.2]), np.zeros(3)
    rng = np.random.default_rng(0)
    first = cbf.candidate_batch(rng, u0, u_brake, first=True)
    np.testing.assert_allclose(first[0], u_brake)  # One line candidate: braking itself.
    cbf, _ = wall_filter(batch_size=5, line_search_candidates=4)
    first = cbf.candidate_batch(rng, u0, u_brake, first=True)
    np.testing.assert_allclose(first[:4], [0.75 * u0, 0.5 * u0, 0.25 * u0, u_brake])
    later = cbf.candidate_batch(np.random.default_rng(1), u0, u_brake, first=False)
    np.testing.assert_allclose(
        later, cbf.model.clip_command(np.random.default_rng(1).normal(0.0, 1.0, size=(5, 3)))
    )  # No line in later batches.
    cbf, _ = wall_filter(batch_size=4000, line_search_candidates=0, candidate_std=0.1)
    draw = cbf.candidate_batch(np.random.default_rng(2), u0, u_brake, first=True)
    np.testing.assert_allclose(draw.mean(axis=0), 0.0, atol=0.01)
    np.testing.assert_allclose(draw.std(axis=0), 0.1, rtol=0.05)


def test_one_line_candidate_is_braking_and_is_not_rendered_twice():
    cfg = CbfConfig(d_c=0.5, batch_size=4, max_batches=2, line_search_candidates=1, search="paper")
    cbf = VisualCbf(make_model("single"), ConstantDepthPredictor(0.2), cfg)
    r = cbf.solve(image(0.3), [1.0, 0.0, 0.0], np.zeros(4))
    assert r.infeasible and r.candidates == 1 + 4 * 2
    np.testing.assert_allclose(r.command, np.zeros(3))


@pytest.mark.parametrize("search", SEARCHES)
def test_braking_wins_a_tie_with_an_earlier_candidate(search):
    # Braking and the far moves tie; the moves in between are worse. The tie must go to
    # braking, read at its own place in the batch (the line's last point), not to the first
    # candidate (0.8 u0). Backwards, so the observation cap stays above the predictions.
    cfg = CbfConfig(d_c=0.5, batch_size=6, max_batches=1, line_search_candidates=5, search=search)

    class TieAtRest(StepPredictor):
        def predict_depth(self, X_WC):
            out = super().predict_depth(X_WC)
            moved = np.linalg.norm(np.asarray(X_WC)[:, :3, 3], axis=1)
            out[moved < 1e-9] = 0.3  # At rest: ties with the far moves.
            return out

    cbf = VisualCbf(make_model("single"), TieAtRest(np.zeros(3), 0.07, 0.2, 0.3), cfg)
    u0 = np.array([-1.0, 0.0, 0.0])
    h = cbf.predict_barrier(np.zeros(4), [0.8 * u0, 0.2 * u0, np.zeros(3)], image(0.3))
    np.testing.assert_allclose(h, [0.2, 0.3, 0.2], atol=1e-6)  # The tie, and a worse move.
    r = cbf.solve(image(0.3), u0, np.zeros(4))
    assert r.infeasible
    np.testing.assert_allclose(r.command, np.zeros(3))
    np.testing.assert_allclose(r.h_next, 0.5 - 0.3, atol=1e-6)


def test_a_brake_that_is_not_finite_or_raises_becomes_zero():
    from nerfcbf_drake.robots.dynamics import SingleIntegratorModel

    class NanBrake(SingleIntegratorModel):
        def brake_command(self, state, dt):
            return np.full(3, np.nan)

    class RaisingBrake(SingleIntegratorModel):
        def brake_command(self, state, dt):
            raise ValueError("no brake")

    for model in (NanBrake(), RaisingBrake()):
        cbf = VisualCbf(model, WallPredictor(3.0), CbfConfig())
        np.testing.assert_array_equal(cbf.brake(np.zeros(4)), np.zeros(3))
        r = cbf.solve(image(np.nan), [1.0, 0.0, 0.0], np.zeros(4))
        np.testing.assert_array_equal(r.command, np.zeros(3))


def test_observed_points_are_the_nearest_pixel_of_each_tile():
    cbf, _ = wall_filter()
    rng = np.random.default_rng(5)
    depth = rng.uniform(1.0, 5.0, (68, 120)).astype(np.float32)
    depth[8:12, 20:24] = np.inf  # A tile with nothing in range gives no point.
    depth[0, 0] = np.nan
    points = cbf.barrier.observed_points_C(depth)
    cam = cbf.barrier.camera
    assert len(points) == 17 * 30 - 1
    u = points[:, 0] / points[:, 2] * cam.fx + cam.cx - 0.5
    v = points[:, 1] / points[:, 2] * cam.fy + cam.cy - 0.5
    np.testing.assert_allclose(u, np.round(u), atol=1e-6)  # Pixel centres...
    np.testing.assert_allclose(v, np.round(v), atol=1e-6)
    u, v = np.round(u).astype(int), np.round(v).astype(int)
    np.testing.assert_allclose(points[:, 2], depth[v, u], rtol=1e-6)  # ...at their depth...
    tiles = np.where(np.isfinite(depth), depth, np.inf).reshape(17, 4, 30, 4).min(axis=(1, 3))
    np.testing.assert_allclose(points[:, 2], tiles[v // 4, u // 4], rtol=1e-6)  # ...the tile's min.
    contact = image(0.0)
    np.testing.assert_allclose(cbf.barrier.observed_points_C(contact)[:, 2], cam.depth_min)


def test_observed_points_leaving_the_view_vertically_give_no_bound():
    cbf, _ = wall_filter()
    depth = image(np.inf)
    depth[0, 56:64] = 0.5  # Something at the top edge, 0.5 m ahead.
    state = np.zeros(4)
    nxt = cbf.model.step(state, [[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]], 0.1)
    bound = cbf.barrier.observed_min_depth_bound(depth, state, nxt)
    assert bound[0] == np.inf  # 0.2 m closer it lies above the image.
    np.testing.assert_allclose(bound[1], 0.5)  # Not moving: still in view.


def test_a_crossing_candidate_is_refused_without_a_fault():
    cbf, predictor = wall_filter()
    state = np.array([2.85, 0.0, 0.0, 0.0])
    r = cbf.solve(wall_image(predictor, state), [2.0, 0.0, 0.0], state)
    assert r.intervened and r.fault == "" and not r.infeasible


def test_nan_patch_check_looks_where_each_move_heads():
    # A 5x5 block of NaN pixels exactly where a move heads is an obstacle; measured pixels
    # elsewhere are not. The wall is 2 m away, so only the NaN rule can refuse these moves.
    cbf = VisualCbf(make_model("single"), BlindPredictor(), CbfConfig())
    state = np.array([1.0, 0.0, 0.0, 0.0])
    img = wall_image(WallPredictor(3.0), state)
    img[31:36, 57:62] = np.nan  # The 5x5 patch around the centre pixel (59, 33).
    img[31:36, 93:98] = np.nan  # And around pixel (95, 33), right of centre.
    moves = np.array(
        [
            [1.0, 0.0, 0.0],  # straight ahead: into the centre patch;
            [1.0, -0.59, 0.0],  # forward-right: x_n = 0.59, pixel u = 95;
            [1.0, 0.59, 0.0],  # forward-left: pixel u = 24, measured;
            [-1.0, 0.0, 0.0],  # backing away: not ahead, not checked;
            [1.0, -0.3, 0.0],
        ]
    )  # forward-right to pixel u = 77, measured.
    nxt = cbf.model.step(state, moves, 0.1)
    np.testing.assert_array_equal(
        cbf.barrier.crosses_observed_surface(img, state, nxt), [True, True, False, False, False]
    )
    img[30, 59] = np.nan  # NaN just outside the 5x5 patch does not matter; one measured pixel
    for corner in ((35, 61), (31, 57)):  # inside it (its last or first row and column) does.
        holed = img.copy()
        holed[corner] = 2.0
        assert not cbf.barrier.crosses_observed_surface(holed, state, nxt[:1])[0]
    # An unusable image (all NaN) shows nothing to advance towards: every advancing move, in
    # view or not (the last one leaves the image sideways).
    moves = np.vstack([moves, [0.5, -0.6, 0.0]])
    nxt = cbf.model.step(state, moves, 0.1)
    np.testing.assert_array_equal(
        cbf.barrier.crosses_observed_surface(image(np.nan), state, nxt),
        [True, True, True, False, True, True],
    )


def test_a_large_margin_still_lets_a_move_towards_a_far_wall_pass():
    cbf = VisualCbf(make_model("single"), BlindPredictor(), CbfConfig(d_c=0.45))
    state = np.array([1.0, 0.0, 0.0, 0.0])  # 2 m from the wall.
    nxt = cbf.model.step(state, [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], 0.1)
    crosses = cbf.barrier.crosses_observed_surface(
        wall_image(WallPredictor(3.0), state), state, nxt
    )
    np.testing.assert_array_equal(crosses, [False, False])
    state = np.array([2.4, 0.0, 0.0, 0.0])  # 0.6 m: 0.2 m + 0.45 m would reach it.
    nxt = cbf.model.step(state, [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], 0.1)
    crosses = cbf.barrier.crosses_observed_surface(
        wall_image(WallPredictor(3.0), state), state, nxt
    )
    np.testing.assert_array_equal(crosses, [False, True])


def test_another_barrier_plugs_into_the_search():
    # The search only needs current() and predict(); a barrier's NaN predictions are +inf
    # (never certified) and the step brakes without a fault.
    from nerfcbf_drake.safety.barrier import Barrier
    from nerfcbf_drake.safety.search import CandidateSearch

    class NanBarrier(Barrier):
        def current(self, depth, state):
            return -1.0, 2.0

        def predict(self, state, next_states, depth_now=None):
            return np.full(len(next_states), np.nan)

    search = CandidateSearch(make_model("single"), NanBarrier(), CbfConfig())
    r = search.solve(None, [1.0, 0.0, 0.0], np.zeros(4))
    assert r.infeasible and r.fault == "" and r.h_next == np.inf and r.min_depth == 2.0
    np.testing.assert_array_equal(r.command, np.zeros(3))


class MarginPredictor(ConstantDepthPredictor):
    """A map-like predictor: the same depth everywhere with its margin already taken off."""

    def __init__(self, value, margin):
        super().__init__(value)
        self.margin = margin


@pytest.mark.parametrize("dynamics", ["single", "double"])
def test_robust_reference_counts_a_maps_margin_once_and_stays_safe(dynamics):
    """Observed 0.30 m (h = -0.2 at d_c 0.1); the map predicts 0.15 m everywhere after its
    15 cm margin (h_pred = -0.05, standing still included). Against the observed h the
    condition needs h_pred <= -0.1: nothing passes, the robot is frozen for good. With the
    robust reference it needs h_pred <= alpha * h_pred(here) = -0.025: the nominal passes.
    A prediction that is unsafe here (h_pred > 0) gives the reference 0: still refused."""
    cfg = CbfConfig(d_c=0.1, alpha=0.5, beta=0.0)
    state = np.zeros(make_model(dynamics).state_size)
    u0 = np.zeros(3)
    robust = VisualCbf(make_model(dynamics), MarginPredictor(0.15, 0.15), cfg)
    r = robust.solve(image(0.3), u0, state)
    assert not r.infeasible and not r.intervened and r.candidates == 2  # here + the nominal.
    np.testing.assert_allclose([r.h, r.h_next], [-0.2, -0.05], atol=1e-6)
    for cbf in (
        VisualCbf(make_model(dynamics), ConstantDepthPredictor(0.15), cfg),  # No margin.
        VisualCbf(
            make_model(dynamics),
            MarginPredictor(0.15, 0.15),
            CbfConfig(d_c=0.1, alpha=0.5, beta=0.0, robust_reference=False),
        ),
    ):
        assert cbf.solve(image(0.3), u0, state).infeasible  # The paper's condition.
    unsafe_here = VisualCbf(make_model(dynamics), MarginPredictor(0.05, 0.2), cfg)
    r = unsafe_here.solve(image(0.3), u0, state)
    assert r.infeasible and r.h_next > 0.0
