"""Builders that compose the teleop safety-filter loop around the room station.

    policy ──nominal_command──> safety filter ──command──> ┌ room station ───────────────┐
      ^                          ^          ^               │ plant, SceneGraph (room),  │
      │                          │          └─── depth ─────┤ cbf_camera(s)              │
      └────────── state ─────────┼──────────────────────────┴────────────────────────────┘
                                 └── state_estimate: NerfSlam (the cbf_camera's RGB-D and the
                                     applied command), or the true state

`station.MakeRoomStation` is the room, the plant and the cameras; `AddNerfSlam`,
`AddSafetyFilter`, `AddGroundTruthLogging` and `visualization.AddMeshcatViews` add the rest,
wired by port name.

With a real depth sensor configured (`TeleopConfig.depth_noise`), the CBF camera's depth goes
through `depth_noise.DepthSensorModel` (what the driver delivers: SLAM reads this) and then
`depth_validity.DepthValidity` (the filter's reading of its "no data" pixels and stale frames).
The ground-truth evaluator, the step logger and the views watch the loop, read the true
render, and never feed control.
"""

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from pydrake.geometry import Meshcat, RenderEngine, SceneGraph
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, LeafSystem, OutputPort
from pydrake.systems.sensors import RgbdSensor

from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.evaluation.metrics import BodyTrajectory, GroundTruthEvaluator, StepLogger
from nerfcbf_drake.registry import CONTROLLERS, POLICIES, PREDICTORS
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.robots.robot import Robot
from nerfcbf_drake.safety.filter import SafetyController
from nerfcbf_drake.safety.predictors import ObservationPredictor
from nerfcbf_drake.scenes.boxes import scene_with_boxes
from nerfcbf_drake.scenes.scene import Scene, default_start_pose, load_scene
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.sensing.depth_noise import AddDepthSensorModel, DepthSensorModel
from nerfcbf_drake.sensing.depth_validity import AddDepthValidity, DepthValidity
from nerfcbf_drake.sensing.frame_state import AddFrameStateHistory
from nerfcbf_drake.sensing.rig import CameraRig, make_rig
from nerfcbf_drake.sim.station import (
    CBF_CAMERA,
    MakeRoomStation,
    RoomStation,
    station_camera,
    station_scene_graph,
)
from nerfcbf_drake.slam.system import NerfSlam

if TYPE_CHECKING:  # visualization is imported only when a Meshcat is given.
    from nerfcbf_drake.nerf import NerfMap
    from nerfcbf_drake.sim.visualization import MeshcatViews

_log = logging.getLogger(__name__)


@dataclass
class TeleopSystems:
    """Handles to the systems of a built teleop diagram."""

    scene: Scene
    station: RoomStation  # `station.MakeRoomStation`: robot, SceneGraph, cameras.
    scene_graph: SceneGraph  # Inside the station.
    robot: Robot  # The station's: plant, controller, top-level model, collision body.
    policy: LeafSystem  # A `policies` system: input `state`, output `command`.
    safety_filter: SafetyController  # The visual CBF or a baseline.
    cbf_sensor: RgbdSensor  # Inside the station.
    display_sensor: Optional[RgbdSensor]  # None: the loop's station has no display camera.
    evaluator: GroundTruthEvaluator
    logger: StepLogger
    start_state: np.ndarray
    slam: Optional[NerfSlam] = None  # With the NeRF predictor.
    nominal_port: Optional[OutputPort] = None  # The nominal each decision was made for.
    visualizer: Optional["MeshcatViews"] = None  # With a Meshcat.
    depth_sensor: Optional[DepthSensorModel] = None  # With a real depth sensor configured.
    depth_validity: Optional[DepthValidity] = None  # Ditto; the filter reads its output.
    rig: Optional[CameraRig] = None  # The depth cameras the filter sees through.
    # The true body at 100 Hz, for ground-truth scoring (a robot whose plant is not its model).
    body_trajectory: Optional[BodyTrajectory] = None

    def scored_body(self) -> Optional[Tuple[np.ndarray, np.ndarray, list]]:
        """`metrics.compute_metrics`'s `body`: the sampled true body poses and the robot's
        collision spheres; None for a planar robot (its logged states are its path)."""
        if self.body_trajectory is None:
            return None
        spheres = [(s.centre, s.radius) for s in self.robot.collision.spheres]
        trajectory = self.body_trajectory
        return np.asarray(trajectory.times), trajectory.array(), spheres


def nerf_map_source(scene: Scene, map_path: str = "", storage: str = "dense") -> Path:
    """The file `load_nerf_map` reads for `scene`: `map_path`, else the map shipped beside the
    scene file if there is one, else the map cache's file for the scene and `storage` (which
    a build writes; `nerf.build.cached_map_path`)."""
    from nerfcbf_drake.nerf.build import cached_map_path

    if map_path:
        return Path(map_path)
    shipped = Path(scene.path).with_name(f"{scene.name}_map.pt")
    return shipped if shipped.is_file() else cached_map_path(scene, storage=storage)


def load_nerf_map(
    scene: Scene, map_path: str = "", scan_radius: float = 0.0, storage: str = "dense"
) -> "NerfMap":
    """The NeRF map for `scene`: `map_path`, else the map shipped beside the scene file, else
    one built from an exploration scan out to `scan_radius` (0: the default) and cached (with
    progress bars; minutes). A cached map is reused whatever radius built it. `storage`
    ("blocks": `TeleopConfig.map_storage`) builds that map on sparse blocks, at the voxel a
    dense grid of the explored box would get (`BuildConfig.fit_voxel`), cached apart."""
    from nerfcbf_drake.nerf import ensure_map, load_map
    from nerfcbf_drake.nerf.build import BuildConfig
    from nerfcbf_drake.nerf.scan import ScanConfig

    if map_path:
        return load_map(map_path, scene=scene)
    shipped = Path(scene.path).with_name(f"{scene.name}_map.pt")
    if shipped.is_file():
        return load_map(shipped, scene=scene)
    # A scene with boxes added after mapping (scene_boxes) is mapped without them: that map
    # is what the robot had before the world changed.
    before = scene.extra.get("scene_before_boxes", scene)
    return ensure_map(
        before,
        config=BuildConfig(
            scan=ScanConfig(scan_radius=scan_radius), storage=storage, fit_voxel=True
        ),
    )


def make_predictor(
    name: str,
    scene: Scene,
    camera_config: PinholeCameraConfig,
    nerf_map: Optional["NerfMap"] = None,
    render_engine: Optional[RenderEngine] = None,
) -> ObservationPredictor:
    """The foresight model named `name` (see `registry.PREDICTORS`)."""
    return PREDICTORS.create(name, scene, camera_config, nerf_map, render_engine)


def make_controller(
    config: TeleopConfig, model: PlanarModel, predictor: ObservationPredictor, scene: Scene
) -> SafetyController:
    """The safety system named by `config.controller` (see `registry.CONTROLLERS`); all share
    VisualCbfFilter's ports. The robot's defaults (d_c, beta, rig) are resolved first."""
    return CONTROLLERS.create(config.controller, config.resolved(), model, predictor, scene)


def make_filter(config: TeleopConfig) -> Tuple[CameraRig, PlanarModel, SafetyController]:
    """The filter of a resolved `config` on its own, without a station (a ROS 2 node, a
    replay): (its rig, its robot's model, the controller), foresight on the config's scene
    with its boxes, and on its map for NeRF foresight."""
    rig = make_rig(config.rig)
    model = config.make_robot().model
    scene = scene_with_boxes(load_scene(config.scene or None, up=config.scene_up), config.boxes)
    nerf_map = None
    if config.predictor == "nerf":
        nerf_map = load_nerf_map(scene, config.map, config.scan_radius, config.map_storage)
        nerf_map.use_storage(config.map_storage)
    predictor = make_predictor(config.predictor, scene, rig.camera, nerf_map)
    return rig, model, make_controller(config, model, predictor, scene)


def filter_depth_ports(rig: CameraRig, controller: SafetyController) -> List[Tuple[int, str]]:
    """(camera index in the rig, the controller's depth input port) of each rig camera the
    controller reads, in rig order (`depth_image` for the first, `depth_image_<name>` after)."""
    ports = ["depth_image"] + [f"depth_image_{c.name}" for c in rig.cameras[1:]]
    return [(i, port) for i, port in enumerate(ports) if controller.HasInputPort(port)]


def make_policy(config: TeleopConfig, model: PlanarModel, meshcat: Optional[Meshcat]) -> LeafSystem:
    """The nominal policy named by `config.policy` (see `registry.POLICIES`)."""
    return POLICIES.create(config.policy, config, model, meshcat)


def rig_camera_names(rig: CameraRig) -> List[str]:
    """The station's camera names of a rig's cameras: the first is `station.CBF_CAMERA` (the
    paper's camera in the front rig), the others `cbf_camera_<name>`."""
    return [CBF_CAMERA if i == 0 else f"{CBF_CAMERA}_{c.name}" for i, c in enumerate(rig.cameras)]


def rig_station_cameras(rig: CameraRig) -> Tuple[dict, dict]:
    """(cameras, mounts) for `MakeRoomStation`: the rig's cameras only. The station's display
    camera is left out: nothing in the loop reads it (a sensor renders what is read)."""
    names = rig_camera_names(rig)
    cameras = {name: c.camera for name, c in zip(names, rig.cameras)}
    mounts = {name: c.X_BC() for name, c in zip(names, rig.cameras)}
    return cameras, mounts


def add_depth_sensing(
    builder: DiagramBuilder,
    depth_port: OutputPort,
    config: TeleopConfig,
    camera_config: PinholeCameraConfig,
    seed: Optional[int] = None,
) -> Tuple[OutputPort, OutputPort, Optional[DepthSensorModel], Optional[DepthValidity]]:
    """The depth the robot's systems read: `depth_port` itself for the default perfect sensor,
    else through a `DepthSensorModel` (SLAM's input) and a `DepthValidity` (the filter's).

    Returns:
        (port for SLAM, port for the filter, sensor model or None, validity or None).
    """
    sensor = AddDepthSensorModel(
        builder,
        depth_port,
        config.depth_noise,
        camera_config,
        seed=config.seed if seed is None else seed,
    )
    if sensor is None:
        return depth_port, depth_port, None, None
    validity = AddDepthValidity(builder, sensor, config.depth_noise, config.cbf)
    return (
        sensor.GetOutputPort("depth_image"),
        validity.GetOutputPort("depth_image"),
        sensor,
        validity,
    )


def AddNerfSlam(
    builder: DiagramBuilder,
    station: RoomStation,
    nerf_map: "NerfMap",
    camera_config: PinholeCameraConfig,
    initial_state: np.ndarray,
    mapping: str = "thread",
    seed: int = 0,
    camera: str = CBF_CAMERA,
    depth_image: Optional[OutputPort] = None,
    rig: Optional[CameraRig] = None,
    rig_depth_images: Optional[Mapping[str, OutputPort]] = None,
    depth_sigma: Optional[Callable[[np.ndarray], np.ndarray]] = None,
    map_window: bool = True,
) -> NerfSlam:
    """Adds `NerfSlam` (tracking + online mapping on `nerf_map`) reading the station's
    `<camera>` colour image and `depth_image` (default: the station's `<camera>.depth_image`;
    a sensor model's output with a real sensor). Its `applied_command` input is left for the
    caller to connect (the safety filter's `command`, added after it since the filter reads
    the estimate). With a `rig` of several cameras, SLAM tracks on the first and maps keyframes
    from all (`NerfSlam`'s `rig_mounts`): the station's `cbf_camera_<name>` colour images and
    `rig_depth_images[name]` (default: the station's depth images).
    `AddSafetyFilter(..., tracking_ok=slam.GetOutputPort("tracking_ok"))` makes the filter brake
    while tracking is unhealthy. `depth_sigma` is the sensor model's axial noise sigma(z) for
    the staleness threshold (None: a perfect sensor). `map_window`: the map grows past the
    grid its build covered (`NerfMap.cover`: a dense map's window follows the robot, a block
    map's grid extends); False: it does not grow, and what lies beyond renders as a wall."""
    from nerfcbf_drake.nerf.map import GrowthConfig
    from nerfcbf_drake.slam.core import MappingConfig, NerfSlamCore

    core = NerfSlamCore(
        nerf_map,
        camera_config,
        seed=seed,
        mapping=MappingConfig(growth=GrowthConfig(grow=map_window)),
    )
    mounts: List[Tuple[str, np.ndarray]] = []
    station_names: List[str] = []  # The station's name of each camera in `mounts`.
    if rig is not None and len(rig) > 1:
        X_BC0 = rig.cameras[0].X_BC()
        mounts = [
            (c.name, X_BC0.inverse().multiply(c.X_BC()).GetAsMatrix4()) for c in rig.cameras[1:]
        ]
        station_names = rig_camera_names(rig)[1:]
    slam = NerfSlam(
        station.model,
        core,
        initial_state,
        mapping,
        rig_mounts=mounts,
        depth_sigma=depth_sigma,
    )
    builder.AddSystem(slam)
    for (name, _), station_name in zip(mounts, station_names):
        builder.Connect(
            station.GetOutputPort(f"{station_name}.color_image"),
            slam.GetInputPort(f"color_image_{name}"),
        )
        depth = (rig_depth_images or {}).get(name)
        if depth is None:
            depth = station.GetOutputPort(f"{station_name}.depth_image")
        builder.Connect(depth, slam.GetInputPort(f"depth_image_{name}"))
    builder.Connect(
        station.GetOutputPort(f"{camera}.color_image"), slam.GetInputPort("color_image")
    )
    if depth_image is None:
        depth_image = station.GetOutputPort(f"{camera}.depth_image")
    builder.Connect(depth_image, slam.GetInputPort("depth_image"))
    return slam


def AddSafetyFilter(
    builder: DiagramBuilder,
    station: Diagram,
    controller: SafetyController,
    nominal_command: OutputPort,
    state_estimate: OutputPort,
    camera: str = CBF_CAMERA,
    depth_image: Optional[OutputPort] = None,
    rig_depth_images: Optional[Mapping[str, OutputPort]] = None,
    tracking_ok: Optional[OutputPort] = None,
    frame_state: Optional[OutputPort] = None,
) -> SafetyController:
    """Adds `controller` between `nominal_command` and the station's `command` input; it reads
    `state_estimate` and `depth_image` (default: the station's `<camera>.depth_image`; a
    `DepthValidity`'s output with a real sensor). A rig controller (`RigCbfFilter`) also reads
    `rig_depth_images`: its input port name -> the depth image port of that rig camera.
    `tracking_ok` (`NerfSlam`'s output of that name) makes it brake, flagged, while tracking
    is unhealthy; left unconnected (ground-truth state: nothing is tracked) it is healthy.
    `frame_state` (the state at the tick the depth frame shows: `NerfSlam`'s
    `frame_state_estimate` or a `FrameStateHistory`) goes to a controller that reads it (the
    visual CBF filters); unconnected, the image shows the current state."""
    builder.AddSystem(controller)
    if depth_image is None:
        depth_image = station.GetOutputPort(f"{camera}.depth_image")
    builder.Connect(depth_image, controller.GetInputPort("depth_image"))
    for port_name, port in (rig_depth_images or {}).items():
        if controller.HasInputPort(port_name):  # Baselines read the first camera only.
            builder.Connect(port, controller.GetInputPort(port_name))
    builder.Connect(nominal_command, controller.GetInputPort("nominal_command"))
    builder.Connect(state_estimate, controller.GetInputPort("state_estimate"))
    if tracking_ok is not None:
        builder.Connect(tracking_ok, controller.GetInputPort("tracking_ok"))
    if frame_state is not None and controller.HasInputPort("frame_state"):
        builder.Connect(frame_state, controller.GetInputPort("frame_state"))
    builder.Connect(controller.GetOutputPort("command"), station.GetInputPort("command"))
    return controller


def AddGroundTruthLogging(
    builder: DiagramBuilder,
    station: RoomStation,
    scene: Scene,
    safety_filter: SafetyController,
    state_estimate: OutputPort,
    depth_max: float,
    camera: str = CBF_CAMERA,
) -> Tuple[GroundTruthEvaluator, StepLogger, Optional[BodyTrajectory]]:
    """Adds the ground-truth evaluator (true depth and clearance of the station's true state,
    from the station's own `<camera>.depth_image`, never a sensor model's) and the step logger
    of every decision; for a robot whose plant is not its model, the clearance of its true
    collision body at its true pose, its body pose and tracking error in the log, and the
    `BodyTrajectory` of its body at 100 Hz (None for a planar robot, whose plant moves only at
    the ticks). They watch; nothing reads them back."""
    model = safety_filter.model
    robot = station.robot
    tracked = not robot.plant_is_model
    evaluator = GroundTruthEvaluator(
        scene, depth_max, model.state_size, collision=robot.collision if tracked else None
    )
    builder.AddSystem(evaluator)
    builder.Connect(
        station.GetOutputPort(f"{camera}.depth_image"), evaluator.GetInputPort("depth_image")
    )
    builder.Connect(station.GetOutputPort("state"), evaluator.GetInputPort("state"))

    logger = StepLogger(model, tracked=tracked)
    builder.AddSystem(logger)
    builder.Connect(station.GetOutputPort("state"), logger.GetInputPort("state"))
    trajectory = None
    if tracked:
        builder.Connect(station.GetOutputPort("body_pose"), evaluator.GetInputPort("body_pose"))
        builder.Connect(station.GetOutputPort("body_pose"), logger.GetInputPort("body_pose"))
        builder.Connect(
            station.GetOutputPort("tracking_error"), logger.GetInputPort("tracking_error")
        )
        trajectory = BodyTrajectory()
        builder.AddSystem(trajectory)
        builder.Connect(station.GetOutputPort("body_pose"), trajectory.GetInputPort("body_pose"))
    # Log the nominal the controller decided on, not the policy's later value: a teleop key
    # press between the decision and the log would otherwise pair u with the wrong u0.
    builder.Connect(
        safety_filter.GetOutputPort("nominal_command"), logger.GetInputPort("nominal_command")
    )
    builder.Connect(safety_filter.GetOutputPort("command"), logger.GetInputPort("command"))
    builder.Connect(safety_filter.GetOutputPort("diagnostics"), logger.GetInputPort("diagnostics"))
    builder.Connect(safety_filter.GetOutputPort("timing"), logger.GetInputPort("filter_timing"))
    builder.Connect(evaluator.GetOutputPort("truth"), logger.GetInputPort("truth"))
    builder.Connect(state_estimate, logger.GetInputPort("state_estimate"))
    return evaluator, logger, trajectory


def _add_station(
    builder: DiagramBuilder,
    config: TeleopConfig,
    scene: Scene,
    rig: CameraRig,
    render_engine: Optional[RenderEngine],
) -> Tuple[RoomStation, np.ndarray]:
    """The room station with the robot and the rig's cameras, and the robot's start state in
    it (`config.start`, else the scene's default start pose; at rest)."""
    cameras, mounts = rig_station_cameras(rig)
    robot = config.make_robot()
    start_state = np.zeros(robot.model.state_size)
    start_state[:4] = np.asarray(
        config.start if config.start else default_start_pose(scene), dtype=np.float64
    )
    station = MakeRoomStation(
        scene, robot, None, cameras, start_state, mounts=mounts, render_engine=render_engine
    )
    builder.AddSystem(station)
    return station, start_state


@dataclass
class _DepthPorts:
    """The depth each system of the loop reads, per rig camera (`add_depth_sensing`)."""

    slam: OutputPort  # The first camera's depth as SLAM reads it...
    filter: OutputPort  # ...and as the filter does.
    sensor: Optional[DepthSensorModel]  # The first camera's sensor model (None: perfect).
    validity: Optional[DepthValidity]
    # The filter's input port of each further rig camera -> its depth.
    rig_filter: Dict[str, OutputPort] = field(default_factory=dict)
    rig_slam: Dict[str, OutputPort] = field(default_factory=dict)  # Camera name -> SLAM's depth.
    rig_frame_time: Dict[str, OutputPort] = field(default_factory=dict)  # ...-> its frame_time.


def _add_rig_depth_sensing(
    builder: DiagramBuilder, station: Diagram, config: TeleopConfig, rig: CameraRig
) -> _DepthPorts:
    """`add_depth_sensing` for each camera of the rig, each with its own noise stream."""
    cbf_camera = rig.camera
    depth = _DepthPorts(
        *add_depth_sensing(
            builder, station.GetOutputPort(f"{CBF_CAMERA}.depth_image"), config, cbf_camera
        )
    )
    for i, (rc, name) in enumerate(zip(rig.cameras[1:], rig_camera_names(rig)[1:]), start=1):
        # Each further camera gets its own sensor model (its own noise stream).
        sensed, port, sensor, validity = add_depth_sensing(
            builder,
            station.GetOutputPort(f"{name}.depth_image"),
            config,
            cbf_camera,
            seed=config.seed + i,
        )
        for system in (sensor, validity):
            if system is not None:
                system.set_name(f"{system.get_name()}_{rc.name}")
        depth.rig_filter[f"depth_image_{rc.name}"] = port
        depth.rig_slam[rc.name] = sensed
        if sensor is not None:
            depth.rig_frame_time[rc.name] = sensor.GetOutputPort("frame_time")
    return depth


@dataclass
class _StateEstimate:
    """The foresight model and the state the filter reads, with what tracks it."""

    predictor: ObservationPredictor
    state: OutputPort  # NerfSlam's estimate, or the station's true state.
    tracking_ok: Optional[OutputPort] = None  # NerfSlam's; None: nothing is tracked.
    frame_state: Optional[OutputPort] = None  # The state at the tick the depth frame shows.
    slam: Optional[NerfSlam] = None


def _add_nerf_estimate(
    builder: DiagramBuilder,
    station: RoomStation,
    config: TeleopConfig,
    scene: Scene,
    rig: CameraRig,
    depth: _DepthPorts,
    nerf_map: "NerfMap",
    start_state: np.ndarray,
) -> _StateEstimate:
    """NeRF foresight on `nerf_map` and `NerfSlam`'s estimate on the same map; late or
    dropped frames (a real sensor) are tracked at their own time."""
    if not nerf_map.covers(start_state[:3])[0]:
        lo, hi = nerf_map.field.bounds()
        _log.warning(
            "the start (%.2f, %.2f) lies outside the NeRF map's region %s..%s "
            "(what its scan explored): its surroundings are unknown there%s",
            start_state[0],
            start_state[1],
            lo.round(2).tolist(),
            hi.round(2).tolist(),
            ""
            if config.mapping == "off"
            else ", and the map starts from the first frame (NerfSlam)",
        )
    predictor = make_predictor("nerf", scene, rig.camera, nerf_map)
    slam = AddNerfSlam(
        builder,
        station,
        nerf_map,
        rig.camera,
        start_state,
        config.mapping,
        config.seed,
        depth_image=depth.slam,
        rig=rig,
        rig_depth_images=depth.rig_slam,
        depth_sigma=None if depth.sensor is None else depth.sensor.noise.sigma,
        map_window=config.map_window,
    )
    frame_state = None
    if depth.sensor is not None:  # Late or dropped frames: tracked at their own time.
        builder.Connect(depth.sensor.GetOutputPort("frame_time"), slam.GetInputPort("frame_time"))
        for name, port in depth.rig_frame_time.items():
            builder.Connect(port, slam.GetInputPort(f"frame_time_{name}"))
        frame_state = slam.GetOutputPort("frame_state_estimate")
    return _StateEstimate(
        predictor,
        slam.GetOutputPort("state_estimate"),
        slam.GetOutputPort("tracking_ok"),
        frame_state,
        slam,
    )


def _add_true_estimate(
    builder: DiagramBuilder,
    station: Diagram,
    config: TeleopConfig,
    scene: Scene,
    rig: CameraRig,
    depth: _DepthPorts,
    render_engine: Optional[RenderEngine],
) -> _StateEstimate:
    """The configured foresight with the true state, which needs no tracking health; with a
    real sensor, the true state at the tick each frame shows."""
    predictor = make_predictor(config.predictor, scene, rig.camera, render_engine=render_engine)
    state = station.GetOutputPort("state")
    frame_state = None
    if depth.sensor is not None:  # The true state at the tick the frame shows.
        frame_state = AddFrameStateHistory(
            builder, state, depth.sensor.GetOutputPort("frame_time")
        ).GetOutputPort("frame_state")
    return _StateEstimate(predictor, state, frame_state=frame_state)


def _close_slam_loop(
    builder: DiagramBuilder, slam: NerfSlam, safety_filter: SafetyController, logger: StepLogger
) -> None:
    """SLAM's motion model reads the filtered command; the logger its health and timing."""
    builder.Connect(safety_filter.GetOutputPort("command"), slam.GetInputPort("applied_command"))
    builder.Connect(slam.GetOutputPort("tracking_health"), logger.GetInputPort("slam_health"))
    builder.Connect(slam.GetOutputPort("timing"), logger.GetInputPort("slam_timing"))


def _add_views(
    builder: DiagramBuilder,
    meshcat: Meshcat,
    station: RoomStation,
    safety_filter: SafetyController,
    scene: Scene,
    rig: CameraRig,
    depth: _DepthPorts,
    slam: Optional[NerfSlam],
) -> "MeshcatViews":
    """The Meshcat views; with a rig of several cameras, the strip of the depth each camera's
    filter input reads; for a tracked robot (the quadrotor), its true body followed."""
    from nerfcbf_drake.sim.visualization import AddMeshcatViews

    strip = (
        [depth.filter] + [depth.rig_filter[f"depth_image_{c.name}"] for c in rig.cameras[1:]]
        if len(rig) > 1
        else None
    )
    return AddMeshcatViews(
        builder,
        meshcat,
        station,
        safety_filter,
        scene.bounds,
        rig_depth_images=strip,
        slam=slam,
        body_pose=None if station.robot.plant_is_model else station.GetOutputPort("body_pose"),
    )


def _add_estimate(
    builder: DiagramBuilder,
    station: RoomStation,
    config: TeleopConfig,
    scene: Scene,
    rig: CameraRig,
    depth: _DepthPorts,
    start_state: np.ndarray,
    render_engine: Optional[RenderEngine],
) -> _StateEstimate:
    """The filter's state estimate and foresight: NeRF SLAM on the run's map (NeRF
    foresight), else the true state and the scene's renders."""
    if config.predictor == "nerf":
        nerf_map = load_nerf_map(scene, config.map, config.scan_radius, config.map_storage)
        nerf_map.use_storage(config.map_storage)
        return _add_nerf_estimate(
            builder, station, config, scene, rig, depth, nerf_map, start_state
        )
    return _add_true_estimate(builder, station, config, scene, rig, depth, render_engine)


def build_teleop_diagram(
    config: TeleopConfig,
    meshcat: Optional[Meshcat] = None,
    scene: Optional[Scene] = None,
    render_engine: Optional[RenderEngine] = None,
    watchers: Sequence[Callable[[DiagramBuilder, TeleopSystems], None]] = (),
) -> Tuple[Diagram, TeleopSystems]:
    """Builds the safety-filter loop described by a validated `TeleopConfig`.

    Args:
        config: the run configuration.
        meshcat: a Meshcat instance for the view and teleop keys, or None (headless).
        scene: an already loaded `Scene` (saves re-reading the file); default from config.
        render_engine: `drake_render.make_scene_render_engine(scene)`: the scene's meshes loaded
            once, for the station and the ground-truth predictor (same images, less build
            time when many episodes share a scene); None loads them for each.
        watchers: each called with the builder and the systems before the diagram is built,
            to add systems that watch the loop (e.g. `ros2.record.TeleopRecording.add_to`).

    Returns:
        (diagram, TeleopSystems).
    """
    config = config.validate().resolved()
    loaded = scene or load_scene(config.scene or None, up=config.scene_up)
    scene = scene_with_boxes(loaded, config.boxes)
    if scene is not loaded:
        render_engine = None  # An engine of the scene without the boxes would not show them.
    rig = make_rig(config.rig)
    builder = DiagramBuilder()
    station, start_state = _add_station(builder, config, scene, rig, render_engine)
    model = station.model
    depth = _add_rig_depth_sensing(builder, station, config, rig)

    policy = make_policy(config, model, meshcat)
    builder.AddSystem(policy)
    builder.Connect(station.GetOutputPort("state"), policy.GetInputPort("state"))

    estimate = _add_estimate(
        builder, station, config, scene, rig, depth, start_state, render_engine
    )
    safety_filter = AddSafetyFilter(
        builder,
        station,
        make_controller(config, model, estimate.predictor, scene),
        policy.GetOutputPort("command"),
        estimate.state,
        depth_image=depth.filter,
        rig_depth_images=depth.rig_filter,
        tracking_ok=estimate.tracking_ok,
        frame_state=estimate.frame_state,
    )
    evaluator, logger, trajectory = AddGroundTruthLogging(
        builder, station, scene, safety_filter, estimate.state, rig.camera.depth_max
    )
    if estimate.slam is not None:
        _close_slam_loop(builder, estimate.slam, safety_filter, logger)

    systems = TeleopSystems(
        scene=scene,
        station=station,
        scene_graph=station_scene_graph(station),
        robot=station.robot,
        body_trajectory=trajectory,
        policy=policy,
        safety_filter=safety_filter,
        cbf_sensor=station_camera(station, CBF_CAMERA),
        display_sensor=None,
        evaluator=evaluator,
        logger=logger,
        start_state=start_state,
        slam=estimate.slam,
        nominal_port=safety_filter.GetOutputPort("nominal_command"),
        depth_sensor=depth.sensor,
        depth_validity=depth.validity,
        rig=rig,
    )
    if meshcat is not None:
        systems.visualizer = _add_views(
            builder, meshcat, station, safety_filter, scene, rig, depth, estimate.slam
        )
    for watch in watchers:
        watch(builder, systems)
    diagram = builder.Build()
    diagram.set_name("room1_teleop")
    return diagram, systems


def create_context(diagram: Diagram, systems: TeleopSystems) -> Context:
    """A default context with the robot (and the estimator) at the start state."""
    context = diagram.CreateDefaultContext()
    systems.station.initialize(context, systems.start_state)
    if systems.slam is not None:
        systems.slam.set_initial_estimate(
            systems.slam.GetMyMutableContextFromRoot(context), systems.start_state
        )
    return context
