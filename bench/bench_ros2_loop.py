"""The three-process ROS 2 loop's latency and stop distance, beside the in-process loop.

    python bench/bench_ros2_loop.py [--robot single,double] [--rounds 2] [--seconds 8]

Per robot and round it runs, on loopback with a domain of its own, `diagrams.room1_sim_robot`
(the simulator as a ROS 2 robot), `diagrams.ros2_filter` (the filter node, ground-truth
foresight) and `tools/ros2_scripted_teleop.py` (full speed at Room1's wall, front camera),
and in this process a monitor subscribing to the depth image and `cmd_vel_out`. The latency
of a filtered command is its header stamp (the node's wall clock at publication) minus the
stamp of the newest depth image stamped before it (the robot's wall clock at capture): the
image's stamp to the command's publication, delivery included. The baseline, in the same
run, is the in-process loop (`room1_teleop --headless`, same start, nominal and filter): its
`loop_total_ms`, sensing to command, which has no delivery. Stop distances are both true
clearances by the simulator's ground truth. Run it on an idle machine and quote the load
it prints.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from nerfcbf_drake.ros2 import dds  # noqa: E402
from nerfcbf_drake.ros2 import messages as m  # noqa: E402


def in_process(robot: str, seconds: float, out: Path) -> dict:
    """metrics.json of the in-process loop, same start, nominal and filter."""
    subprocess.run(
        [sys.executable, "-m", "diagrams.room1_teleop", "--headless", "--policy", "forward"]
        + ["--predictor", "ground-truth", "--rig", "front", "--robot", robot]
        + ["--duration", str(seconds), "--out", str(out)],
        cwd=REPO,
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return json.loads((out / "metrics.json").read_text())


def three_processes(robot: str, seconds: float, out: Path, domain: int) -> dict:
    """Latencies (s) of the node's commands and the sim robot's metrics.json."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONPATH=str(REPO))
    env.pop("CYCLONEDDS_URI", None)
    interface = dds.DdsInterface(domain_id=domain)
    depth = interface.reader("cbf_camera/depth/image_raw", m.IMAGE, dds.sensor_qos(50))
    commands = interface.reader("cmd_vel_out", m.TWIST_STAMPED, dds.command_qos(50))
    total = seconds + 6.0
    common = ["--robot", robot, "--rig", "front", "--duration", str(total)]
    logs, procs = [], []
    try:
        for name, args in (
            ("robot", ["-m", "diagrams.room1_sim_robot", *common, "--out", str(out / "r")]),
            ("node", ["-m", "diagrams.ros2_filter", "--predictor", "ground-truth", *common]),
        ):
            logs.append(open(out / f"{name}.txt", "w"))
            procs.append(
                subprocess.Popen(
                    [sys.executable, *args],
                    cwd=REPO,
                    env=env,
                    stdout=logs[-1],
                    stderr=subprocess.STDOUT,
                )
            )
        teleop = subprocess.Popen(
            [sys.executable, "tools/ros2_scripted_teleop.py", "--speed", "1.0"]
            + ["--duration", str(seconds), "--wait", "120"],
            cwd=REPO,
            env=env,
            stdout=subprocess.DEVNULL,
        )
        frames, sent = [], []
        while teleop.poll() is None:
            frames += [m.stamp_seconds(x.header.stamp) for x in depth.take_messages()]
            sent += [m.stamp_seconds(x.header.stamp) for x in commands.take_messages()]
            time.sleep(0.005)
        procs[0].terminate()  # The sim robot writes its metrics on SIGTERM.
        procs[0].wait(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)
        for log in logs:
            log.close()
    frames_a = np.sort(np.array(frames))
    latencies = []
    for stamp in sent:
        i = np.searchsorted(frames_a, stamp, side="right") - 1
        if i >= 0:
            latencies.append(stamp - frames_a[i])
    # Commands before the robot's first frame have nothing to be late for; commands the node
    # sent while it waited for frames (the teleop's first, the robot's last) are at most a
    # period after the newest: all are counted.
    return {
        "latency_s": latencies,
        "metrics": json.loads((out / "r" / "metrics.json").read_text()),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robot", default="single", help="comma-separated robots")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seconds", type=float, default=8.0, help="teleop seconds per round")
    p.add_argument("--out", help="JSON file for the summaries")
    args = p.parse_args()
    load = [os.getloadavg()]
    domain = 150 + os.getpid() % 50
    summaries = {}
    with tempfile.TemporaryDirectory() as tmp:
        for robot in args.robot.split(","):
            lat, stops, base_ms, base_stop = [], [], [], []
            for k in range(args.rounds):
                run = Path(tmp) / f"{robot}{k}"
                run.mkdir()
                base = in_process(robot, args.seconds, run / "in_process")
                base_ms.append(base["loop_total_ms_p99"])
                base_stop.append(base["final_true_clearance_m"])
                result = three_processes(robot, args.seconds, run, domain)
                lat += result["latency_s"]
                stops.append(result["metrics"]["stop_distance_m"])
                if result["metrics"]["collided"]:
                    stops[-1] = float("nan")
                print(f"{robot} round {k}: {len(result['latency_s'])} commands", flush=True)
            ms = 1e3 * np.array(lat)
            summaries[robot] = {
                "commands": int(ms.size),
                "latency_ms_p50": float(np.percentile(ms, 50)),
                "latency_ms_p95": float(np.percentile(ms, 95)),
                "latency_ms_p99": float(np.percentile(ms, 99)),
                "latency_ms_max": float(ms.max()),
                "in_process_loop_total_ms_p99": float(np.median(base_ms)),
                "stop_distance_m": stops,
                "in_process_stop_distance_m": base_stop,
            }
    load.append(os.getloadavg())
    for robot, s in summaries.items():
        print(f"\n{robot}")
        for key, value in s.items():
            print(f"  {key:32s} {value}")
    print(f"\nload average (1 min) at start {load[0][0]:.2f}, at end {load[1][0]:.2f}")
    if args.out:
        Path(args.out).write_text(json.dumps({"results": summaries, "load": load}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
