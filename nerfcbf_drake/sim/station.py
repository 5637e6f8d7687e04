"""The room station: the room, the robot and its cameras as one sub-diagram.

In the manner of Drake's `MakeHardwareStation` (RussTedrake/manipulation, station.py): what a
real robot in a real room would give a controller is one Diagram with named ports, and the
safety filter, the SLAM system, the ground-truth logging and the viewers are added around it by
port name (`diagram.build_teleop_diagram` composes them).

    MakeRoomStation(scene, "quadrotor", cameras={"cbf_camera": ..., "display_camera": ...})

    command ─> robot (`robots.robot.Robot`: plant, controller, reference) ──> state, body_pose,
                 │                                                        full_state,
                 │                                                        tracking_error
                 └─ frames ─> SceneGraph (room, VTK renderer) ─> query_object
                                   └─> RgbdSensor per camera ─> <camera>.depth_image
                                                                <camera>.color_image

The robot is any of `robots.robot.ROBOT_SPECS`: a planar robot is its model's plant (the
ports are the plant's own), a tracked one (the quadrotor, the diff-drive base) adds its
reference generator and low-level controller. The cameras hang on the robot's camera frame
(the quadrotor's level mount). A context of the station (or of a diagram holding it) must be
initialised with `RoomStation.initialize` (Drake's QuadrotorPlant starts at the origin).

Ports (sizes for a top-level model with n states and m commands, a plant with p states):
  input  `command`               vector, m: the top-level command the robot applies next tick;
  output `state`                 vector, n: the top-level state [x, y, z, yaw, ...] the filter
                                 reads (the planar plant's true state; a tracked robot's
                                 reference, which its plant tracks);
  output `full_state`            vector, p: the plant's own state (the planar: `state`);
  output `tracking_error`        vector, 1: |body origin - top-level position| (m; 0 planar);
  output `body_pose`             RigidTransform X_WB of the robot body (full attitude);
  output `query_object`          SceneGraph's QueryObject (for viewers and renders);
  output `<camera>.depth_image`  ImageDepth32F from each camera on the body;
  output `<camera>.color_image`  ImageRgba8U from the same camera.
"""

from typing import Mapping, Optional, Union, cast

import numpy.typing as npt
from pydrake.geometry import FrameId, RenderEngine, SceneGraph
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.sensors import RgbdSensor

from nerfcbf_drake.robots.dynamics import PlanarModel, PlantLimits
from nerfcbf_drake.robots.plants import PlanarRobotPlant
from nerfcbf_drake.robots.robot import Robot, RobotPorts, make_robot
from nerfcbf_drake.scenes.scene import Scene, add_scene_geometry
from nerfcbf_drake.sensing.camera import (
    X_BC,
    PinholeCameraConfig,
    cbf_camera_config,
    display_camera_config,
)
from nerfcbf_drake.sensing.drake_render import add_renderer

STATION_NAME = "room_station"
SCENE_GRAPH_NAME = "scene_graph"
CBF_CAMERA = "cbf_camera"  # The camera the safety filter and SLAM read.
DISPLAY_CAMERA = "display_camera"  # A larger camera with the same field of view, for views.


def default_cameras() -> dict[str, PinholeCameraConfig]:
    """The project's two body cameras: the paper's CBF camera and the display camera."""
    return {CBF_CAMERA: cbf_camera_config(), DISPLAY_CAMERA: display_camera_config()}


def add_rgbd_sensor(
    builder: DiagramBuilder,
    scene_graph: SceneGraph,
    frame_id: FrameId,
    camera_config: PinholeCameraConfig,
    name: str,
    X_BS: Optional[RigidTransform] = None,
) -> RgbdSensor:
    """Mounts an RgbdSensor on the SceneGraph frame `frame_id` (the robot's camera frame) at
    X_BS (default `camera.X_BC`: optical centre at the frame's origin, looking along +x)."""
    sensor = RgbdSensor(
        frame_id,
        X_BC if X_BS is None else X_BS,
        camera_config.color_camera(),
        camera_config.depth_camera(),
    )
    builder.AddSystem(sensor)
    sensor.set_name(name)
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    return sensor


class RoomStation(Diagram):
    """The station Diagram (`MakeRoomStation`), holding its robot and the robot's ports."""

    def __init__(self, builder: DiagramBuilder, robot: Robot, ports: RobotPorts) -> None:
        super().__init__()
        builder.BuildInto(self)
        self.robot = robot
        self.robot_ports = ports

    @property
    def model(self) -> PlanarModel:
        """The top-level model the filter reasons with."""
        return self.robot.model

    def initialize(self, root: Context, state: Optional[npt.ArrayLike] = None) -> None:
        """Puts the robot at top-level `state` (default: the one it was built with) in `root`,
        a fresh context of this station or of a diagram holding it."""
        if state is None:
            self.robot_ports.initialize(root)
        else:
            self.robot_ports.set_state(root, state)


def MakeRoomStation(
    scene: Scene,
    robot: Union[Robot, str] = "single",
    limits: Optional[PlantLimits] = None,
    cameras: Optional[Mapping[str, PinholeCameraConfig]] = None,
    initial_state: Optional[npt.ArrayLike] = None,
    name: str = STATION_NAME,
    mounts: Optional[Mapping[str, RigidTransform]] = None,
    render_engine: Optional[RenderEngine] = None,
) -> RoomStation:
    """The room (SceneGraph, VTK renderer, the scene's geometry), the robot and its cameras.

    Args:
        scene: the loaded room (`scene.load_scene`).
        robot: a `robots.robot.Robot`, or the name of one with its default model
            ("single", "double", "dubins", "quadrotor", "diff-drive").
        limits: with a robot's name, its model's limits; None for the robot's defaults.
        cameras: camera name -> optics, each mounted at the camera frame's origin looking along
            +x; None for `default_cameras()`. Names become port prefixes.
        initial_state: the robot's top-level state to start at; None for zeros.
        name: the diagram's name.
        mounts: camera name -> X_BS, its pose on the camera frame (a `rig.CameraRig`'s
            mounts); a camera not named here looks along +x from the frame's origin.
        render_engine: `drake_render.make_scene_render_engine(scene)`, the room's meshes loaded
            once for many stations (same images); None loads them here.

    Returns:
        The station (ports in the module docstring). Its systems are reachable by name:
        `station_plant(station)` (a planar robot's), `station_scene_graph(station)`,
        `station_camera(station, name)`; the robot as `station.robot`.
    """
    if isinstance(robot, str):
        robot = make_robot(robot, None, limits)
    cameras = default_cameras() if cameras is None else dict(cameras)
    builder = DiagramBuilder()
    scene_graph = SceneGraph()
    builder.AddSystem(scene_graph)
    scene_graph.set_name(SCENE_GRAPH_NAME)
    add_renderer(scene_graph, render_engine)
    # An engine that holds the room already renders it: the room's perception role here
    # would register it a second time.
    add_scene_geometry(
        scene_graph,
        scene,
        roles=("perception", "illustration") if render_engine is None else ("illustration",),
    )

    # A planar plant keeps its own name ("single_plant", ...): it names its SceneGraph source,
    # and with it the robot's path in Meshcat (the quadrotor's source is "quadrotor").
    ports = robot.add_to_builder(builder, scene_graph, initial_state)
    builder.ExportInput(ports.command, "command")
    builder.ExportOutput(ports.state, "state")
    builder.ExportOutput(ports.full_state, "full_state")
    builder.ExportOutput(ports.tracking_error, "tracking_error")
    builder.ExportOutput(ports.body_pose, "body_pose")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")

    assert ports.camera_frame_id is not None  # Registered with scene_graph just above.
    for camera_name, camera_config in cameras.items():
        sensor = add_rgbd_sensor(
            builder,
            scene_graph,
            ports.camera_frame_id,
            camera_config,
            camera_name,
            (mounts or {}).get(camera_name),
        )
        builder.ExportOutput(sensor.depth_image_32F_output_port(), f"{camera_name}.depth_image")
        builder.ExportOutput(sensor.color_image_output_port(), f"{camera_name}.color_image")

    station = RoomStation(builder, robot, ports)
    station.set_name(name)
    return station


def station_plant(station: Diagram) -> PlanarRobotPlant:
    """The planar robot plant inside a `MakeRoomStation` diagram (a planar robot's)."""
    plants = [s for s in station.GetSystems() if isinstance(s, PlanarRobotPlant)]
    if len(plants) != 1:
        raise ValueError(f"{station.get_name()} holds {len(plants)} planar plants, not one")
    return plants[0]


def station_scene_graph(station: Diagram) -> SceneGraph:
    """The SceneGraph inside a `MakeRoomStation` diagram."""
    return cast(SceneGraph, station.GetSubsystemByName(SCENE_GRAPH_NAME))


def station_camera(station: Diagram, name: str) -> RgbdSensor:
    """The RgbdSensor `name` inside a `MakeRoomStation` diagram."""
    return cast(RgbdSensor, station.GetSubsystemByName(name))
