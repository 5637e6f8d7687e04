"""A scripted teleop in its own process: publishes a constant nominal command on `cmd_vel_in`
(geometry_msgs/TwistStamped, reliable, stamped with the wall clock) at 10 Hz for --duration
seconds, for the three-process loop (docs/ros2.md):

    python -m diagrams.room1_sim_robot --rig front --duration 20 --out out/sim_robot &
    python -m diagrams.ros2_filter --predictor ground-truth --rig front --duration 20 &
    python tools/ros2_scripted_teleop.py --speed 1.0 --duration 15

It waits (up to --wait seconds) for a reader of the topic (the filter node) before it starts,
and prints a JSON summary: commands sent, and the filtered commands it saw on `cmd_vel_out`.
On loopback (`DdsInterface`'s default) and `ROS_DOMAIN_ID` (export the same in every process).
"""

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nerfcbf_drake.ros2 import dds  # noqa: E402
from nerfcbf_drake.ros2 import messages as m  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--speed", type=float, default=1.0, help="forward, m/s")
    p.add_argument("--yaw-rate", type=float, default=0.0, help="rad/s")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of commands")
    p.add_argument("--rate", type=float, default=10.0, help="Hz")
    p.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the node")
    p.add_argument("--cmd-vel-in", default="cmd_vel_in")
    p.add_argument("--cmd-vel-out", default="cmd_vel_out")
    args = p.parse_args()
    interface = dds.DdsInterface()
    writer = interface.writer(args.cmd_vel_in, m.TWIST_STAMPED)
    filtered = interface.reader(args.cmd_vel_out, m.TWIST_STAMPED)
    if not writer.wait_for_readers(1, args.wait):
        print(f"no reader of {args.cmd_vel_in} on this domain", file=sys.stderr)
        return 1
    command = [args.speed, 0.0, args.yaw_rate]
    seen, sent, start = [], 0, time.time()
    while time.time() - start < args.duration:
        writer.write(m.command_to_twist_stamped(command, time.time()))
        sent += 1
        seen += [msg.twist.linear.x for msg in filtered.take_messages()]
        time.sleep(max(0.0, start + sent / args.rate - time.time()))
    summary = {
        "sent": sent,
        "filtered_seen": len(seen),
        "filtered_forward_max": max(seen, default=None),
        "filtered_forward_last": seen[-1] if seen else None,
    }
    print(json.dumps(summary, indent=2), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
