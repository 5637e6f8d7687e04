"""A scripted robot for `diagrams.ros2_filter`, in its own process: publishes a constant depth
image (1 m ahead) and odometry at 30 Hz and a nominal forward command at 10 Hz on the node's
default topics, for SECONDS, reads what the node publishes, and prints a JSON summary.

    python -m diagrams.ros2_filter --predictor ground-truth --rig front --duration 25 &
    python tools/ros2_scripted_robot.py 15

Both on loopback (`DdsInterface`'s default) and `ROS_DOMAIN_ID` (export the same in both).
"""

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nerfcbf_drake.ros2 import dds  # noqa: E402
from nerfcbf_drake.ros2 import messages as m  # noqa: E402

POSE = [-2.0795, 0.19, -0.408, 1.5708]  # Room1's default start.


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
    interface = dds.DdsInterface()
    depth_writer = interface.writer("cbf_camera/depth/image_raw", m.IMAGE, dds.sensor_qos())
    odom_writer = interface.writer("odom", m.ODOMETRY, dds.sensor_qos())
    cmd_writer = interface.writer("cmd_vel_in", m.TWIST_STAMPED)
    commands = interface.reader("cmd_vel_out", m.TWIST_STAMPED)
    states = interface.reader("safety_filter/state", m.DIAGNOSTIC_ARRAY)
    if not depth_writer.wait_for_readers(1, 60):
        print("no filter node on this domain", file=sys.stderr)
        return 1
    depth = np.full((68, 120), 1.0, np.float32)
    forward, health = [], []
    start, k = time.time(), 0
    while time.time() - start < seconds:
        now = time.time()
        depth_writer.write(m.depth_to_image(depth, now, "cbf_camera_optical_frame"))
        odom_writer.write(m.state_to_odometry(POSE, now))
        if k % 3 == 0:
            cmd_writer.write(m.command_to_twist_stamped([0.5, 0.0, 0.0], now))
        forward += [msg.twist.linear.x for msg in commands.take_messages()]
        health += [m.diagnostics_to_filter_state(s, ["h"]).health for s in states.take_messages()]
        k += 1
        time.sleep(max(0.0, start + k / 30 - time.time()))
    summary = {
        "seconds": seconds,
        "commands": len(forward),
        "commands_passing_the_nominal": int(np.sum(np.isclose(forward, 0.5))),
        "states": len(health),
        "states_healthy": health.count("ok"),
        "first_unhealthy": next((h for h in health if h != "ok"), None),
    }
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
