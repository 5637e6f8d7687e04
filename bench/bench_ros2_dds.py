"""Benchmark: a ROS 2 message's round trip between two DDS participants on the loopback
interface (nerfcbf_drake/ros2/dds.py): write, take, decode to numpy, for a Twist and a
640x480 depth image (16UC1 and 32FC1), with the CDR bytes made and read by rosbags; and, for
the 16UC1 image, Cyclone's own Python (de)serializer of the same DDS type, in the same run.

    python bench/bench_ros2_dds.py [--repeats 50] [--domain 150]

Both participants live in this process (Cyclone delivers between them through its network
stack on `lo`). Reported: the median and p95 in ms of each. The load average before and
after is printed: compare runs of one invocation only.
"""

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nerfcbf_drake.ros2 import dds  # noqa: E402
from nerfcbf_drake.ros2 import messages as m  # noqa: E402


def round_trips(writer, reader, write, decode, repeats: int) -> np.ndarray:
    """ms of each write -> take -> decode."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        write()
        samples = []
        while not samples:
            samples = reader.take()
        decode(samples[-1])
        times.append(1e3 * (time.perf_counter() - start))
    return np.asarray(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--domain", type=int, default=150 + os.getpid() % 50)
    args = p.parse_args()
    print(f"load average before: {os.getloadavg()}")
    a, b = dds.DdsInterface(domain_id=args.domain), dds.DdsInterface(domain_id=args.domain)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.2, 9.0, (480, 640)).astype(np.float32)
    cases = {
        "Twist": (m.TWIST, m.command_to_twist([0.5, 0.1, 0.2]), lambda s: s.message()),
        "Image 16UC1 640x480": (
            m.IMAGE,
            m.depth_to_image(depth, 1.0, "cam", encoding="16UC1"),
            lambda s: m.image_to_depth(s.message()),
        ),
        "Image 32FC1 640x480": (
            m.IMAGE,
            m.depth_to_image(depth, 1.0, "cam"),
            lambda s: m.image_to_depth(s.message()),
        ),
    }
    for i, (name, (msgtype, msg, decode)) in enumerate(cases.items()):
        writer = a.writer(f"bench/{i}", msgtype, dds.sensor_qos())
        reader = b.reader(f"bench/{i}", msgtype, dds.sensor_qos())
        writer.wait_for_readers(1)
        ms = round_trips(writer, reader, lambda: writer.write(msg), decode, args.repeats)
        print(
            f"{name} (rosbags CDR): median {np.median(ms):.3f} ms, p95 {np.percentile(ms, 95):.3f}"
        )

    # Cyclone's own serializer, same DDS type and image.
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    native = dds.idl_type(m.IMAGE)
    msg = cases["Image 16UC1 640x480"][1]
    header = dds.idl_type("std_msgs/msg/Header")(
        stamp=dds.idl_type("builtin_interfaces/msg/Time")(sec=1, nanosec=0), frame_id="cam"
    )
    sample = native(
        header=header,
        height=msg.height,
        width=msg.width,
        encoding=msg.encoding,
        is_bigendian=0,
        step=msg.step,
        data=msg.data.tolist(),
    )
    qos = dds.sensor_qos()
    topic_a = Topic(a.participant, "rt/bench/native", native, qos=qos)
    topic_b = Topic(b.participant, "rt/bench/native", native, qos=qos)
    writer, reader = (
        DataWriter(a.participant, topic_a, qos=qos),
        DataReader(b.participant, topic_b, qos=qos),
    )
    time.sleep(0.5)  # Discovery.
    repeats = max(5, args.repeats // 5)
    ms = round_trips(
        writer,
        reader,
        lambda: writer.write(sample),
        lambda s: np.asarray(s.data, np.uint8).view("<u2"),
        repeats,
    )
    print(
        f"Image 16UC1 640x480 (Cyclone's serializer, {repeats} repeats): "
        f"median {np.median(ms):.3f} ms, p95 {np.percentile(ms, 95):.3f}"
    )
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
