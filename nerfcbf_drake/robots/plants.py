"""Planar robot plants as Drake LeafSystems: single and double integrator, Dubins car.

Each plant holds its state as discrete state, steps it every control period (in the tick's
"move" phase, see `timing`), registers the robot body frame with SceneGraph, and outputs its
`FramePoseVector`, so cameras mounted on the body and the Meshcat view follow it.

Ports:
  input  `command`        the command vector (see `dynamics` for layouts);
  output `state`          the full state vector;
  output `pose`           X_WB as a RigidTransform (abstract);
  output `geometry_pose`  FramePoseVector for SceneGraph's source pose port.
"""

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    FrameId,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    MakePhongIllustrationProperties,
    SceneGraph,
    SourceId,
    Sphere,
)
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, Context, LeafSystem

from nerfcbf_drake.robots.dynamics import (
    DoubleIntegratorModel,
    DubinsCarModel,
    PlanarModel,
    PlantLimits,
    SingleIntegratorModel,
)
from nerfcbf_drake.robots.pose import planar_pose_to_X_WB
from nerfcbf_drake.timing import CONTROL_PERIOD_S, PLANT_OFFSET_S

BODY_RADIUS = 0.05  # meters; the robot is a sphere around the camera's optical centre.
BODY_COLOR = (0.95, 0.55, 0.1, 1.0)  # RGBA.


class PlanarRobotPlant(LeafSystem):
    """A robot following `model` (a `dynamics.PlanarModel`) in discrete time.

    Args:
        model: the batched dynamics model.
        initial_state: default state (its size must match the model).
        scene_graph: if given, registers the body frame and an illustration-only sphere (a
            perception role would blind the robot's own camera).
        period: step length in seconds.
        offset: time of the first step, seconds.
        body_radius: radius of the body sphere in meters.
    """

    def __init__(
        self,
        model: PlanarModel,
        initial_state: npt.ArrayLike | None = None,
        scene_graph: SceneGraph | None = None,
        period: float = CONTROL_PERIOD_S,
        offset: float = PLANT_OFFSET_S,
        body_radius: float = BODY_RADIUS,
        name: str | None = None,
    ) -> None:
        super().__init__()
        self.model = model
        self.period = period
        self.set_name(name or f"{model.name}_plant")
        x0 = (
            np.zeros(model.state_size)
            if initial_state is None
            else np.asarray(initial_state, dtype=np.float64)
        )
        if x0.shape != (model.state_size,):
            raise ValueError(
                f"{model.name}: initial state must have {model.state_size} entries "
                f"{model.state_names}, got shape {x0.shape}"
            )
        # pydrake's stubs mistype numpy arguments (the shape read as float64).
        self._state_index = self.DeclareDiscreteState(BasicVector(x0))  # type: ignore[arg-type]
        self.DeclareVectorInputPort("command", model.command_size)
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._step)
        self.DeclareStateOutputPort("state", self._state_index)
        self.DeclareAbstractOutputPort(
            "pose",
            lambda: AbstractValue.Make(RigidTransform()),
            self._calc_pose,
            prerequisites_of_calc={self.xd_ticket()},
        )
        self.source_id: SourceId | None = None
        self.body_frame_id: FrameId | None = None
        if scene_graph is not None:
            self.source_id = scene_graph.RegisterSource(self.get_name())
            self.body_frame_id = scene_graph.RegisterFrame(
                self.source_id, GeometryFrame("robot_body")
            )
            body = GeometryInstance(RigidTransform(), Sphere(body_radius), "robot_body_sphere")
            # pydrake's stubs mistype numpy arguments (the shape read as float64).
            rgba = np.asarray(BODY_COLOR)
            body.set_illustration_properties(MakePhongIllustrationProperties(rgba))  # type: ignore[arg-type]
            scene_graph.RegisterGeometry(self.source_id, self.body_frame_id, body)
            self.DeclareAbstractOutputPort(
                "geometry_pose",
                lambda: AbstractValue.Make(FramePoseVector()),
                self._calc_geometry_pose,
                prerequisites_of_calc={self.xd_ticket()},
            )

    def set_state(self, context: Context, state: npt.ArrayLike) -> None:
        """Overwrites the plant's state in `context` (e.g. a start pose)."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.model.state_size,):
            raise ValueError(
                f"{self.model.name}: state must have {self.model.state_size} "
                f"entries, got shape {state.shape}"
            )
        # pydrake's stubs mistype numpy arguments and take no DiscreteStateIndex here.
        context.SetDiscreteState(self._state_index, state)  # type: ignore[call-overload]

    def _step(self, context, discrete_state):
        x = context.get_discrete_state(self._state_index).get_value()
        u = self.get_input_port(0).Eval(context)
        if not np.all(np.isfinite(u)):
            raise RuntimeError(f"{self.get_name()}: command is not finite: {u}")
        discrete_state.set_value(self._state_index, self.model.step(x, u, self.period)[0])

    def _calc_pose(self, context, output):
        x = context.get_discrete_state(self._state_index).get_value()
        output.set_value(planar_pose_to_X_WB(x))

    def _calc_geometry_pose(self, context, output):
        x = context.get_discrete_state(self._state_index).get_value()
        output.get_mutable_value().set_value(self.body_frame_id, planar_pose_to_X_WB(x))


class SingleIntegrator(PlanarRobotPlant):
    """Command: body-frame velocity (forward, left) and yaw rate. State: x, y, z, yaw."""

    def __init__(self, limits: PlantLimits | None = None, **kwargs: Any) -> None:
        super().__init__(SingleIntegratorModel(limits), **kwargs)


class DoubleIntegrator(PlanarRobotPlant):
    """Command: body-frame acceleration (forward, left) and yaw rate. State adds vx, vy."""

    def __init__(self, limits: PlantLimits | None = None, **kwargs: Any) -> None:
        super().__init__(DoubleIntegratorModel(limits), **kwargs)


class DubinsCar(PlanarRobotPlant):
    """Command: forward speed and yaw rate. State: x, y, z, yaw."""

    def __init__(self, limits: PlantLimits | None = None, **kwargs: Any) -> None:
        super().__init__(DubinsCarModel(limits), **kwargs)


PLANTS: dict[str, Callable[..., PlanarRobotPlant]] = {
    "single": SingleIntegrator,
    "double": DoubleIntegrator,
    "dubins": DubinsCar,
}


def make_plant(dynamics: str, limits: PlantLimits | None = None, **kwargs: Any) -> PlanarRobotPlant:
    """Returns the plant named `dynamics` ('single', 'double' or 'dubins')."""
    if dynamics not in PLANTS:
        raise ValueError(f"unknown dynamics '{dynamics}'; choose one of {sorted(PLANTS)}")
    return PLANTS[dynamics](limits=limits, **kwargs)
