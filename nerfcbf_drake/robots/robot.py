"""A robot: a full-dynamics plant, its low-level tracking controller, the simplified model the
filter reasons with, and its true collision body (the paper's two-level architecture).

`Robot.add_to_builder` adds the plant and controller to a DiagramBuilder behind the planar
plant's named ports, so a station can take any robot (`RobotPorts`):

    command (top-level, 10 Hz) ─> ReferenceGenerator ─reference─> controller ─> plant
                                        └─> state (top-level x_{k+1})     plant ─> full_state,
                                                                          body_pose, geometry

For `single`, `double` and `dubins` the plant *is* the model (`PlanarRobotPlant`): tracking is
exact and the ports are the plant's own, so every existing result stays as it is.

**d_c** (`Robot.default_d_c`): the barrier keeps the camera centre (the top-level position)
d_c from the nearest surface it sees. The true body lies within the tracking error of that
position, and every point of the body within its bounding radius of the body origin (any
attitude). So d_c = bounding radius + tracking bound + `BASE_CLEARANCE_M` (what d_c = 0.1 m
covers for today's 5 cm sphere beyond its radius: the motion between the 10 Hz ticks), rounded
up to the centimetre; the tracking bound is the largest error in the committed measurement
(`tracking.TrackingTable`, written by `python -m diagrams.measure_tracking`), never typed in.
"""

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
from pydrake.geometry import FrameId, SceneGraph
from pydrake.systems.framework import (
    Context,
    DiagramBuilder,
    InputPort,
    LeafSystem,
    OutputPort,
    System,
)
from pydrake.systems.primitives import ConstantVectorSource

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.robots import diff_drive, quadrotor
from nerfcbf_drake.robots.dynamics import MODELS, PlanarModel, PlantLimits
from nerfcbf_drake.robots.plants import BODY_RADIUS, PlanarRobotPlant
from nerfcbf_drake.robots.reference import REFERENCE_SIZE, ReferenceGenerator
from nerfcbf_drake.robots.toplevel import TOP_MODELS
from nerfcbf_drake.robots.tracking import BatchedTracker, TrackingTable
from nerfcbf_drake.timing import CONTROL_PERIOD_S

# What d_c = 0.1 m covers beyond the planar robots' 5 cm body (m): the 10 Hz motion between
# ticks. Every robot's d_c adds its body's bounding radius and its tracking bound to it.
BASE_CLEARANCE_M = 0.05
PAPER_BETA_S = 1.0  # The paper's velocity weight of the double-integrator barrier.


@dataclass(frozen=True)
class BodySphere:
    """A sphere of the collision body: centre in the body frame (m), radius (m)."""

    centre: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class CollisionBody:
    """The robot's true extent as spheres in its body frame (origin at the camera centre)."""

    spheres: tuple[BodySphere, ...]

    def bounding_radius(self) -> float:
        """The largest distance (m) from the body origin to any point of the body."""
        return max(float(np.linalg.norm(s.centre)) + s.radius for s in self.spheres)

    def centres_world(self, X_WB: npt.ArrayLike) -> np.ndarray:
        """(N, K, 3) sphere centres in the world for body poses X_WB (N, 4, 4) or (4, 4)."""
        X = np.asarray(X_WB, dtype=np.float64).reshape(-1, 4, 4)
        c = np.array([s.centre for s in self.spheres])
        return np.einsum("nij,kj->nki", X[:, :3, :3], c) + X[:, None, :3, 3]

    def clearance(
        self, distance: Callable[[np.ndarray], np.ndarray], X_WB: npt.ArrayLike
    ) -> np.ndarray:
        """(N,) the body's clearance (m) at poses X_WB: min over spheres of the distance of
        its centre to the scene (`distance`: (P, 3) points -> (P,) meters) minus its radius;
        negative is a collision."""
        centres = self.centres_world(X_WB)
        n, k, _ = centres.shape
        d = np.asarray(distance(centres.reshape(-1, 3)), dtype=np.float64).reshape(n, k)
        return np.min(d - np.array([s.radius for s in self.spheres])[None, :], axis=1)

    def to_dict(self) -> dict[str, Any]:
        """For metrics.json: the spheres and the bounding radius."""
        return {
            "spheres": [{"centre_m": list(s.centre), "radius_m": s.radius} for s in self.spheres],
            "bounding_radius_m": self.bounding_radius(),
        }


S = TypeVar("S", bound=System)


def _add(builder: DiagramBuilder, system: S) -> S:
    """builder.AddSystem, keeping the system's own type (pydrake's stub returns System)."""
    builder.AddSystem(system)
    return system


def sphere_body(radius: float) -> CollisionBody:
    """One sphere of `radius` about the body origin."""
    return CollisionBody((BodySphere((0.0, 0.0, 0.0), radius),))


@dataclass
class RobotPorts:
    """What `Robot.add_to_builder` added, by the station's port names.

    `command` takes the top-level command; `state` is the top-level state x_{k+1} (the
    planar plant's `state`); `full_state` the plant's own state; `body_pose` X_WB with the
    body's full attitude; `tracking_error` (1) the distance (m) from the body origin to the
    top-level position now; `camera_frame_id` the SceneGraph frame the rig mounts on (None
    without a scene_graph); `set_state(root_context, x)` restarts the robot at top-level
    state x (at rest for the parts the model does not carry); `initialize(root_context)` at
    the state it was built with."""

    command: InputPort
    state: OutputPort
    full_state: OutputPort
    body_pose: OutputPort
    tracking_error: OutputPort
    camera_frame_id: FrameId | None
    set_state: Callable[[Context, npt.ArrayLike], None]
    initial_state: np.ndarray
    systems: list[System] = field(default_factory=list)

    def initialize(self, root: Context) -> None:
        """Puts the robot at its initial state in `root` (a diagram's fresh context): Drake's
        QuadrotorPlant starts at the origin whatever the builder was given."""
        self.set_state(root, self.initial_state)


class Robot(ABC):
    """A robot of the registry (`make_robot`): see the module docstring."""

    name: str = ""
    description: str = ""
    plant_is_model: bool = False

    def __init__(self, model: PlanarModel, collision: CollisionBody) -> None:
        self.model = model
        self.collision = collision

    @property
    @abstractmethod
    def tracking_bound_m(self) -> float:
        """The largest tracking error measured for this robot under its model and limits."""

    @property
    def default_d_c(self) -> float:
        """Bounding radius + tracking bound + `BASE_CLEARANCE_M`, up to the centimetre."""
        total = self.collision.bounding_radius() + self.tracking_bound_m + BASE_CLEARANCE_M
        return math.ceil(round(total * 100.0, 6)) / 100.0

    @property
    def default_beta(self) -> float:
        """The barrier's velocity weight beta (s) for this robot's model.

        The planar robots keep the paper's beta = 1 s. A tracked robot's velocity-state model
        gets v_max / (2 a_max): then beta |v| >= v^2 / (2 a_max), the distance the model brakes
        in from any speed up to v_max, so the barrier keeps the braking distance and no more
        (the paper's 1 s keeps ratelimited3d 0.22 m beyond d_c where it brakes in 0.17 m)."""
        limits = self.model.limits
        if self.plant_is_model or not self.model.has_velocity_state:
            return PAPER_BETA_S
        return limits.max_speed / (2.0 * limits.max_acceleration)

    def check_d_c(self, d_c: float, allow_small: bool = False) -> float:
        """`d_c`, or UserError when it is below the body's radius plus its tracking bound
        (unless `allow_small`)."""
        floor = self.collision.bounding_radius() + self.tracking_bound_m
        if d_c < floor and not allow_small:
            raise UserError(
                f"d_c {d_c:g} m is below robot '{self.name}''s body radius plus tracking bound "
                f"{floor:.3f} m (default d_c {self.default_d_c:g} m; --allow-small-d-c to "
                "override)"
            )
        return d_c

    @abstractmethod
    def add_to_builder(
        self,
        builder: DiagramBuilder,
        scene_graph: SceneGraph | None = None,
        initial_state: npt.ArrayLike | None = None,
    ) -> RobotPorts:
        """Adds the plant and controller to `builder` (module docstring); with `scene_graph`
        their frames are registered and connected."""

    def batched_tracker(self) -> BatchedTracker | None:
        """The plant and controller in batch (`tracking.measure`); None when exact."""
        return None

    def describe(self) -> dict[str, Any]:
        """For metrics.json: name, model, collision body, tracking bound and default d_c."""
        return {
            "robot": self.name,
            "model": self.model.name,
            "collision_body": self.collision.to_dict(),
            "tracking_error_bound_m": self.tracking_bound_m,
            "default_d_c": self.default_d_c,
        }


class ModelRobot(Robot):
    """A planar robot whose plant is its model (`PlanarRobotPlant`): tracking is exact."""

    plant_is_model = True

    def __init__(self, name: str, model: PlanarModel) -> None:
        super().__init__(model, sphere_body(BODY_RADIUS))
        self.name = name
        self.description = f"the {model.name} model stepped exactly (plant = model)"

    @property
    def tracking_bound_m(self) -> float:
        return 0.0

    def add_to_builder(
        self,
        builder: DiagramBuilder,
        scene_graph: SceneGraph | None = None,
        initial_state: npt.ArrayLike | None = None,
    ) -> RobotPorts:
        plant = _add(
            builder,
            PlanarRobotPlant(self.model, initial_state=initial_state, scene_graph=scene_graph),
        )
        if scene_graph is not None:
            assert plant.source_id is not None
            builder.Connect(
                plant.GetOutputPort("geometry_pose"),
                scene_graph.get_source_pose_port(plant.source_id),
            )
        zero = _add(builder, ConstantVectorSource(np.zeros(1)))  # type: ignore[arg-type]
        zero.set_name(f"{plant.get_name()}_tracking_error")

        def set_state(root: Context, x: npt.ArrayLike) -> None:
            plant.set_state(plant.GetMyMutableContextFromRoot(root), x)

        return RobotPorts(
            command=plant.GetInputPort("command"),
            state=plant.GetOutputPort("state"),
            full_state=plant.GetOutputPort("state"),
            body_pose=plant.GetOutputPort("pose"),
            tracking_error=zero.get_output_port(),
            camera_frame_id=plant.body_frame_id,
            set_state=set_state,
            initial_state=_checked_state(self.model, initial_state),
            systems=[plant, zero],
        )


class TrackingErrorMonitor(LeafSystem):
    """Output `tracking_error` (1): |body origin - reference position| from inputs
    `plant_state` (n) and `reference` (11); `position` maps a plant state to its origin."""

    def __init__(self, plant_state_size: int, position: Callable[[np.ndarray], np.ndarray]):
        super().__init__()
        self.set_name("tracking_error_monitor")
        self._position = position
        self.DeclareVectorInputPort("plant_state", plant_state_size)
        self.DeclareVectorInputPort("reference", REFERENCE_SIZE)
        self.DeclareVectorOutputPort("tracking_error", 1, self._calc)

    def _calc(self, context, output):
        x = self.get_input_port(0).Eval(context)
        ref = self.get_input_port(1).Eval(context)
        output.SetFromVector([float(np.linalg.norm(self._position(x) - ref[:3]))])


def _checked_state(model: PlanarModel, x: npt.ArrayLike | None) -> np.ndarray:
    state = np.zeros(model.state_size) if x is None else np.asarray(x, dtype=np.float64)
    if state.shape != (model.state_size,):
        raise ValueError(
            f"{model.name}: state must have {model.state_size} entries {model.state_names}, "
            f"got shape {state.shape}"
        )
    return state


def _velocity(model: PlanarModel, x: np.ndarray) -> np.ndarray:
    """The model state's world velocity as 3 entries (zeros for kinematic models)."""
    v = model.velocity_world(x[None, :])[0] if model.has_velocity_state else np.zeros(3)
    return np.pad(v, (0, 3 - len(v)))


class _TrackedRobot(Robot):
    """A robot whose plant tracks a `ReferenceGenerator` through a controller."""

    table: TrackingTable | None = None  # The committed measurements, loaded once.

    def __init__(self, model: PlanarModel, collision: CollisionBody) -> None:
        super().__init__(model, collision)

    @classmethod
    def _table(cls) -> TrackingTable:
        if _TrackedRobot.table is None:
            _TrackedRobot.table = TrackingTable.load()
        return _TrackedRobot.table

    @property
    def tracking_bound_m(self) -> float:
        return self._table().bound_m(self.name, self.model)


class QuadrotorRobot(_TrackedRobot):
    """Drake's QuadrotorPlant under the cascaded controller (`quadrotor`)."""

    name = "quadrotor"
    description = (
        "Drake's QuadrotorPlant (12 states, 4 rotor forces in [0, 2.5 x hover]) under a "
        "cascaded 200 Hz controller; rig on a level mount"
    )

    def __init__(
        self,
        model: PlanarModel,
        params: quadrotor.QuadrotorParams | None = None,
        gains: quadrotor.QuadrotorGains | None = None,
    ) -> None:
        self.params = params or quadrotor.QuadrotorParams()
        self.gains = gains or quadrotor.QuadrotorGains()
        # The hub box's circumscribed sphere and one sphere of the propeller's radius on each
        # rotor hub (it holds the disc and the outer half of the arm; the hub sphere the rest).
        spheres = [BodySphere((0.0, 0.0, 0.0), float(np.linalg.norm(quadrotor.HUB_HALF_SIZE)))]
        rotor = math.hypot(quadrotor.ROTOR_RADIUS, 0.5 * quadrotor.ROTOR_THICKNESS)
        for c in quadrotor.rotor_positions(self.params):
            spheres.append(BodySphere((float(c[0]), float(c[1]), float(c[2])), rotor))
        super().__init__(model, CollisionBody(tuple(spheres)))

    def batched_tracker(self) -> BatchedTracker:
        return quadrotor.QuadrotorTracker(self.params, self.gains)

    def plant_state(self, x: np.ndarray) -> np.ndarray:
        """The plant's 12-state at rest-in-attitude on top-level state x."""
        full = np.zeros(quadrotor.STATE_SIZE)
        full[:3], full[5] = x[:3], x[3]
        full[6:9] = _velocity(self.model, x)
        return full

    def add_to_builder(
        self,
        builder: DiagramBuilder,
        scene_graph: SceneGraph | None = None,
        initial_state: npt.ArrayLike | None = None,
    ) -> RobotPorts:
        x0 = _checked_state(self.model, initial_state)
        reference = _add(builder, ReferenceGenerator(self.model, x0))
        plant = _add(builder, quadrotor.make_quadrotor_plant())
        if not np.allclose(np.diag(plant.inertia()), self.params.inertia) or not math.isclose(
            plant.m(), self.params.mass
        ):
            raise ValueError("quadrotor params differ from QuadrotorPlant's constants")
        controller = _add(builder, quadrotor.QuadrotorController(self.params, self.gains))
        monitor = _add(
            builder, TrackingErrorMonitor(quadrotor.STATE_SIZE, lambda s: np.asarray(s)[:3])
        )
        builder.Connect(reference.GetOutputPort("reference"), controller.GetInputPort("reference"))
        builder.Connect(plant.get_output_port(0), controller.GetInputPort("plant_state"))
        builder.Connect(controller.GetOutputPort("propeller_force"), plant.get_input_port(0))
        builder.Connect(plant.get_output_port(0), monitor.GetInputPort("plant_state"))
        builder.Connect(reference.GetOutputPort("reference"), monitor.GetInputPort("reference"))
        systems: list[System] = [reference, plant, controller, monitor]
        mount_frame_id: FrameId | None = None
        if scene_graph is not None:
            frames = _add(builder, quadrotor.QuadrotorFrames(scene_graph, self.params))
            builder.Connect(
                frames.GetOutputPort("geometry_pose"),
                scene_graph.get_source_pose_port(frames.source_id),
            )
            mount_frame_id = frames.mount_frame_id
            pose_system: LeafSystem = frames
        else:
            pose_system = _add(builder, _PoseOutput(quadrotor.STATE_SIZE, quadrotor.body_pose))
        builder.Connect(plant.get_output_port(0), pose_system.GetInputPort("plant_state"))
        systems.append(pose_system)

        def set_state(root: Context, x: npt.ArrayLike) -> None:
            state = _checked_state(self.model, x)
            reference.set_state(reference.GetMyMutableContextFromRoot(root), state)
            plant_state = self.plant_state(state)
            plant.GetMyMutableContextFromRoot(root).SetContinuousState(plant_state)  # type: ignore[arg-type]
            hover = np.append(np.full(quadrotor.N_ROTORS, self.params.hover_input), 0.0)
            controller.GetMyMutableContextFromRoot(root).SetDiscreteState(hover)  # type: ignore[arg-type]

        return RobotPorts(
            command=reference.GetInputPort("command"),
            state=reference.GetOutputPort("state"),
            full_state=plant.get_output_port(0),
            body_pose=pose_system.GetOutputPort("body_pose"),
            tracking_error=monitor.GetOutputPort("tracking_error"),
            camera_frame_id=mount_frame_id,
            set_state=set_state,
            initial_state=x0,
            systems=systems,
        )


class DiffDriveRobot(_TrackedRobot):
    """A differential-drive base under its tracking controller (`diff_drive`)."""

    name = "diff-drive"
    description = (
        "a differential-drive base (8 kg, wheel torque <= 0.5 N m, rolling without slip) "
        "under a 200 Hz Kanayama tracking controller"
    )

    def __init__(
        self,
        model: PlanarModel,
        params: diff_drive.DiffDriveParams | None = None,
        gains: diff_drive.DiffDriveGains | None = None,
    ) -> None:
        self.params = params or diff_drive.DiffDriveParams()
        self.gains = gains or diff_drive.DiffDriveGains()
        super().__init__(model, sphere_body(self.params.body_radius))

    def batched_tracker(self) -> BatchedTracker:
        return diff_drive.DiffDriveTracker(self.params, self.gains)

    def plant_state(self, x: np.ndarray) -> np.ndarray:
        """The base's state [x, y, z, yaw, v, omega] on top-level state x (omega = 0)."""
        v = _velocity(self.model, x)[:2]
        speed = float(v @ np.array([math.cos(x[3]), math.sin(x[3])]))
        return np.array([x[0], x[1], x[2], x[3], speed, 0.0])

    def add_to_builder(
        self,
        builder: DiagramBuilder,
        scene_graph: SceneGraph | None = None,
        initial_state: npt.ArrayLike | None = None,
    ) -> RobotPorts:
        x0 = _checked_state(self.model, initial_state)
        reference = _add(builder, ReferenceGenerator(self.model, x0))
        plant = _add(
            builder, diff_drive.DiffDrivePlant(self.params, self.plant_state(x0), scene_graph)
        )
        controller = _add(builder, diff_drive.DiffDriveController(self.params, self.gains))
        monitor = _add(
            builder, TrackingErrorMonitor(diff_drive.STATE_SIZE, lambda s: np.asarray(s)[:3])
        )
        builder.Connect(reference.GetOutputPort("reference"), controller.GetInputPort("reference"))
        builder.Connect(plant.GetOutputPort("state"), controller.GetInputPort("plant_state"))
        builder.Connect(
            controller.GetOutputPort("wheel_torque"), plant.GetInputPort("wheel_torque")
        )
        builder.Connect(plant.GetOutputPort("state"), monitor.GetInputPort("plant_state"))
        builder.Connect(reference.GetOutputPort("reference"), monitor.GetInputPort("reference"))
        if scene_graph is not None:
            assert plant.source_id is not None
            builder.Connect(
                plant.GetOutputPort("geometry_pose"),
                scene_graph.get_source_pose_port(plant.source_id),
            )

        def set_state(root: Context, x: npt.ArrayLike) -> None:
            state = _checked_state(self.model, x)
            reference.set_state(reference.GetMyMutableContextFromRoot(root), state)
            plant.set_state(plant.GetMyMutableContextFromRoot(root), self.plant_state(state))
            zero = np.zeros(3)
            controller.GetMyMutableContextFromRoot(root).SetDiscreteState(zero)  # type: ignore[arg-type]

        return RobotPorts(
            command=reference.GetInputPort("command"),
            state=reference.GetOutputPort("state"),
            full_state=plant.GetOutputPort("state"),
            body_pose=plant.GetOutputPort("pose"),
            tracking_error=monitor.GetOutputPort("tracking_error"),
            camera_frame_id=plant.body_frame_id,
            set_state=set_state,
            initial_state=x0,
            systems=[reference, plant, controller, monitor],
        )


class _PoseOutput(LeafSystem):
    """Output `body_pose` (RigidTransform) from input `plant_state` (no SceneGraph)."""

    def __init__(self, size: int, pose: Callable[[np.ndarray], Any]) -> None:
        super().__init__()
        from pydrake.common.value import AbstractValue
        from pydrake.math import RigidTransform

        self.set_name("body_pose")
        self._pose = pose
        self.DeclareVectorInputPort("plant_state", size)
        self.DeclareAbstractOutputPort(
            "body_pose", lambda: AbstractValue.Make(RigidTransform()), self._calc
        )

    def _calc(self, context, output):
        output.set_value(self._pose(self.get_input_port(0).Eval(context)))


@dataclass(frozen=True)
class RobotSpec:
    """A registry entry: the robot's top-level models with their default limits."""

    name: str
    description: str
    models: dict[str, PlantLimits]  # model name -> its default limits.
    default_model: str
    build: Callable[[PlanarModel], Robot]


def _top_model(name: str, limits: PlantLimits) -> PlanarModel:
    models: dict[str, type[PlanarModel]] = {**MODELS, **TOP_MODELS}
    return models[name](limits)


# The quadrotor's acceleration limit for the models that carry a velocity: 3 m/s^2, 44 % of
# what its 35 degree tilt limit allows horizontally (g tan 35 = 6.9 m/s^2), leaves the attitude
# loop room (docs/robots.md has the measured bounds at 1.5, 3 and 5 m/s^2).
_QUAD_LIMITS = PlantLimits(max_speed=1.0, max_acceleration=3.0, max_yaw_rate=2.0)
# The base's: 1 m/s^2 of the 2.5 m/s^2 its wheel torques give, the rest for turning.
_BASE_LIMITS = PlantLimits(max_speed=1.0, max_acceleration=1.0, max_yaw_rate=2.0)


def _planar(name: str) -> RobotSpec:
    def build(model: PlanarModel) -> Robot:
        return ModelRobot(name, model)

    description = f"the planar {name} model stepped exactly (plant = model; tracking exact)"
    return RobotSpec(name, description, {name: PlantLimits()}, name, build)


ROBOT_SPECS: dict[str, RobotSpec] = {name: _planar(name) for name in ("single", "double", "dubins")}
ROBOT_SPECS["quadrotor"] = RobotSpec(
    "quadrotor",
    QuadrotorRobot.description,
    {"ratelimited3d": _QUAD_LIMITS, "double3d": _QUAD_LIMITS, "single3d": _QUAD_LIMITS},
    "ratelimited3d",
    QuadrotorRobot,
)
ROBOT_SPECS["diff-drive"] = RobotSpec(
    "diff-drive",
    DiffDriveRobot.description,
    {"ratelimited-dubins": _BASE_LIMITS, "dubins": _BASE_LIMITS},
    "ratelimited-dubins",
    DiffDriveRobot,
)
ROBOT_NAMES = tuple(ROBOT_SPECS)


def make_robot(name: str, model: str | None = None, limits: PlantLimits | None = None) -> Robot:
    """The robot `name` reasoning with top-level `model` (its default when None) under
    `limits` (the model's defaults when None); UserError naming the bad name."""
    if name not in ROBOT_SPECS:
        raise UserError(f"unknown robot '{name}'; choose one of {list(ROBOT_NAMES)}")
    spec = ROBOT_SPECS[name]
    model_name = spec.default_model if model is None else model
    if model_name not in spec.models:
        raise UserError(
            f"robot '{name}' has no top-level model '{model_name}'; choose one of "
            f"{list(spec.models)}"
        )
    return spec.build(_top_model(model_name, limits or spec.models[model_name]))


class CommandSchedule(LeafSystem):
    """Output `command`: row k of `commands` (ticks, C) over [k dt, (k + 1) dt); the last row
    after that."""

    def __init__(self, commands: npt.ArrayLike, period: float = CONTROL_PERIOD_S) -> None:
        super().__init__()
        self.set_name("command_schedule")
        self._commands = np.atleast_2d(np.asarray(commands, dtype=np.float64))
        self._period = period
        self.DeclareVectorOutputPort("command", self._commands.shape[1], self._calc)

    def _calc(self, context, output):
        k = min(int(context.get_time() / self._period + 1e-9), len(self._commands) - 1)
        output.SetFromVector(self._commands[k])


def run_commands(
    robot: Robot,
    commands: npt.ArrayLike,
    initial_state: npt.ArrayLike | None = None,
    sample_hz: float = 100.0,
) -> dict[str, np.ndarray]:
    """Simulates `robot`'s Drake systems under per-tick `commands` (ticks, C) for as many
    ticks; returns `time` (T,), `tracking_error` (T,), `full_state` (T, n), `state` (T, S)
    (the top-level state port) sampled at `sample_hz`, and `saturated` (T,) where the robot
    has a controller (else zeros)."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.primitives import VectorLogSink

    commands = np.atleast_2d(np.asarray(commands, dtype=np.float64))
    builder = DiagramBuilder()
    ports = robot.add_to_builder(builder, None, initial_state)
    source = _add(builder, CommandSchedule(commands))
    builder.Connect(source.get_output_port(), ports.command)
    logged = {
        "tracking_error": ports.tracking_error,
        "full_state": ports.full_state,
        "state": ports.state,
    }
    saturated = [
        s.GetOutputPort("saturated") for s in ports.systems if s.HasOutputPort("saturated")
    ]
    if saturated:
        logged["saturated"] = saturated[0]
    sinks = {}
    for name, port in logged.items():
        sink = _add(builder, VectorLogSink(port.size(), 1.0 / sample_hz))
        sink.set_name(f"log_{name}")
        builder.Connect(port, sink.get_input_port())
        sinks[name] = sink
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    ports.initialize(context)
    simulator.Initialize()
    simulator.AdvanceTo(len(commands) * CONTROL_PERIOD_S)
    out: dict[str, np.ndarray] = {}
    for name, sink in sinks.items():
        log = sink.FindLog(context)
        out.setdefault("time", np.asarray(log.sample_times()))
        data = np.asarray(log.data()).T
        out[name] = data[:, 0] if data.shape[1] == 1 else data
    out.setdefault("saturated", np.zeros(len(out["time"])))
    return out
