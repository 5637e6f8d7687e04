"""The boundary search: near-optimal on analytic walls, smooth, deterministic, warm-started.

The least certified change is known in closed form for a single integrator and a planar wall:
the barrier's condition d_c - D' <= alpha (d_c - D) allows an approach of (1 - alpha)(D - d_c)
per step, so facing the wall at distance D the fastest certified forward speed is
v* = (1 - alpha)(D - d_c) / dt, and a sideways component along the wall costs nothing.
"""

import numpy as np
import pytest
from conftest import WallPredictor
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.evaluation.intervention import chatter_summary, command_chatter
from nerfcbf_drake.evaluation.optimality import least_certified_change
from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.safety.cbf import CbfConfig, VisualCbf
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES, VisualCbfFilter
from nerfcbf_drake.safety.rig_barrier import RigVisualCbf
from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
from nerfcbf_drake.sensing.rig import make_rig
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S

WALL_X = 3.0
DT = CONTROL_PERIOD_S
D_C, ALPHA = 0.1, 0.5


def image(predictor, state):
    return predictor.predict_depth(planar_poses_to_X_WC(np.atleast_2d(state)[:, :4]))[0]


def front(dynamics="single", **cfg):
    predictor = WallPredictor(WALL_X)
    return VisualCbf(make_model(dynamics), predictor, CbfConfig(**cfg)), predictor


def v_star(distance):
    return (1.0 - ALPHA) * (distance - D_C) / DT


@pytest.mark.parametrize("u0", [[1.0, 0.0, 0.0], [1.0, 0.5, 0.0], [0.8, -0.4, 0.0]])
def test_at_a_wall_the_least_certified_change_is_found(u0):
    """Facing the wall 0.2 m away: v* = 0.5 m/s, the sideways and yaw parts kept."""
    cbf, predictor = front()
    state = np.array([WALL_X - 0.2, 0.0, 0.0, 0.0])
    r = cbf.solve(image(predictor, state), u0, state)
    best = np.array([v_star(0.2), u0[1], u0[2]])
    assert not r.infeasible and r.h_next <= ALPHA * r.h + 1e-12
    scale = np.linalg.norm(u0)
    assert r.intervention <= np.linalg.norm(best - u0) + 0.01 * scale
    np.testing.assert_allclose(r.command, best, atol=0.02)
    # Against the true wall, not the filter's own number.
    true_next = image(predictor, cbf.model.step(state, r.command, DT)[0])
    assert D_C - true_next.min() <= ALPHA * (D_C - 0.2) + 1e-6


def test_the_paper_search_is_far_from_it_there():
    """The paper's line offers 0.8, 0.6, ... of the nominal: 0.4 m/s where 0.5 is certified
    (and moving along the wall, the line shrinks the sideways part too)."""
    cbf, predictor = front(search="paper")
    state = np.array([WALL_X - 0.2, 0.0, 0.0, 0.0])
    r = cbf.solve(image(predictor, state), [1.0, 0.5, 0.0], state)
    assert r.intervention > np.linalg.norm([1.0 - v_star(0.2), 0.0]) + 0.1


def test_along_a_wall_on_the_side_the_rig_keeps_the_motion_along_it():
    """Reversing along a wall on the robot's right while drifting towards it, default rig.
    The least certified change keeps the reverse speed and cuts the drift to
    v* = (1 - alpha)(D - d_c) / dt (range is d_c's metric with a rig); the paper's line
    shrinks both. (Reversing faster, the crossing check refuses the move outright: the wall
    lies at the back camera's image edge, at z-depth D, and the move advances along that
    camera's axis by more than D - max(d_c, body radius).)"""
    rig = make_rig("ring4-tall")
    model = make_model("single")
    predictor = WallPredictor(WALL_X, rig.camera)
    cbf = RigVisualCbf(model, predictor, rig, CbfConfig())
    distance = 0.14
    state = np.array([WALL_X - distance, 0.0, 0.0, np.pi / 2])  # The wall on the right.
    depth = predictor.predict_depth(rig.X_WC(state[None])[0])
    u0 = np.array([-0.3, -0.31, 0.0])
    r = cbf.solve(depth, u0, state)
    best = np.array([-0.3, -v_star(distance), 0.0])
    assert not r.infeasible
    assert r.intervention <= np.linalg.norm(best - u0) + 0.01 * np.linalg.norm(u0)
    np.testing.assert_allclose(r.command, best, atol=0.02)
    paper = RigVisualCbf(model, predictor, rig, CbfConfig(search="paper")).solve(depth, u0, state)
    assert paper.intervention > r.intervention + 0.05


def drive(cbf, predictor, state, u0, steps):
    """Closed loop on the true wall, warm-started as the filter system does."""
    commands, states, warm = [], [np.asarray(state, float)], None
    for k in range(steps):
        r = cbf.solve(image(predictor, states[-1]), u0, states[-1], step_index=k, warm_start=warm)
        warm = r.command
        commands.append(r.command)
        states.append(cbf.model.step(states[-1], r.command, DT)[0])
    return np.array(commands), np.array(states)


@pytest.mark.parametrize(
    "dynamics, u0", [("single", [1.0, 0.3, 0.0]), ("single", [1.0, 0.0, 0.0]), ("dubins", [1, 0])]
)
def test_a_held_nominal_in_a_fixed_scene_settles_on_one_command(dynamics, u0):
    """Driven at the wall with the nominal held, the command converges and stops changing;
    the robot ends at d_c, not short of it."""
    cbf, predictor = front(dynamics)
    start = np.zeros(cbf.model.state_size)
    start[0] = WALL_X - 1.0
    commands, states = drive(cbf, predictor, start, np.array(u0, float), 40)
    change = np.linalg.norm(np.diff(commands, axis=0), axis=1)
    assert change[-10:].max() < 1e-3
    assert WALL_X - states[:, 0].max() > D_C - 1e-6  # Never inside d_c...
    assert WALL_X - states[-1, 0] < D_C + 0.01  # ...and stopped right at it.
    if dynamics == "single" and u0[1]:
        np.testing.assert_allclose(commands[-1][1:], u0[1:], atol=0.01)  # Still sliding.


def test_the_paper_search_chatters_where_the_boundary_search_does_not():
    """Parked at the wall, the nominal mostly along it: the paper's line (scaled nominals)
    offers nothing but braking, so its Gaussian draws decide, a different one each tick."""
    u0 = np.array([0.2, 1.0, 0.0])
    start = np.array([WALL_X - 0.12, 0.0, 0.0, 0.0])
    chatter = {}
    for search in ("paper", "boundary"):
        cbf, predictor = front(search=search)
        commands, _ = drive(cbf, predictor, start, u0, 30)
        chatter[search] = np.linalg.norm(np.diff(commands[10:], axis=0), axis=1)
    assert chatter["boundary"].max() < 0.01
    assert np.percentile(chatter["paper"], 90) > 0.1


def test_the_search_is_deterministic():
    cbf, predictor = front()
    other, _ = front()
    state = np.array([WALL_X - 0.3, 0.05, 0.0, 0.1])
    depth = image(predictor, state)
    u0, warm = [0.9, 0.4, 0.2], [0.3, 0.2, 0.0]
    a = cbf.solve(depth, u0, state, step_index=3, warm_start=warm)
    b = other.solve(depth, u0, state, step_index=11, warm_start=warm)  # Another step index.
    np.testing.assert_array_equal(a.command, b.command)
    assert a.candidates == b.candidates


def test_the_warm_start_is_kept_while_it_is_as_good():
    """A certified warm start within the tolerance of the best is applied as it is."""
    cbf, predictor = front()
    state = np.array([WALL_X - 0.2, 0.0, 0.0, 0.0])
    depth = image(predictor, state)
    u0 = np.array([1.0, 0.3, 0.0])
    cold = cbf.solve(depth, u0, state)
    warm = cold.command + np.array([-0.004, 0.0, 0.0])  # Certified, 0.4 % farther.
    r = cbf.solve(depth, u0, state, warm_start=warm)
    np.testing.assert_array_equal(r.command, cbf.model.clip_command(warm)[0])
    far = cold.command + np.array([-0.2, 0.0, 0.0])  # Certified, but far from the best.
    r = cbf.solve(depth, u0, state, warm_start=far)
    assert r.intervention < np.linalg.norm(far - u0) - 0.1


def test_an_uncertified_warm_start_is_never_applied():
    """Last tick's answer that is no longer certified (the robot came closer) loses to a
    certified command, however near the nominal it is."""
    cbf, predictor = front()
    state = np.array([WALL_X - 0.2, 0.0, 0.0, 0.0])
    depth = image(predictor, state)
    for warm in ([0.99, 0.3, 0.0], [0.6, 0.3, 0.0]):
        r = cbf.solve(depth, [1.0, 0.3, 0.0], state, warm_start=warm)
        assert not r.infeasible and r.h_next <= ALPHA * r.h
        assert r.command[0] <= v_star(0.2) + 1e-9


def _depth_image(array):
    out = ImageDepth32F(array.shape[1], array.shape[0])
    out.mutable_data[:] = array[:, :, None]
    return out


def test_the_filter_warm_starts_from_its_own_state_and_a_new_context_starts_cold():
    system = VisualCbfFilter(make_model("single"), WallPredictor(WALL_X), CbfConfig())
    state = np.array([WALL_X - 0.2, 0.0, 0.0, 0.0])
    depth = image(WallPredictor(WALL_X), state)

    def run(context, t):
        system.GetInputPort("depth_image").FixValue(
            context, AbstractValue.Make(_depth_image(depth))
        )
        system.GetInputPort("nominal_command").FixValue(context, np.array([1.0, 0.3, 0.0]))
        system.GetInputPort("state_estimate").FixValue(context, state)
        simulator = Simulator(system, context)
        simulator.AdvanceTo(t)
        return np.array(system.GetOutputPort("command").Eval(context))

    context = system.CreateDefaultContext()
    assert system.warm_start(context) is None  # Nothing decided yet.
    first = run(context, FILTER_OFFSET_S + 1e-4)
    np.testing.assert_array_equal(system.warm_start(context), first)
    second = run(context, FILTER_OFFSET_S + DT + 1e-4)  # Warm: the same answer, kept.
    np.testing.assert_array_equal(second, first)
    diagnostics = dict(zip(DIAGNOSTIC_NAMES, system.GetOutputPort("diagnostics").Eval(context)))
    cold = system.cbf.solve(depth, [1.0, 0.3, 0.0], state)
    assert diagnostics["candidates"] < cold.candidates  # The warm start saved predictions.
    fresh = system.CreateDefaultContext()
    assert system.warm_start(fresh) is None  # A new context starts cold...
    np.testing.assert_array_equal(run(fresh, FILTER_OFFSET_S + 1e-4), cold.command)  # ...as one.


def test_the_grid_finds_the_closed_form_optimum():
    """The optimality measure's grid on the analytic wall: within a final cell of v*."""
    cbf, predictor = front()
    state = np.array([WALL_X - 0.2, 0.0, 0.0, 0.0])
    u0 = np.array([1.0, 0.3, 0.0])
    optimum = least_certified_change(cbf, image(predictor, state), u0, state, radius=1.0)
    np.testing.assert_allclose(optimum.command, [v_star(0.2), 0.3, 0.0], atol=0.01)
    assert optimum.distance >= 1.0 - v_star(0.2) - 1e-9  # Never nearer than the truth.
    assert 0 < optimum.predictions < 3 * 9**3


def test_chatter_counts_only_intervened_pairs_with_the_nominal_held():
    table = {
        "nominal_v": np.array([1.0, 1.0, 1.0, 1.0, 0.5, 0.5]),
        "command_v": np.array([1.0, 0.6, 0.5, 0.5, 0.2, 0.1]),
        "intervened": np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0]),
    }
    chatter = command_chatter(table, ["v"])
    # Pairs (1, 2) and (2, 3) held the nominal and intervened; (0, 1) did not intervene at 0,
    # (3, 4) changed the nominal; (4, 5) counts.
    np.testing.assert_allclose(chatter, [0.1, 0.0, 0.1])
    summary = chatter_summary(chatter)
    assert summary["chatter_pairs"] == 3
    np.testing.assert_allclose([summary["chatter_p50"], summary["chatter_max"]], [0.1, 0.1])
    assert np.isnan(chatter_summary([])["chatter_p90"])


def test_the_gap_replays_a_log_at_its_intervened_steps():
    """`optimality_gaps` on a logged drive at the wall: the boundary search's commands are
    within 2 % of the grid's least change, the paper search's far from it."""
    from nerfcbf_drake.evaluation.optimality import gap_summary, optimality_gaps

    u0 = np.array([1.0, 0.3, 0.0])
    summaries = {}
    for search in ("boundary", "paper"):
        cbf, predictor = front(search=search)
        start = np.array([WALL_X - 0.6, 0.0, 0.0, 0.0])
        commands, states = drive(cbf, predictor, start, u0, 8)
        names = cbf.model.command_names
        table = {"t": DT * np.arange(8), "fault": np.zeros(8)}
        table.update({n: states[:-1, i] for i, n in enumerate(cbf.model.state_names)})
        table.update({f"nominal_{n}": np.full(8, u0[i]) for i, n in enumerate(names)})
        table.update({f"command_{n}": commands[:, i] for i, n in enumerate(names)})
        table["intervened"] = (np.linalg.norm(commands - u0, axis=1) > 1e-9).astype(float)
        gaps = optimality_gaps(cbf, predictor, table, steps=3)
        assert len(gaps) == min(3, int(table["intervened"].sum())) > 0
        assert all(g["certified"] and g["gap"] >= -1e-12 for g in gaps)
        summaries[search] = gap_summary(gaps)
    assert summaries["boundary"]["gap_max"] < 0.02
    assert summaries["paper"]["gap_max"] > 0.05
