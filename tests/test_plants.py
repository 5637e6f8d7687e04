"""Plant LeafSystems in isolation: ports, state sizes, stepping numbers, SceneGraph poses."""

import numpy as np
import pytest
from pydrake.geometry import SceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from nerfcbf_drake.robots.dynamics import PlantLimits
from nerfcbf_drake.robots.plants import DoubleIntegrator, DubinsCar, SingleIntegrator, make_plant
from nerfcbf_drake.timing import PLANT_OFFSET_S


@pytest.mark.parametrize(
    "cls, state_size, command_size",
    [(SingleIntegrator, 4, 3), (DoubleIntegrator, 6, 3), (DubinsCar, 4, 2)],
)
def test_ports_and_sizes(cls, state_size, command_size):
    plant = cls()
    context = plant.CreateDefaultContext()
    assert plant.num_input_ports() == 1
    assert plant.GetInputPort("command").size() == command_size
    assert plant.GetOutputPort("state").size() == state_size
    assert context.get_discrete_state(0).size() == state_size
    assert not plant.HasOutputPort("geometry_pose")  # No SceneGraph given.


def simulate(plant, command, seconds, x0):
    context = plant.CreateDefaultContext()
    plant.set_state(context, np.asarray(x0, dtype=float))
    plant.GetInputPort("command").FixValue(context, np.asarray(command, dtype=float))
    simulator = Simulator(plant, context)
    simulator.AdvanceTo(seconds)
    return plant.GetOutputPort("state").Eval(context)


def test_single_integrator_steps_every_period_after_the_offset():
    plant = SingleIntegrator()
    # Steps at 2 ms, 102 ms, ..., 902 ms: 10 steps of 0.1 m by t = 0.95 s.
    x = simulate(plant, [1.0, 0.0, 0.0], 0.95, [0, 0, 0.3, 0])
    np.testing.assert_allclose(x, [1.0, 0, 0.3, 0], atol=1e-12)
    x = simulate(plant, [1.0, 0.0, 0.0], PLANT_OFFSET_S / 2, [0, 0, 0.3, 0])
    np.testing.assert_allclose(x, [0, 0, 0.3, 0])  # Nothing moves before the first step.


def test_double_integrator_and_limits():
    plant = DoubleIntegrator(limits=PlantLimits(max_speed=0.5))
    x = simulate(plant, [1.0, 0.0, 0.0], 1.95, np.zeros(6))
    np.testing.assert_allclose(x[4:], [0.5, 0.0], atol=1e-12)  # Speed saturates.


def test_dubins_turns():
    plant = DubinsCar()
    x = simulate(plant, [0.0, 1.0], 0.95, np.zeros(4))
    np.testing.assert_allclose(x, [0, 0, 0, 1.0], atol=1e-12)


def test_scene_graph_pose_follows_state():
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    plant = builder.AddSystem(make_plant("single", scene_graph=scene_graph))
    builder.Connect(
        plant.GetOutputPort("geometry_pose"), scene_graph.get_source_pose_port(plant.source_id)
    )
    builder.ExportInput(plant.GetInputPort("command"), "command")
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.set_state(plant_context, np.array([1.0, -2.0, 0.5, np.pi / 2]))
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    X_WB = query.GetPoseInWorld(plant.body_frame_id)
    np.testing.assert_allclose(X_WB.translation(), [1.0, -2.0, 0.5])
    np.testing.assert_allclose(X_WB.rotation().matrix()[:, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(
        plant.GetOutputPort("pose").Eval(plant_context).GetAsMatrix4(), X_WB.GetAsMatrix4()
    )


def test_bad_state_and_dynamics_are_named():
    with pytest.raises(ValueError, match="initial state must have 6"):
        DoubleIntegrator(initial_state=np.zeros(4))
    with pytest.raises(ValueError, match="unknown dynamics"):
        make_plant("bicycle")
    plant = SingleIntegrator()
    with pytest.raises(ValueError, match="state must have 4"):
        plant.set_state(plant.CreateDefaultContext(), np.zeros(3))
