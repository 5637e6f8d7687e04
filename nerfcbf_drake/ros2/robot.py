"""The simulator as a ROS 2 robot (`diagrams.room1_sim_robot`): the room station publishes
what a real robot's drivers would and takes the velocity command a real base takes, so the
filter node and a teleop can run beside it as separate processes.

    cmd_vel (TwistStamped) ─> CommandWatchdog ─> room station ─> <camera>.depth_image ─> Image
                              (timeout: brake)   (plant, rig)    state ──> Odometry, CameraInfo
                                                       └─> SimRobotLog (true pose, clearance)

Each rig camera's depth (`32FC1`) and camera info and the odometry are published every
`publish_period` just after the plant moves (the image shows the state the odometry says);
the command is taken just before the plant's tick. A command older than `cmd_vel_timeout` (or
none yet) is the model's brake command (zero velocity for the single integrator), as a base
driver's `cmd_vel_timeout` does. The default is one control period: each command moves the
robot once, so a command that misses a tick (the node's tick ran late) brakes that tick
instead of the previous command moving the robot again from a state it was not decided for,
and the late command then acts on the state it was decided for. The true pose and the true
clearance (the scene's mesh, the evaluator the in-process loop uses) are logged at each tick
and never published.
"""

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.evaluation.collision import swept_body_check, swept_check
from nerfcbf_drake.evaluation.metrics import (
    TRUTH_NAMES,
    BodyTrajectory,
    GroundTruthEvaluator,
    write_json,
)
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.ros2.dds import DdsInterface, command_qos, sensor_qos
from nerfcbf_drake.ros2.systems import DdsPublisherSystem, DdsSubscriberSystem, MessageEncoder
from nerfcbf_drake.safety.filter import depth_image_to_array
from nerfcbf_drake.scenes.boxes import scene_with_boxes
from nerfcbf_drake.scenes.scene import Scene, default_start_pose, load_scene
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.sensing.rig import make_rig
from nerfcbf_drake.sim.diagram import rig_camera_names, rig_station_cameras
from nerfcbf_drake.sim.station import MakeRoomStation, RoomStation
from nerfcbf_drake.timing import CONTROL_PERIOD_S, PLANT_OFFSET_S, SENSOR_CAPTURE_OFFSET_S

COMMAND_POLL_PERIOD_S = 0.01  # The command subscriber's polls (receive-time resolution)...
COMMAND_POLL_OFFSET_S = PLANT_OFFSET_S - 0.0005  # ...one of them just before the plant moves.


@dataclass
class SimRobotTopics:
    """The sim robot's ROS 2 topics (`depth`, `camera_info`: one per rig camera, in rig
    order). The defaults are those `diagrams.ros2_filter` reads and writes."""

    depth: List[str]
    camera_info: List[str]
    odom: str = "odom"
    cmd_vel: str = "cmd_vel_out"  # The filter node's output.

    @staticmethod
    def for_cameras(
        names: List[str], odom: str = "odom", cmd_vel: str = "cmd_vel_out"
    ) -> "SimRobotTopics":
        """`<camera>/depth/image_raw` and `<camera>/depth/camera_info` per camera name."""
        return SimRobotTopics(
            [f"{n}/depth/image_raw" for n in names],
            [f"{n}/depth/camera_info" for n in names],
            odom,
            cmd_vel,
        )


class DepthImageEncoder(LeafSystem):
    """Output `message` (sensor_msgs/Image 32FC1, metres) of input `depth_image`
    (ImageDepth32F), stamped `stamp(t)` in `frame_id`."""

    def __init__(self, stamp: Callable[[float], float], frame_id: str) -> None:
        super().__init__()
        self.set_name(f"depth_encoder({frame_id})")
        self.stamp, self.frame_id = stamp, frame_id
        self._port = self.DeclareAbstractInputPort(
            "depth_image", AbstractValue.Make(ImageDepth32F())
        )
        self.DeclareAbstractOutputPort("message", lambda: AbstractValue.Make(None), self._calc)  # type: ignore[arg-type]

    def _calc(self, context: Context, output: Any) -> None:
        image: Any = self._port.Eval(context)
        depth = depth_image_to_array(image)
        output.set_value(m.depth_to_image(depth, self.stamp(context.get_time()), self.frame_id))


class CommandWatchdog(LeafSystem):
    """Output `command`: the newest `cmd_vel` (inputs `message`, `receive_time`: a
    `DdsSubscriberSystem`'s), or the model's brake command at input `state` when there is
    none yet or it is older than `timeout` seconds; output `fresh` [1] or [0] says which,
    `age` the seconds since the newest command was taken (NaN before any)."""

    def __init__(self, model: PlanarModel, timeout: float) -> None:
        super().__init__()
        self.set_name("command_watchdog")
        self.model, self.timeout = model, float(timeout)
        self._message = self.DeclareAbstractInputPort("message", AbstractValue.Make(None))
        self._received = self.DeclareVectorInputPort("receive_time", 1)
        self._state = self.DeclareVectorInputPort("state", model.state_size)
        self.DeclareVectorOutputPort("command", model.command_size, self._calc_command)
        self.DeclareVectorOutputPort("fresh", 1, self._calc_fresh)
        self.DeclareVectorOutputPort("age", 1, self._calc_age)

    def _fresh(self, context: Context) -> Optional[Any]:
        message = self._message.Eval(context)
        received = float(np.asarray(self._received.Eval(context))[0])
        if message is None or not context.get_time() - received <= self.timeout:
            return None  # NaN (never received) fails the comparison too.
        return message

    # pydrake's stubs type outputs as object: Any here.
    def _calc_command(self, context: Context, output: Any) -> None:
        message = self._fresh(context)
        if message is None:
            state = np.asarray(self._state.Eval(context), np.float64)
            output.SetFromVector(self.model.brake_command(state, CONTROL_PERIOD_S))
            return
        output.SetFromVector(m.twist_stamped_to_command(message, self.model.command_size)[0])

    def _calc_fresh(self, context: Context, output: Any) -> None:
        output.SetAtIndex(0, 0.0 if self._fresh(context) is None else 1.0)

    def _calc_age(self, context: Context, output: Any) -> None:
        received = float(np.asarray(self._received.Eval(context))[0])
        output.SetAtIndex(0, context.get_time() - received)  # NaN: none yet.


LOG_COLUMNS = ("t", "x", "y", "z", "yaw", *TRUTH_NAMES, "command_fresh", "command_age_s")


class SimRobotLog(LeafSystem):
    """Records at each tick, after the move: the true state, `truth` (a
    `GroundTruthEvaluator`'s), whether the command the robot moved on was fresh and how long
    before the move it was taken (`CommandWatchdog`'s `fresh`, `age` at the move)."""

    def __init__(self, state_size: int, period: float = CONTROL_PERIOD_S) -> None:
        super().__init__()
        self.set_name("sim_robot_log")
        self.rows: List[List[float]] = []
        self._state = self.DeclareVectorInputPort("state", state_size)
        self._truth = self.DeclareVectorInputPort("truth", len(TRUTH_NAMES))
        self._fresh = self.DeclareVectorInputPort("fresh", 1)
        self._age = self.DeclareVectorInputPort("age", 1)
        self._moved_on = self.DeclareDiscreteState(2)  # [fresh, age] at the move.
        self.DeclarePeriodicDiscreteUpdateEvent(period, PLANT_OFFSET_S, self._at_move)
        self.DeclarePeriodicPublishEvent(period, SENSOR_CAPTURE_OFFSET_S, self._record)

    def _at_move(self, context: Any, state: Any) -> None:
        fresh = float(np.asarray(self._fresh.Eval(context))[0])
        age = float(np.asarray(self._age.Eval(context))[0])
        state.get_mutable_vector(0).SetFromVector([fresh, age])

    def _record(self, context: Any) -> None:
        x = np.asarray(self._state.Eval(context), np.float64)
        truth = np.asarray(self._truth.Eval(context), np.float64)
        moved_on = context.get_discrete_state(self._moved_on).get_value()
        self.rows.append([context.get_time(), *x[:4], *truth, *moved_on])

    def table(self) -> Dict[str, np.ndarray]:
        """{column: values} of the rows so far."""
        array = np.array(self.rows, np.float64).reshape(-1, len(LOG_COLUMNS))
        return {name: array[:, i] for i, name in enumerate(LOG_COLUMNS)}


@dataclass
class SimRobot:
    """Handles to a built sim robot's systems."""

    diagram: Diagram
    station: RoomStation
    scene: Scene
    start_state: np.ndarray
    topics: SimRobotTopics
    cameras: List[PinholeCameraConfig]  # The rig's, in the order of `topics.depth`.
    watchdog: CommandWatchdog
    command: DdsSubscriberSystem
    evaluator: GroundTruthEvaluator
    log: SimRobotLog
    publishers: Dict[str, DdsPublisherSystem] = field(default_factory=dict)  # Topic -> system.
    body_trajectory: Optional[BodyTrajectory] = None  # A tracked robot's true body at 100 Hz.

    def initialize(self, context: Context) -> None:
        """Puts the robot at its start state in `context` (the diagram's)."""
        self.station.initialize(context, self.start_state)

    def metrics(self, context: Context) -> Dict[str, Any]:
        """Ground truth of the run so far: `collided`, `min_true_clearance_m` (the swept path,
        as the in-process loop's metrics), `stop_distance_m` (the true clearance at the last
        tick: where a forward run at a wall stopped), `travelled_m`, the ticks and how many
        moved on a fresh command, the commands received (`context`: the diagram's)."""
        count = self.command.GetOutputPort("count").Eval(self.command.GetMyContextFromRoot(context))
        received = {"commands_received": int(np.asarray(count)[0])}
        table = self.log.table()
        if len(table["t"]) == 0:
            return {"steps": 0, **received}
        positions = np.stack([table[k] for k in ("x", "y", "z")], axis=1)
        mesh = self.evaluator.mesh_distance
        trajectory = self.body_trajectory
        if trajectory is not None and trajectory.times:
            spheres = [(s.centre, s.radius) for s in self.station.robot.collision.spheres]
            swept = swept_body_check(mesh, trajectory.array(), spheres)
        else:
            start = np.asarray(self.start_state[:3], np.float64)[None]
            swept = swept_check(mesh, np.concatenate([start, positions]), BODY_RADIUS)
        return {
            "collided": swept.collided,
            "min_true_clearance_m": swept.min_clearance,
            "stop_distance_m": float(table["true_clearance"][-1]),
            "min_true_depth_m": float(np.min(table["true_min_depth"])),
            "travelled_m": float(np.linalg.norm(positions[-1] - self.start_state[:3])),
            "final_pose": [float(table[k][-1]) for k in ("x", "y", "z", "yaw")],
            "start_pose": [float(v) for v in self.start_state[:4]],
            "steps": int(len(table["t"])),
            "fresh_command_steps": int(np.sum(table["command_fresh"] > 0.5)),
            **received,
        }

    def write_outputs(
        self, out_dir: str, context: Context, extra: Dict[str, Any]
    ) -> Dict[str, Any]:
        """Writes `log.csv` (one row per tick: true pose, true depth and clearance, command
        fresh) and `metrics.json` (`metrics()`, `extra`) to `out_dir`; returns the metrics."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        table = self.log.table()
        with open(out / "log.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(LOG_COLUMNS)
            for row in zip(*(table[k] for k in LOG_COLUMNS)):
                writer.writerow([repr(float(v)) for v in row])
        metrics = {**self.metrics(context), **extra}
        write_json(out / "metrics.json", metrics)
        return metrics


def MakeSimRobotDiagram(
    config: TeleopConfig,
    interface: DdsInterface,
    topics: Optional[SimRobotTopics] = None,
    cmd_vel_timeout: float = CONTROL_PERIOD_S,
    publish_period: float = CONTROL_PERIOD_S,
    stamp: Callable[[float], float] = lambda t: t,
    scene: Optional[Scene] = None,
) -> SimRobot:
    """The room station of `config` (scene, robot, rig, start) as a ROS 2 robot on
    `interface` (`topics`: default `SimRobotTopics.for_cameras` of the rig's station cameras;
    `stamp`: context time -> header stamp, the wall clock for ROS time)."""
    config = config.validate().resolved()
    loaded = scene or load_scene(config.scene or None, up=config.scene_up)
    scene = scene_with_boxes(loaded, config.boxes)
    rig = make_rig(config.rig)
    names = rig_camera_names(rig)
    topics = topics or SimRobotTopics.for_cameras(names)
    if len(topics.depth) != len(names) or len(topics.camera_info) != len(names):
        raise ValueError(f"rig {config.rig} has {len(names)} cameras: one topic each")
    cameras, mounts = rig_station_cameras(rig)
    robot = config.make_robot()
    model = robot.model
    start_state = np.zeros(model.state_size)
    start_state[:4] = np.asarray(config.start or default_start_pose(scene), np.float64)

    builder = DiagramBuilder()
    station = MakeRoomStation(scene, robot, None, cameras, start_state, mounts=mounts)
    builder.AddSystem(station)
    publishers: Dict[str, DdsPublisherSystem] = {}

    def publish(port: Any, topic: str, msgtype: str) -> None:
        publisher = DdsPublisherSystem(
            interface, topic, msgtype, sensor_qos(), publish_period, SENSOR_CAPTURE_OFFSET_S
        )
        builder.AddSystem(publisher)
        builder.Connect(port, publisher.GetInputPort("message"))
        publishers[topic] = publisher

    for name, depth_topic, info_topic in zip(names, topics.depth, topics.camera_info):
        frame = f"{name}_optical_frame"
        encoder = builder.AddSystem(DepthImageEncoder(stamp, frame))
        builder.Connect(station.GetOutputPort(f"{name}.depth_image"), encoder.get_input_port(0))
        publish(encoder.GetOutputPort("message"), depth_topic, m.IMAGE)
        camera = cameras[name]
        info = builder.AddSystem(
            MessageEncoder(
                {},
                lambda t, camera=camera, frame=frame: m.camera_info(camera, stamp(t), frame),
                name=f"camera_info_encoder({name})",
            )
        )
        publish(info.GetOutputPort("message"), info_topic, m.CAMERA_INFO)
    odom = builder.AddSystem(
        MessageEncoder(
            {"state": model.state_size},
            lambda t, state: m.state_to_odometry(state, stamp(t)),
            name="odom_encoder",
        )
    )
    builder.Connect(station.GetOutputPort("state"), odom.GetInputPort("state"))
    publish(odom.GetOutputPort("message"), topics.odom, m.ODOMETRY)

    command = DdsSubscriberSystem(
        interface,
        topics.cmd_vel,
        m.TWIST_STAMPED,
        command_qos(),
        COMMAND_POLL_PERIOD_S,
        COMMAND_POLL_OFFSET_S,
    )
    builder.AddSystem(command)
    watchdog = CommandWatchdog(model, cmd_vel_timeout)
    builder.AddSystem(watchdog)
    builder.Connect(command.GetOutputPort("message"), watchdog.GetInputPort("message"))
    builder.Connect(command.GetOutputPort("receive_time"), watchdog.GetInputPort("receive_time"))
    builder.Connect(station.GetOutputPort("state"), watchdog.GetInputPort("state"))
    builder.Connect(watchdog.GetOutputPort("command"), station.GetInputPort("command"))

    tracked = not robot.plant_is_model
    evaluator = GroundTruthEvaluator(
        scene,
        rig.camera.depth_max,
        model.state_size,
        collision=robot.collision if tracked else None,
    )
    builder.AddSystem(evaluator)
    builder.Connect(
        station.GetOutputPort(f"{names[0]}.depth_image"), evaluator.GetInputPort("depth_image")
    )
    builder.Connect(station.GetOutputPort("state"), evaluator.GetInputPort("state"))
    log = SimRobotLog(model.state_size)
    builder.AddSystem(log)
    builder.Connect(station.GetOutputPort("state"), log.GetInputPort("state"))
    builder.Connect(evaluator.GetOutputPort("truth"), log.GetInputPort("truth"))
    builder.Connect(watchdog.GetOutputPort("fresh"), log.GetInputPort("fresh"))
    builder.Connect(watchdog.GetOutputPort("age"), log.GetInputPort("age"))
    trajectory: Optional[BodyTrajectory] = None
    if tracked:
        builder.Connect(station.GetOutputPort("body_pose"), evaluator.GetInputPort("body_pose"))
        trajectory = BodyTrajectory()
        builder.AddSystem(trajectory)
        builder.Connect(station.GetOutputPort("body_pose"), trajectory.GetInputPort("body_pose"))
    diagram = builder.Build()
    diagram.set_name("room1_sim_robot")
    return SimRobot(
        diagram,
        station,
        scene,
        start_state,
        topics,
        [cameras[name] for name in names],
        watchdog,
        command,
        evaluator,
        log,
        publishers,
        trajectory,
    )
