"""Replay a recorded ROS 2 bag through the safety filter and write what it would have published.

    python -m diagrams.replay run.mcap --out out/replay
    python -m diagrams.replay BAG --out DIR --config robot.yaml --predictor nerf --map map.pt \\
        --depth-topic /camera/depth/image_raw --odom-topic /odom --cmd-vel-in-topic /cmd_vel

BAG is an MCAP file or a rosbag2 (a directory or file, sqlite3 or MCAP). A recording made with
`--record` carries its run's config, so the same filter is rebuilt; any other bag needs
`--config` (robot, controller, rig, scene or map) and its topics mapped by the flags. The
filter's foresight is the recorded run's predictor unless `--predictor` names another
(nerfcbf_drake/ros2/replay.py says why a bag alone cannot provide it). DIR gets replay.mcap
(/cmd_vel_out and /safety_filter/state), commands.csv and summary.json.
"""

import json
import sys

from nerfcbf_drake.errors import ArgumentParser, cli_main
from nerfcbf_drake.evaluation.metrics import json_safe


@cli_main
def main(argv=None):
    """Exit status 0, or 2 with one `error:` line for a bad bag, topic, config or --out."""
    parser = ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("bag", help="MCAP file or rosbag2 directory")
    parser.add_argument("--out", required=True, help="directory for the replay's outputs")
    parser.add_argument("--config", help="YAML TeleopConfig (default: the recording's own)")
    parser.add_argument(
        "--predictor",
        choices=("ground-truth", "nerf"),
        help="the filter's foresight (default: the recorded run's)",
    )
    parser.add_argument("--map", default="", help="NeRF map file for --predictor nerf")
    parser.add_argument(
        "--depth-topic",
        action="append",
        default=[],
        help="depth topic of each rig camera, in rig order (repeat; default: the recording's)",
    )
    parser.add_argument("--odom-topic", default="/odom", help="nav_msgs/Odometry: the state")
    parser.add_argument(
        "--cmd-vel-in-topic", default="/cmd_vel_in", help="TwistStamped: the nominal command"
    )
    args = parser.parse_args(argv)

    from nerfcbf_drake.ros2.replay import ReplayTopics, bag_config, read_bag, replay

    bag = read_bag(args.bag)  # --out is made only once the bag's inputs are read.
    config = bag_config(bag, args.config)
    topics = None
    if args.depth_topic or args.odom_topic != "/odom" or args.cmd_vel_in_topic != "/cmd_vel_in":
        if not args.depth_topic:
            parser.error("--odom-topic / --cmd-vel-in-topic need --depth-topic too")
        topics = ReplayTopics(args.depth_topic, args.odom_topic, args.cmd_vel_in_topic)
    result = replay(bag, args.out, config, args.predictor or "", args.map, topics)
    print(json.dumps(json_safe(result.summary), indent=2), flush=True)
    print(f"wrote {args.out}/replay.mcap, commands.csv and summary.json", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
