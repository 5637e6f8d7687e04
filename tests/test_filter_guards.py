"""The filter's own guards (faults and bad input are never unsafe), with synthetic predictors.

Each safety defect found on the old filter has a regression test here that failed on it: a blind
(+inf) prediction certified up to the wall, a map hole/near-clip render certified through it,
the infeasible fallback driving on when every candidate ties, a negative or NaN d_c accepted,
malformed images and predictor outputs read silently, a NaN velocity giving a NaN brake.
"""

import logging
import time

import numpy as np
import pytest
from conftest import ConstantDepthPredictor, WallPredictor
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.safety.cbf import SEARCHES, CbfConfig, VisualCbf
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES, VisualCbfFilter
from nerfcbf_drake.safety.predictors import ObservationPredictor
from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S

WALL_X = 3.0
DT = CONTROL_PERIOD_S


class BlindPredictor(ObservationPredictor):
    """Sees nothing anywhere (+inf): an unmapped region, a map hole, a blinded renderer."""

    def __init__(self):
        self.camera_config = WallPredictor(WALL_X).camera_config

    def predict_depth(self, X_WC):
        return np.full((len(X_WC),) + self.camera_config.shape, np.inf, np.float32)


class HoleNearWallPredictor(WallPredictor):
    """The analytic wall, except that a camera within `hole` of it renders nothing (+inf): the
    renderer's near clip swallowing the wall, or a hole in a map right at its surface."""

    def __init__(self, hole=0.01):
        super().__init__(WALL_X)
        self.hole = hole

    def predict_depth(self, X_WC):
        out = super().predict_depth(X_WC)
        near = (WALL_X - np.asarray(X_WC)[:, 0, 3]) < self.hole
        out[near] = np.inf
        return out


class OneImagePredictor(WallPredictor):
    """A broken predictor: one image (of the first pose), whatever the number of poses."""

    def predict_depth(self, X_WC):
        return super().predict_depth(np.asarray(X_WC)[:1])


class RaisingPredictor(WallPredictor):
    def predict_depth(self, X_WC):
        raise RuntimeError("renderer lost its context")


class SlowPredictor(WallPredictor):
    def __init__(self, seconds):
        super().__init__(WALL_X)
        self.seconds = seconds

    def predict_depth(self, X_WC):
        time.sleep(self.seconds)
        return super().predict_depth(X_WC)


def sensor(state):
    """The true depth image at `state` (the analytic wall)."""
    return WallPredictor(WALL_X).predict_depth(planar_poses_to_X_WC(np.atleast_2d(state)[:, :4]))[0]


def drive(cbf, state, u0, steps):
    """Closed loop with the true wall as the sensor, each step warm-started from the last
    command as the filter system does; returns the states visited."""
    states, warm = [np.asarray(state, float)], None
    for k in range(steps):
        r = cbf.solve(sensor(states[-1]), u0, states[-1], step_index=k, warm_start=warm)
        assert np.all(np.isfinite(r.command))
        warm = r.command if r.candidates > 0 else None
        states.append(cbf.model.step(states[-1], r.command[None], DT)[0])
    return np.array(states)


# -- the five safety defects -----------------------------------------------------------------


@pytest.mark.parametrize("search", SEARCHES)
def test_blind_prediction_never_lets_the_body_reach_an_observed_wall(search):
    # Old filter: every move short of the observed surface was certified; the body hit the wall.
    cbf = VisualCbf(make_model("single"), BlindPredictor(), CbfConfig(search=search))
    states = drive(cbf, [WALL_X - 1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 30)
    distance = WALL_X - states[:, 0]
    assert distance.min() > max(cbf.config.d_c, BODY_RADIUS) - 1e-9  # Never within d_c.
    assert distance[-1] < 0.25  # It still drove up to the wall (the filter is not just stuck).


@pytest.mark.parametrize("search", SEARCHES)
def test_blind_prediction_with_inertia_brakes_in_time(search):
    # The double integrator cannot stop within one step: a one-step crossing check alone let it
    # reach the wall at 1.9 m/s and go through. The observed wall caps the blind prediction.
    cbf = VisualCbf(make_model("double"), BlindPredictor(), CbfConfig(search=search))
    states = drive(cbf, [WALL_X - 2.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 50)
    distance = WALL_X - states[:, 0]
    assert distance.min() > BODY_RADIUS
    # Like a correct prediction, less the observation slack: depth - beta * speed stays above
    # d_c - slack, up to the discrete-time overshoot of alpha.
    from nerfcbf_drake.safety.barrier import OBSERVATION_SLACK

    speed = np.linalg.norm(states[:, 4:6], axis=1)
    assert np.all(distance - cbf.config.beta * speed > cbf.config.d_c - OBSERVATION_SLACK - 0.02)


def test_observed_bound_is_the_reprojected_wall():
    cbf = VisualCbf(make_model("single"), WallPredictor(WALL_X), CbfConfig())
    state = np.array([WALL_X - 1.0, 0.0, 0.0, 0.0])  # Facing the wall head-on: depth 1 m.
    moves = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    next_states = cbf.model.step(state, moves, DT)
    bound = cbf.barrier.observed_min_depth_bound(sensor(state), state, next_states)
    np.testing.assert_allclose(bound[:3], [0.9, 1.0, 1.1], atol=1e-6)
    # Turned by 0.2 rad the nearest seen point is no longer straight ahead: its z-depth is
    # cos(0.2) * its range, still a valid cap on the true minimum depth.
    truth = WallPredictor(WALL_X).predict_min_depth(planar_poses_to_X_WC(next_states))
    assert np.all(truth <= bound + 1e-6)
    assert bound[3] < truth[3] + 0.02
    empty = np.full((68, 120), np.inf, np.float32)  # Nothing seen: no cap.
    assert np.all(np.isinf(cbf.barrier.observed_min_depth_bound(empty, state, next_states)))


@pytest.mark.parametrize("search", SEARCHES)
def test_a_move_into_a_near_clip_hole_is_never_certified(search):
    # The Dubins case: 0.117 m from the wall at 30 degrees, the move ends the camera 4 mm from the
    # wall, where the predictor renders nothing. Old filter: the move (0.130 m) was shorter than
    # the observed range (0.133 m), its empty image gave h = -9.9 and it was certified.
    model = make_model("dubins")
    cbf = VisualCbf(model, HoleNearWallPredictor(hole=0.01), CbfConfig(search=search))
    yaw = np.deg2rad(30.0)
    state = np.array([WALL_X - 0.135 * np.cos(yaw), 0.0, 0.0, yaw])
    u0 = np.array([1.30, 0.0])
    assert WALL_X - model.step(state, u0, DT)[0, 0] < 0.01  # The nominal ends in the hole.
    r = cbf.solve(sensor(state), u0, state)
    assert r.intervened
    end = model.step(state, r.command, DT)[0]
    assert WALL_X - end[0] > BODY_RADIUS
    states = drive(cbf, state, u0, 20)
    assert (WALL_X - states[:, 0]).min() > BODY_RADIUS


@pytest.mark.parametrize("dynamics", ["single", "double"])
@pytest.mark.parametrize("search", SEARCHES)
def test_infeasible_ties_brake_instead_of_driving_on(dynamics, search):
    # A predictor that gives every candidate the same h (all zeros: "touching everywhere").
    # Old filter: the first candidate won, 0.8 * u0, every step, into the wall.
    model = make_model(dynamics)
    cbf = VisualCbf(model, ConstantDepthPredictor(0.0), CbfConfig(search=search))
    state = np.zeros(model.state_size)
    state[0] = WALL_X - 0.5
    if dynamics == "double":
        state[4] = 1.0
    r = cbf.solve(sensor(state), [1.0, 0.0, 0.0], state)
    assert r.infeasible
    np.testing.assert_allclose(r.command, model.brake_command(state, DT))
    np.testing.assert_allclose(
        r.h_next,
        cbf.config.d_c
        + (1.0 if dynamics == "double" else 0)
        * np.linalg.norm(model.step(state, r.command, DT)[0, 4:6]),
    )


@pytest.mark.parametrize(
    "bad",
    [
        dict(d_c=-0.5),
        dict(d_c=np.nan),
        dict(d_c=10.0),
        dict(d_c=25.0),
        dict(beta=np.nan),
        dict(beta=-1.0),
        dict(alpha=np.nan),
        dict(candidate_std=np.inf),
        dict(seed=-1),
        dict(step_budget_ms=0.0),
        dict(step_budget_ms=np.nan),
        dict(batch_size=2.5),
    ],
)
def test_bad_numbers_are_refused_before_any_step(bad):
    # Old filter: d_c = -0.5, NaN d_c, d_c >= depth_max and NaN beta were accepted.
    with pytest.raises(ValueError, match=list(bad)[0]):
        VisualCbf(make_model("single"), WallPredictor(WALL_X), CbfConfig(**bad))


def test_config_validation_helpers():
    camera = WallPredictor(WALL_X).camera_config
    CbfConfig(d_c=0.0).validate_for_camera(camera)
    CbfConfig(d_c=-30.0).validate()  # The density CBF's d_c is 1/m and negative.
    with pytest.raises(ValueError, match=r"d_c must be below the camera's depth_max \(10.0 m\)"):
        CbfConfig(d_c=10.0).validate_for_camera(camera)
    with pytest.raises(ValueError, match="d_c must be non-negative"):
        CbfConfig(d_c=-30.0).validate_for_camera()


@pytest.mark.parametrize(
    "image, message",
    [
        (
            np.full((680, 1200), 0.05, np.float32),
            "depth image is 1200x680 but the predictor renders 120x68",
        ),
        (np.full((68, 120, 1), 0.05, np.float32), r"shape \(68, 120, 1\)"),
        (np.full((68, 120), 50, np.uint16), "dtype uint16"),
    ],
)
def test_malformed_current_image_is_refused(image, message):
    # Old VisualCbf.solve: a 1200x680 image passed the 2 m/s nominal 5 cm from a wall, a
    # (68, 120, 1) image was read as 68 images, uint16 millimetres as metres.
    cbf = VisualCbf(make_model("single"), WallPredictor(WALL_X), CbfConfig())
    with pytest.raises(ValueError, match=message):
        cbf.solve(image, [2.0, 0.0, 0.0], np.array([WALL_X - 0.05, 0, 0, 0]))


def test_one_image_for_many_poses_is_not_broadcast(caplog):
    # Old filter: the one image was broadcast to every candidate and certified a random one.
    cbf = VisualCbf(make_model("single"), OneImagePredictor(WALL_X), CbfConfig())
    state = np.array([WALL_X - 0.2, 0.0, 0.0, 0.0])
    with caplog.at_level(logging.WARNING):
        r = cbf.solve(sensor(state), [1.0, 0.0, 0.0], state)
    assert r.infeasible and "prediction failed" in r.fault and "expected (10, 68, 120)" in r.fault
    np.testing.assert_allclose(r.command, np.zeros(3))
    assert "braking" in caplog.text


def test_nan_velocity_brakes_with_a_finite_command():
    # Old filter: the double integrator's brake was computed from the NaN velocity: NaN.
    model = make_model("double")
    cbf = VisualCbf(model, WallPredictor(WALL_X), CbfConfig())
    state = np.array([1.0, 0.0, 0.0, 0.0, np.nan, 0.0])
    r = cbf.solve(sensor(state), [1.0, 0.0, 0.0], state)
    assert np.all(np.isfinite(r.command)) and r.infeasible and "not finite" in r.fault
    np.testing.assert_array_equal(r.command, np.zeros(3))
    np.testing.assert_array_equal(model.brake_command(state, DT), np.zeros(3))


# -- faults: brake, flag, log, go on -----------------------------------------------------------


def test_nan_position_brakes_and_flags():
    cbf = VisualCbf(make_model("single"), WallPredictor(WALL_X), CbfConfig())
    r = cbf.solve(sensor(np.zeros(4)), [1.0, 0.0, 0.0], np.array([np.nan, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(r.command, np.zeros(3))
    assert r.infeasible and r.fault == "state estimate is not finite" and r.candidates == 0


def test_nan_output_of_the_predictor_brakes():
    cbf = VisualCbf(make_model("single"), ConstantDepthPredictor(np.nan), CbfConfig())
    state = np.array([WALL_X - 1.0, 0.0, 0.0, 0.0])
    r = cbf.solve(sensor(state), [1.0, 0.0, 0.0], state)
    assert r.infeasible and r.h_next == np.inf
    np.testing.assert_array_equal(r.command, np.zeros(3))


def test_infinite_predicted_minima_count_as_depth_max():
    class InfiniteMinimum(WallPredictor):
        def predict_min_depth(self, X_WC, max_invalid_fraction=0.5):
            return np.full(len(X_WC), np.inf)

    cbf = VisualCbf(make_model("single"), InfiniteMinimum(WALL_X), CbfConfig())
    state = np.array([WALL_X - 2.0, 0.0, 0.0, 0.0])
    nxt = cbf.model.step(state, [1.0, 0.0, 0.0], DT)
    np.testing.assert_allclose(cbf.barrier.predict(state, nxt), [0.1 - 10.0])  # Not -inf.
    # With the current image, the observed wall 1.9 m ahead of the next pose caps it.
    from nerfcbf_drake.safety.barrier import OBSERVATION_SLACK

    r = cbf.solve(sensor(state), [1.0, 0.0, 0.0], state)
    np.testing.assert_allclose(r.h_next, 0.1 - 1.9 - OBSERVATION_SLACK, atol=1e-6)


def test_a_step_over_its_time_budget_brakes(caplog):
    cbf = VisualCbf(make_model("single"), SlowPredictor(0.03), CbfConfig(step_budget_ms=10.0))
    state = np.array([WALL_X - 2.0, 0.0, 0.0, 0.0])  # The nominal is safe, but late.
    with caplog.at_level(logging.WARNING):
        r = cbf.solve(sensor(state), [1.0, 0.0, 0.0], state, step_index=4)
    np.testing.assert_array_equal(r.command, np.zeros(3))
    assert r.infeasible and "over its budget of 10 ms" in r.fault
    assert "step 4" in caplog.text and "budget" in caplog.text
    # The default budget never trips on a normal step.
    assert (
        not VisualCbf(make_model("single"), WallPredictor(WALL_X))
        .solve(sensor(state), [1.0, 0.0, 0.0], state)
        .infeasible
    )


def test_nan_nominal_counts_as_intervened():
    cbf = VisualCbf(make_model("single"), WallPredictor(WALL_X), CbfConfig())
    r = cbf.solve(sensor(np.zeros(4)), [np.nan, 0.0, 0.0], np.zeros(4))
    assert r.intervened and r.infeasible and r.fault == "nominal command is not finite"


def test_a_raising_predictor_brakes_flags_and_the_simulation_goes_on(caplog):
    system = VisualCbfFilter(make_model("single"), RaisingPredictor(WALL_X), CbfConfig())
    context = system.CreateDefaultContext()
    depth = sensor(np.zeros(4))
    image = ImageDepth32F(depth.shape[1], depth.shape[0])
    image.mutable_data[:] = depth[:, :, None]
    system.GetInputPort("depth_image").FixValue(context, AbstractValue.Make(image))
    system.GetInputPort("nominal_command").FixValue(context, np.array([1.0, 0.0, 0.0]))
    system.GetInputPort("state_estimate").FixValue(context, np.zeros(4))
    with caplog.at_level(logging.WARNING):
        Simulator(system, context).AdvanceTo(FILTER_OFFSET_S + 3 * DT + 1e-4)  # Four ticks.
    d = dict(zip(DIAGNOSTIC_NAMES, system.GetOutputPort("diagnostics").Eval(context)))
    np.testing.assert_array_equal(system.GetOutputPort("command").Eval(context), np.zeros(3))
    assert d["fault"] == 1.0 and d["infeasible"] == 1.0 and d["intervened"] == 1.0
    # Logged when it starts, not on each of the four ticks (search.FaultLog): a lasting fault
    # is said once a spell; each tick's diagnostics flag it.
    assert caplog.text.count("prediction failed (RuntimeError: renderer lost its context)") == 1
    assert "step 0: prediction failed" in caplog.text
