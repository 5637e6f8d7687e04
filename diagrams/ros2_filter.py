"""The safety filter as a ROS 2 node: depth, odometry and cmd_vel_in in; cmd_vel_out out.

    python -m diagrams.ros2_filter --config robot.yaml --predictor nerf --map map.pt
    python -m diagrams.ros2_filter --predictor ground-truth --duration 60   # beside the simulator

Subscribes `<camera>/depth/image_raw` (sensor_msgs/Image, 32FC1 or 16UC1; one per rig camera
the filter reads, or `--depth-topic` repeated), `odom` (nav_msgs/Odometry) and `cmd_vel_in`
(geometry_msgs/TwistStamped); publishes `cmd_vel_out` (TwistStamped) and
`safety_filter/state` (diagnostic_msgs/DiagnosticArray) once per tick, each tick run as soon as
a new frame of every camera and odometry have arrived (at most 20 Hz; without new frames,
one period after the last tick: `ros2.node.run_on_arrival`).
A depth or odometry source older than `--source-timeout` (or never received), stamps out of
order, or an image that does not fit brakes the robot, and the state names the input; a
nominal older than `--cmd-vel-timeout` reads as zero. DDS is bound to the loopback interface
unless `--dds-interface` names another; `ROS_DOMAIN_ID` is honoured. `--config` reads a YAML
TeleopConfig for the robot, rig, scene, map and filter settings (docs/ros2.md).
"""

import argparse
import dataclasses
import math
import sys
import time

from nerfcbf_drake.errors import ArgumentParser, UserError, cli_main


def make_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", help="YAML TeleopConfig: robot, rig, scene, map, cbf")
    p.add_argument("--robot", help="the robot (default: the config's)")
    p.add_argument("--rig", help="the depth camera rig (default: the config's)")
    p.add_argument("--predictor", choices=("ground-truth", "nerf"), help="the foresight")
    p.add_argument("--map", default="", help="NeRF map file (--predictor nerf)")
    p.add_argument(
        "--dds-interface",
        default="lo",
        help="network interface DDS binds to (default lo: this machine only; '' for "
        "Cyclone's own configuration: CYCLONEDDS_URI, else every interface)",
    )
    p.add_argument("--source-timeout", type=float, default=0.15, help="seconds (depth, odom)")
    p.add_argument("--cmd-vel-timeout", type=float, default=0.5, help="seconds (cmd_vel_in)")
    p.add_argument("--depth-topic", action="append", default=[], help="per rig camera (repeat)")
    p.add_argument(
        "--camera-info", action="store_true", help="check <depth topic>/../camera_info too"
    )
    p.add_argument("--odom-topic", default="odom")
    p.add_argument("--cmd-vel-in", default="cmd_vel_in")
    p.add_argument("--cmd-vel-out", default="cmd_vel_out")
    p.add_argument("--state-topic", default="safety_filter/state")
    p.add_argument(
        "--duration", type=float, default=math.inf, help="seconds (default: until Ctrl-C)"
    )
    return p


@cli_main
def main(argv=None):
    """Exit status 0 (its duration), 130 (Ctrl-C), 2 (a bad flag or config: one line)."""
    args = make_parser().parse_args(argv)
    for name in ("source_timeout", "cmd_vel_timeout", "duration"):
        value = getattr(args, name)
        if not value > 0 or math.isnan(value):
            raise UserError(f"--{name.replace('_', '-')} must be > 0, got {value}")

    from pydrake.systems.analysis import Simulator

    from nerfcbf_drake.config import load_config
    from nerfcbf_drake.ros2.dds import DdsInterface
    from nerfcbf_drake.ros2.node import (
        NodeTimeouts,
        NodeTopics,
        build_filter_node,
        run_on_arrival,
        wall_clock,
    )
    from nerfcbf_drake.sim.diagram import filter_depth_ports, make_filter, rig_camera_names

    config = load_config(args.config)
    if args.robot:
        config = dataclasses.replace(config, robot=args.robot)
    if args.rig:
        config = dataclasses.replace(config, rig=args.rig)
    if args.predictor:
        config = dataclasses.replace(config, predictor=args.predictor)
    if args.map:
        config = dataclasses.replace(config, map=args.map)
    config = config.validate().resolved()
    rig, model, controller = make_filter(config)
    read = filter_depth_ports(rig, controller)
    used = [i for i, _ in read]
    names = rig_camera_names(rig)
    depth = args.depth_topic or [f"{names[i]}/depth/image_raw" for i in used]
    if len(depth) != len(used):
        raise UserError(
            f"--depth-topic: the filter reads {len(used)} camera(s) of rig {config.rig}, "
            f"{len(depth)} topic(s) given"
        )
    topics = NodeTopics(
        depth=depth,
        camera_info=[t.rsplit("/", 1)[0] + "/camera_info" for t in depth]
        if args.camera_info
        else [],
        odom=args.odom_topic,
        cmd_vel_in=args.cmd_vel_in,
        cmd_vel_out=args.cmd_vel_out,
        state=args.state_topic,
    )
    interface = DdsInterface(args.dds_interface)
    node = build_filter_node(
        interface,
        controller,
        [rig.cameras[i].camera for i in used],
        [port for _, port in read],
        topics,
        NodeTimeouts(args.source_timeout, args.cmd_vel_timeout),
        stamp=lambda t: time.time(),  # ROS time: the wall clock.
        clock=wall_clock,  # Ages on the wall clock: ticks follow the frames (run_on_arrival).
    )
    print(
        f"ros2_filter: domain {interface.domain_id} on {args.dds_interface or 'every interface'}; "
        f"{', '.join(depth)}, {topics.odom}, {topics.cmd_vel_in} -> {topics.cmd_vel_out}, "
        f"{topics.state}",
        flush=True,
    )
    simulator = Simulator(node.diagram)
    simulator.Initialize()
    try:
        run_on_arrival(node, simulator, args.duration)
    except KeyboardInterrupt:
        print("\nstopped", flush=True)
        return 130
    print(
        f"published {node.cmd_vel_out.published} commands, withheld {node.late.withheld} "
        "decided too late",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
