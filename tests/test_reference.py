"""The reference generator: the top-level model evaluated within the period, its derivatives,
the latch at the move phase, the `state` port's x_{k+1} and bad input."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from nerfcbf_drake.robots.dynamics import PlantLimits, make_model
from nerfcbf_drake.robots.reference import REFERENCE_SIZE, ReferenceGenerator, reference_at
from nerfcbf_drake.robots.toplevel import TOP_MODELS
from nerfcbf_drake.timing import CONTROL_PERIOD_S, PLANT_OFFSET_S

DT = CONTROL_PERIOD_S


def test_reference_meets_the_model_at_both_ends_of_the_period():
    m = TOP_MODELS["ratelimited3d"](PlantLimits(max_speed=1.0, max_acceleration=3.0))
    x = np.array([[0.5, -1.0, 1.2, 0.3, 0.2, 0.0, -0.1]])
    u = np.array([[1.0, 0.2, 0.5, 0.7]])
    np.testing.assert_allclose(reference_at(m, x, u, 0.0, DT)[0, :3], x[0, :3])
    end = reference_at(m, x, u, DT, DT)[0]
    np.testing.assert_allclose(end[:3], m.step(x, u, DT)[0, :3], atol=1e-15)
    np.testing.assert_allclose(end[9], m.step(x, u, DT)[0, 3])
    # Past the period's end the reference holds there (the next latch takes over).
    np.testing.assert_allclose(reference_at(m, x, u, 2 * DT, DT), reference_at(m, x, u, DT, DT))


def test_reference_derivatives_are_the_models_velocity_acceleration_and_yaw_rate():
    si = TOP_MODELS["single3d"]()
    ref = reference_at(si, np.zeros((1, 4)), [[0.6, 0.0, -0.4, 0.0]], 0.05, DT)[0]
    np.testing.assert_allclose(ref[3:6], [0.6, 0.0, -0.4], atol=1e-9)
    np.testing.assert_allclose(ref[6:9], 0.0, atol=1e-6)
    di = TOP_MODELS["double3d"](PlantLimits(max_speed=5.0))
    x = np.array([[0, 0, 0, np.pi / 2, 0.5, 0.0, 0.0]])
    ref = reference_at(di, x, [[1.0, 0.0, 2.0, 0.5]], 0.04, DT)[0]
    # a_forward at heading pi/2 is +y in the world.
    np.testing.assert_allclose(ref[6:9], [0.0, 1.0, 2.0], atol=1e-5)
    np.testing.assert_allclose(ref[3:6], [0.5, 0.04, 0.08], atol=1e-9)
    np.testing.assert_allclose(ref[10], 0.5, atol=1e-9)
    # Derivatives at the period's ends use a stencil inside the period.
    start = reference_at(di, x, [[1.0, 0.0, 2.0, 0.5]], 0.0, DT)[0]
    np.testing.assert_allclose(start[3:6], [0.5, 0.0001, 0.0002], atol=1e-9)
    assert ref.shape == (REFERENCE_SIZE,)


def _run(model, command, x0, times):
    builder = DiagramBuilder()
    ref = builder.AddSystem(ReferenceGenerator(model, x0))
    source = builder.AddSystem(ConstantVectorSource(np.asarray(command, float)))
    builder.Connect(source.get_output_port(), ref.GetInputPort("command"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    ref_context = ref.GetMyContextFromRoot(context)
    out = []
    for t in times:
        simulator.AdvanceTo(t)
        out.append(
            (
                ref.GetOutputPort("state").Eval(ref_context).copy(),
                ref.GetOutputPort("reference").Eval(ref_context).copy(),
            )
        )
    return ref, out


def test_generator_latches_at_the_move_phase_and_reads_x_next():
    m = make_model("single", PlantLimits(max_speed=2.0))
    x0 = np.array([1.0, 0.0, 0.5, 0.0])
    u = [1.0, 0.0, 0.0]
    ref, out = _run(m, u, x0, [0.001, 0.0015, 0.05, 0.101, 0.25])
    assert ref.GetOutputPort("state").size() == 4
    assert ref.GetOutputPort("reference").size() == REFERENCE_SIZE
    # Before the first latch (2 ms) the reference rests at x0 under a zero command.
    np.testing.assert_allclose(out[0][0], x0)
    np.testing.assert_allclose(out[1][1][:3], x0[:3])
    # After it, the state port reads the end of the current period (the planar plant's x_k+1)
    # and the reference moves at 1 m/s from the latch time.
    np.testing.assert_allclose(out[2][0], [1.1, 0.0, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[2][1][0], 1.0 + (0.05 - PLANT_OFFSET_S), atol=1e-12)
    np.testing.assert_allclose(out[3][0], [1.1, 0.0, 0.5, 0.0], atol=1e-12)  # before 0.102.
    np.testing.assert_allclose(out[4][0], [1.3, 0.0, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[4][1][[0, 3]], [1.0 + 0.25 - PLANT_OFFSET_S, 1.0], atol=1e-9)


def test_generator_set_state_and_bad_input():
    m = TOP_MODELS["double3d"]()
    with pytest.raises(ValueError, match="initial state must have 7"):
        ReferenceGenerator(m, np.zeros(4))
    ref = ReferenceGenerator(m)
    context = ref.CreateDefaultContext()
    ref.GetInputPort("command").FixValue(context, np.zeros(4))
    ref.set_state(context, [1, 2, 3, 0.5, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(ref.GetOutputPort("state").Eval(context), [1, 2, 3, 0.5, 0, 0, 0])
    with pytest.raises(ValueError, match="state must have 7"):
        ref.set_state(context, [1, 2, 3])
    bad = ReferenceGenerator(m)
    builder = DiagramBuilder()
    builder.AddSystem(bad)
    source = builder.AddSystem(ConstantVectorSource(np.array([np.nan, 0, 0, 0])))
    builder.Connect(source.get_output_port(), bad.GetInputPort("command"))
    simulator = Simulator(builder.Build())
    with pytest.raises(RuntimeError, match="not finite"):
        simulator.AdvanceTo(0.01)
