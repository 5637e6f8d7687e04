"""VisualCbfFilter as a Drake system in isolation: ports, state, timing, numbers."""

import numpy as np
import pytest
from conftest import WallPredictor
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES, VisualCbfFilter
from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
from nerfcbf_drake.timing import FILTER_OFFSET_S


def depth_image(array):
    image = ImageDepth32F(array.shape[1], array.shape[0])
    image.mutable_data[:] = array[:, :, None]
    return image


def make_filter(dynamics="single", wall_x=3.0):
    model = make_model(dynamics)
    predictor = WallPredictor(wall_x)
    return VisualCbfFilter(model, predictor, CbfConfig()), predictor, model


def run_one_step(system, depth, u0, state, t=FILTER_OFFSET_S + 1e-4):
    context = system.CreateDefaultContext()
    system.GetInputPort("depth_image").FixValue(context, AbstractValue.Make(depth_image(depth)))
    system.GetInputPort("nominal_command").FixValue(context, np.asarray(u0, float))
    system.GetInputPort("state_estimate").FixValue(context, np.asarray(state, float))
    Simulator(system, context).AdvanceTo(t)
    diagnostics = dict(zip(DIAGNOSTIC_NAMES, system.GetOutputPort("diagnostics").Eval(context)))
    diagnostics["nominal_used"] = system.GetOutputPort("nominal_command").Eval(context)
    return system.GetOutputPort("command").Eval(context), diagnostics


def test_ports_and_state():
    system, _, model = make_filter("double")
    assert system.GetInputPort("nominal_command").size() == 3
    assert system.GetInputPort("state_estimate").size() == 6
    assert system.GetOutputPort("command").size() == 3
    assert system.GetOutputPort("diagnostics").size() == len(DIAGNOSTIC_NAMES)
    context = system.CreateDefaultContext()
    # Command, nominal used, diagnostics, timing.
    assert context.num_discrete_state_groups() == 4
    np.testing.assert_array_equal(system.GetOutputPort("command").Eval(context), np.zeros(3))
    assert system.GetOutputPort("nominal_command").size() == 3


def test_filters_at_the_filter_phase_and_reports_diagnostics():
    system, predictor, _ = make_filter()
    state = np.array([2.8, 0.0, 0.0, 0.0])  # 0.2 m from the wall.
    depth = predictor.predict_depth(planar_poses_to_X_WC(state[None]))[0]
    command, d = run_one_step(system, depth, [1.0, 0.0, 0.0], state)
    assert command[0] <= 0.5 + 1e-9
    np.testing.assert_allclose(d["h"], 0.1 - 0.2, atol=1e-5)
    assert d["h_next"] <= 0.5 * d["h"] + 1e-9
    assert d["intervened"] == 1.0 and d["infeasible"] == 0.0
    np.testing.assert_allclose(d["intervention"], np.linalg.norm(command - [1.0, 0.0, 0.0]))
    assert d["candidates"] == 11 and d["compute_ms"] > 0.0
    np.testing.assert_allclose(d["min_depth"], 0.2, atol=1e-5)
    # Before the filter phase nothing has been decided yet.
    command, d = run_one_step(system, depth, [1.0, 0.0, 0.0], state, t=FILTER_OFFSET_S / 2)
    np.testing.assert_array_equal(command, np.zeros(3))


def test_safe_nominal_passes():
    system, predictor, _ = make_filter()
    state = np.zeros(4)
    depth = predictor.predict_depth(planar_poses_to_X_WC(state[None]))[0]
    command, d = run_one_step(system, depth, [0.7, 0.1, 0.2], state)
    np.testing.assert_allclose(command, [0.7, 0.1, 0.2])
    np.testing.assert_allclose(d["nominal_used"], [0.7, 0.1, 0.2])
    assert d["intervened"] == 0.0 and d["candidates"] == 1


def test_mismatched_image_size_is_named():
    system, _, _ = make_filter()
    with pytest.raises(ValueError, match="depth image is 64x48 but the predictor renders 120x68"):
        run_one_step(system, np.ones((48, 64), np.float32), [1.0, 0, 0], np.zeros(4))
