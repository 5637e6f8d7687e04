"""The simulator as a ROS 2 robot: the room, the robot and its rig's depth cameras in real time.

    python -m diagrams.room1_sim_robot --rig front --duration 20 --out out/sim_robot &
    python -m diagrams.ros2_filter --predictor ground-truth --rig front --duration 20 &
    python tools/ros2_scripted_teleop.py --speed 1.0 --duration 15

Publishes each rig camera's `<camera>/depth/image_raw` (sensor_msgs/Image 32FC1) and
`<camera>/depth/camera_info`, and `odom` (nav_msgs/Odometry) at 10 Hz just after the robot
moves; takes `cmd_vel_out` (geometry_msgs/TwistStamped: the filter node's output;
`--cmd-vel-topic`); a command older than `--cmd-vel-timeout` (or none yet) brakes the robot.
Stamps are the wall clock (ROS time). `--out` gets log.csv (the true pose, true depth and
clearance per tick) and metrics.json (collided, min_true_clearance_m, stop_distance_m, ...),
however the run ends. DDS is bound to the loopback interface unless `--dds-interface` names
another; `ROS_DOMAIN_ID` is honoured.
"""

import argparse
import json
import math
import sys
import time
from typing import List, Optional, Tuple

from nerfcbf_drake.config import TeleopConfig, load_config
from nerfcbf_drake.errors import (
    ArgumentParser,
    UserError,
    cli_main,
    interrupt_exit_code,
    terminate_as_interrupt,
)
from nerfcbf_drake.evaluation.metrics import json_safe
from nerfcbf_drake.options import FlagBinding, add_flags, apply_flags

# The TeleopConfig options that describe the robot and its room (the filter's are the node's).
ROBOT_OPTIONS = (
    "robot",
    "model",
    "rig",
    "scene",
    "scene_up",
    "start",
    "duration",
    "out",
    "allow_unsafe_start",
)


def make_parser() -> Tuple[argparse.ArgumentParser, List[FlagBinding]]:
    p = ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", help="YAML TeleopConfig (robot, rig, scene, start, boxes)")
    bindings = add_flags(p, TeleopConfig, keys=lambda spec: spec.key in ROBOT_OPTIONS)
    p.add_argument(
        "--dds-interface",
        default="lo",
        help="network interface DDS binds to (default lo: this machine only; '' for "
        "Cyclone's own configuration: CYCLONEDDS_URI, else every interface)",
    )
    p.add_argument("--cmd-vel-topic", default="cmd_vel_out", help="the command the robot takes")
    p.add_argument("--odom-topic", default="odom")
    p.add_argument(
        "--cmd-vel-timeout",
        type=float,
        default=0.1,
        help="seconds; older -> brake (default: one control period, each command moves the "
        "robot once)",
    )
    return p, bindings


@cli_main
def main(argv: Optional[List[str]] = None) -> int:
    """Exit status 0 (its duration), 130 (Ctrl-C), 143 (SIGTERM), 2 (a bad flag or config:
    one line); the outputs are written in each case once the simulation ran."""
    parser, bindings = make_parser()
    args = parser.parse_args(argv)
    config = apply_flags(args, load_config(args.config), bindings).validate()
    if not args.cmd_vel_timeout > 0:
        raise UserError(f"--cmd-vel-timeout must be > 0, got {args.cmd_vel_timeout}")

    from pydrake.systems.analysis import Simulator

    from nerfcbf_drake.cache import check_writable
    from nerfcbf_drake.ros2.dds import DdsInterface
    from nerfcbf_drake.ros2.robot import MakeSimRobotDiagram, SimRobotTopics
    from nerfcbf_drake.scenes.boxes import scene_with_boxes
    from nerfcbf_drake.scenes.scene import default_start_pose, load_scene
    from nerfcbf_drake.sensing.rig import make_rig
    from nerfcbf_drake.sim.diagram import rig_camera_names
    from nerfcbf_drake.sim.preflight import check_start_pose

    config = config.resolved()
    scene = scene_with_boxes(load_scene(config.scene or None, up=config.scene_up), config.boxes)
    check_start_pose(
        scene, config.start or default_start_pose(scene), allow_unsafe=config.allow_unsafe_start
    )
    if config.out:
        check_writable(config.out, "output directory (--out)")
    names = rig_camera_names(make_rig(config.rig))
    topics = SimRobotTopics.for_cameras(names, args.odom_topic, args.cmd_vel_topic)
    interface = DdsInterface(args.dds_interface)
    robot = MakeSimRobotDiagram(
        config,
        interface,
        topics,
        cmd_vel_timeout=args.cmd_vel_timeout,
        stamp=lambda t: time.time(),  # ROS time: the wall clock.
        scene=scene,
    )
    print(
        f"room1_sim_robot: domain {interface.domain_id} on "
        f"{args.dds_interface or 'every interface'}; {topics.cmd_vel} -> "
        f"{', '.join(topics.depth + topics.camera_info)}, {topics.odom}",
        flush=True,
    )
    simulator = Simulator(robot.diagram)
    robot.initialize(simulator.get_mutable_context())
    simulator.set_target_realtime_rate(1.0)
    simulator.Initialize()
    status, code, started = "completed", 0, time.monotonic()
    try:
        with terminate_as_interrupt():
            if math.isfinite(config.duration):
                simulator.AdvanceTo(config.duration)
            else:
                while True:
                    simulator.AdvanceTo(simulator.get_context().get_time() + 1.0)
    except KeyboardInterrupt as e:
        status, code = "interrupted", interrupt_exit_code(e)
    finally:
        extra = {
            "status": status,
            "sim_s": simulator.get_context().get_time(),
            "wall_s": time.monotonic() - started,
        }
        if config.out:
            metrics = robot.write_outputs(config.out, simulator.get_context(), extra)
        else:
            metrics = {**robot.metrics(simulator.get_context()), **extra}
        print(json.dumps(json_safe(metrics), indent=2), flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
