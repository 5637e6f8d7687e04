"""Late and dropped depth frames: the filter places an old image from where it was taken, and
the state at a frame's tick is looked up (`frame_state`); SLAM tracking at the frame's time is
tested in tests/test_tracking_health.py (it needs the box map)."""

import numpy as np
import pytest
from conftest import WallPredictor
from pydrake.systems.analysis import Simulator
from test_filter_guards import WALL_X, BlindPredictor

from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.safety.cbf import CbfConfig, VisualCbf
from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
from nerfcbf_drake.sensing.frame_state import FrameStateHistory
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S

DT = CONTROL_PERIOD_S


def wall_image(state):
    return WallPredictor(WALL_X).predict_depth(planar_poses_to_X_WC(np.atleast_2d(state)))[0]


def test_a_late_image_is_placed_from_where_it_was_taken():
    """The robot moved 0.3 m towards the wall since its frame: placed from the current state
    the old image's wall is 0.3 m too far (the cap too optimistic by the motion); from the
    frame's state the cap is the true distance after the move."""
    cbf = VisualCbf(make_model("single"), BlindPredictor(), CbfConfig())
    state = np.array([WALL_X - 1.0, 0.0, 0.0, 0.0])
    frame_state = state - [0.3, 0.0, 0.0, 0.0]
    old_image = wall_image(frame_state)  # Shows the wall 1.3 m away.
    move = np.array([[0.5, 0.0, 0.0]])  # 5 cm towards the wall: truly 0.95 m after.
    from nerfcbf_drake.safety.barrier import OBSERVATION_SLACK

    d_c = cbf.config.d_c
    stale = cbf.predict_barrier(state, move, old_image)
    np.testing.assert_allclose(stale, d_c - (1.25 + OBSERVATION_SLACK), atol=1e-6)
    placed = cbf.predict_barrier(state, move, old_image, frame_state=frame_state)
    np.testing.assert_allclose(placed, d_c - (0.95 + OBSERVATION_SLACK), atol=1e-6)
    # The same frame when it is current: frame_state = state changes nothing.
    np.testing.assert_array_equal(
        cbf.predict_barrier(state, move, wall_image(state)),
        cbf.predict_barrier(state, move, wall_image(state), frame_state=state),
    )


def test_a_late_image_stops_the_blind_filter_short_of_the_wall():
    """Closed loop, blind foresight, the image 2 ticks late: read as current the old wall
    lets the body reach it; from the frame's state the filter stops in time."""
    model = make_model("single")
    cbf = VisualCbf(model, BlindPredictor(), CbfConfig())

    def run(use_frame_state, latency=2, steps=40):
        states = [np.array([WALL_X - 1.0, 0.0, 0.0, 0.0])]
        for k in range(steps):
            j = max(k - latency, 0)
            r = cbf.solve(
                wall_image(states[j]),
                [1.0, 0.0, 0.0],
                states[-1],
                step_index=k,
                frame_state=states[j] if use_frame_state else None,
            )
            states.append(model.step(states[-1], r.command[None], DT)[0])
        return WALL_X - np.array(states)[:, 0]

    assert run(False).min() < cbf.config.d_c - 0.05  # Read as current: far inside d_c.
    distance = run(True)
    # d_c to 0.1 mm: the crossing check bounds the advance along the camera's axis; riding
    # that bound, the boundary search strafes with the camera turned by 0.01 rad, and the
    # distance square to the wall dips 10 um below d_c (the paper search stays above it).
    assert distance.min() > cbf.config.d_c - 1e-4
    assert distance[-1] < 0.3  # It still drove up to the wall.


def test_frame_state_nan_brakes_and_flags():
    cbf = VisualCbf(make_model("single"), BlindPredictor(), CbfConfig())
    state = np.array([WALL_X - 1.0, 0.0, 0.0, 0.0])
    r = cbf.solve(wall_image(state), [1.0, 0.0, 0.0], state, frame_state=[np.nan] * 4)
    assert r.fault == "frame state estimate is not finite" and r.infeasible
    np.testing.assert_allclose(r.command, cbf.brake(state))


def test_frame_state_history_looks_up_the_frames_tick():
    system = FrameStateHistory(2, max_ticks=3)
    context = system.CreateDefaultContext()
    simulator = Simulator(system, context)
    state_port, time_port = system.GetInputPort("state"), system.GetInputPort("frame_time")
    out = system.GetOutputPort("frame_state")
    time_port.FixValue(context, [-np.inf])
    state_port.FixValue(context, [0.0, 0.0])
    simulator.AdvanceTo(FILTER_OFFSET_S)
    np.testing.assert_array_equal(out.Eval(context), [0.0, 0.0])  # No frame, no history.
    for k in range(6):  # Each tick's state, remembered after the filter's read.
        state_port.FixValue(context, [k, 10.0 * k])
        simulator.AdvanceTo(k * DT + 2 * FILTER_OFFSET_S)
    state_port.FixValue(context, [6.0, 60.0])
    simulator.AdvanceTo(6 * DT + FILTER_OFFSET_S)  # Tick 6's read: ticks 3..5 remembered.
    time_port.FixValue(context, [6 * DT])
    np.testing.assert_array_equal(out.Eval(context), [6.0, 60.0])  # Current: pass-through.
    time_port.FixValue(context, [4 * DT])
    np.testing.assert_array_equal(out.Eval(context), [4.0, 40.0])
    time_port.FixValue(context, [0.0])  # Older than the history: the oldest kept.
    np.testing.assert_array_equal(out.Eval(context), [3.0, 30.0])
    with pytest.raises(ValueError, match="max_ticks"):
        FrameStateHistory(2, max_ticks=0)
