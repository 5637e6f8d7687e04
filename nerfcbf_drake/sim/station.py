"""The room station: the room, the robot plant and its cameras as one sub-diagram.

In the manner of Drake's `MakeHardwareStation` (RussTedrake/manipulation, station.py): what a
real robot in a real room would give a controller is one Diagram with named ports, and the
safety filter, the SLAM system, the ground-truth logging and the viewers are added around it by
port name (`diagram.build_teleop_diagram` composes them).

    MakeRoomStation(scene, "single", cameras={"cbf_camera": ..., "display_camera": ...})

    command ─> plant ──> state, body_pose
                 └─ geometry_pose ─> SceneGraph (room, VTK renderer) ─> query_object
                                          └─> RgbdSensor per camera ─> <camera>.depth_image
                                                                       <camera>.color_image

Ports (sizes for a plant with n states and m commands):
  input  `command`               vector, m: the command the plant applies at the next tick;
  output `state`                 vector, n: the plant's true state [x, y, z, yaw(, vx, vy)];
  output `body_pose`             RigidTransform X_WB of the robot body;
  output `query_object`          SceneGraph's QueryObject (for viewers and renders);
  output `<camera>.depth_image`  ImageDepth32F from each camera on the body;
  output `<camera>.color_image`  ImageRgba8U from the same camera.
"""

from typing import Mapping, Optional, Sequence, cast

from pydrake.geometry import RenderEngine, SceneGraph
from pydrake.math import RigidTransform
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.sensors import RgbdSensor

from nerfcbf_drake.robots.dynamics import PlantLimits
from nerfcbf_drake.robots.plants import PlanarRobotPlant, make_plant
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
    plant: PlanarRobotPlant,
    camera_config: PinholeCameraConfig,
    name: str,
    X_BS: Optional[RigidTransform] = None,
) -> RgbdSensor:
    """Mounts an RgbdSensor on the robot body at X_BS (default `camera.X_BC`: optical centre
    at the body origin, looking along +x)."""
    assert plant.body_frame_id is not None  # A plant built with a scene_graph has one.
    sensor = RgbdSensor(
        plant.body_frame_id,
        X_BC if X_BS is None else X_BS,
        camera_config.color_camera(),
        camera_config.depth_camera(),
    )
    builder.AddSystem(sensor)
    sensor.set_name(name)
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    return sensor


def MakeRoomStation(
    scene: Scene,
    dynamics: str = "single",
    limits: Optional[PlantLimits] = None,
    cameras: Optional[Mapping[str, PinholeCameraConfig]] = None,
    initial_state: Optional[Sequence[float]] = None,
    name: str = STATION_NAME,
    mounts: Optional[Mapping[str, RigidTransform]] = None,
    render_engine: Optional[RenderEngine] = None,
) -> Diagram:
    """The room (SceneGraph, VTK renderer, the scene's geometry), the plant and its cameras.

    Args:
        scene: the loaded room (`scene.load_scene`).
        dynamics: the plant, a name in `dynamics.MODELS` ("single", "double", "dubins").
        limits: the plant's limits; None for the defaults.
        cameras: camera name -> optics, each mounted at the body origin looking along +x;
            None for `default_cameras()`. Names become port prefixes.
        initial_state: the plant's default state; None for zeros.
        name: the diagram's name.
        mounts: camera name -> X_BS, its pose on the body (a `rig.CameraRig`'s mounts); a
            camera not named here looks along +x from the body origin.
        render_engine: `drake_render.make_scene_render_engine(scene)`, the room's meshes loaded
            once for many stations (same images); None loads them here.

    Returns:
        The station Diagram (ports in the module docstring). Its systems are reachable by
        name: `station_plant(station)`, `station_scene_graph(station)`,
        `station_camera(station, name)`.
    """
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

    # The plant keeps its own name ("single_plant", ...): it names its SceneGraph source, and
    # with it the robot's path in Meshcat.
    plant = make_plant(dynamics, limits, initial_state=initial_state, scene_graph=scene_graph)
    builder.AddSystem(plant)
    assert plant.source_id is not None  # Registered with scene_graph just above.
    builder.Connect(
        plant.GetOutputPort("geometry_pose"), scene_graph.get_source_pose_port(plant.source_id)
    )
    builder.ExportInput(plant.GetInputPort("command"), "command")
    builder.ExportOutput(plant.GetOutputPort("state"), "state")
    builder.ExportOutput(plant.GetOutputPort("pose"), "body_pose")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")

    for camera_name, camera_config in cameras.items():
        sensor = add_rgbd_sensor(
            builder, scene_graph, plant, camera_config, camera_name, (mounts or {}).get(camera_name)
        )
        builder.ExportOutput(sensor.depth_image_32F_output_port(), f"{camera_name}.depth_image")
        builder.ExportOutput(sensor.color_image_output_port(), f"{camera_name}.color_image")

    station = builder.Build()
    station.set_name(name)
    return station


def station_plant(station: Diagram) -> PlanarRobotPlant:
    """The robot plant inside a `MakeRoomStation` diagram."""
    plants = [s for s in station.GetSystems() if isinstance(s, PlanarRobotPlant)]
    if len(plants) != 1:
        raise ValueError(f"{station.get_name()} holds {len(plants)} robot plants, not one")
    return plants[0]


def station_scene_graph(station: Diagram) -> SceneGraph:
    """The SceneGraph inside a `MakeRoomStation` diagram."""
    return cast(SceneGraph, station.GetSubsystemByName(SCENE_GRAPH_NAME))


def station_camera(station: Diagram, name: str) -> RgbdSensor:
    """The RgbdSensor `name` inside a `MakeRoomStation` diagram."""
    return cast(RgbdSensor, station.GetSubsystemByName(name))
