"""DDS without ROS (nerfcbf_drake/ros2/dds.py, systems.py): ROS 2's names, the IDL mirror of
each message, and messages crossing between participants on the loopback interface — in one
process through the Drake systems, and between two processes.

Every participant is bound to `lo` and the tests use a domain of their own (from the process
id), so concurrent runs on this machine do not hear each other. A participant that cannot be
created is a failure, not a skip.
"""

import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.ros2 import dds
from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.ros2.systems import (
    DdsPublisherSystem,
    DdsSubscriberSystem,
    MessageDecoder,
    MessageEncoder,
)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOMAIN = 100 + os.getpid() % 100


@pytest.fixture(autouse=True)
def loopback(monkeypatch):
    monkeypatch.setenv("CYCLONEDDS_URI", dds.cyclonedds_config("lo"))
    monkeypatch.setenv("ROS_DOMAIN_ID", str(DOMAIN))


def wait_for(take, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = take()
        if got:
            return got
        time.sleep(0.001)
    raise AssertionError("nothing arrived")


def test_ros2_names():
    assert dds.ros_topic("/cmd_vel") == dds.ros_topic("cmd_vel") == "rt/cmd_vel"
    assert dds.ros_topic("camera/depth/image_raw") == "rt/camera/depth/image_raw"
    assert dds.dds_type_name(m.TWIST) == "geometry_msgs::msg::dds_::Twist_"
    assert dds.dds_type_name(m.IMAGE) == "sensor_msgs::msg::dds_::Image_"
    with pytest.raises(UserError, match="topic name"):
        dds.ros_topic("/")


def test_ros_domain_id(monkeypatch):
    assert dds.ros_domain_id({}) == 0
    assert dds.ros_domain_id({"ROS_DOMAIN_ID": " 42 "}) == 42
    with pytest.raises(UserError, match="ROS_DOMAIN_ID must be an integer 0..232, got 'x'"):
        dds.ros_domain_id({"ROS_DOMAIN_ID": "x"})
    with pytest.raises(UserError, match="got '300'"):
        dds.ros_domain_id({"ROS_DOMAIN_ID": "300"})
    assert dds.DdsInterface().domain_id == DOMAIN  # The fixture's ROS_DOMAIN_ID.


def test_one_domain_one_interface_per_process():
    dds.DdsInterface(domain_id=DOMAIN)
    with pytest.raises(UserError, match=f"domain {DOMAIN} is already bound to interface 'lo'"):
        dds.DdsInterface(interface="eth0", domain_id=DOMAIN)


def test_the_idl_mirror_serializes_as_rosbags_does():
    """Cyclone's own CDR of the generated struct is rosbags' CDR of the message: the type
    declared to DDS is the ROS 2 definition, field for field."""
    vector = dds.idl_type("geometry_msgs/msg/Vector3")
    twist = dds.idl_type(m.TWIST)(linear=vector(0.5, -0.25, 0.0), angular=vector(0.0, 0.0, 1.5))
    assert bytes(twist.serialize()) == m.serialize(m.command_to_twist([0.5, -0.25, 1.5]))
    depth = np.arange(6, dtype=np.float32).reshape(2, 3)
    msg = m.depth_to_image(depth, 1.5, "cam")
    header = dds.idl_type("std_msgs/msg/Header")(
        stamp=dds.idl_type("builtin_interfaces/msg/Time")(sec=1, nanosec=500_000_000),
        frame_id="cam",
    )
    image = dds.idl_type(m.IMAGE)(
        header=header,
        height=2,
        width=3,
        encoding="32FC1",
        is_bigendian=0,
        step=12,
        data=msg.data.tolist(),
    )
    assert bytes(image.serialize()) == m.serialize(msg)
    assert dds.idl_type(m.IMAGE).__idl_typename__ == "sensor_msgs::msg::dds_::Image_"


def test_a_reader_waits_for_a_sample_without_taking_it_and_a_clock_stamps_its_receipt():
    a = dds.DdsInterface(domain_id=DOMAIN)
    b = dds.DdsInterface(domain_id=DOMAIN)
    writer = a.writer("test/wait", m.TWIST_STAMPED)
    subscriber = DdsSubscriberSystem(b, "test/wait", m.TWIST_STAMPED, clock=lambda c: 123.5)
    reader = subscriber.reader
    assert writer.wait_for_readers(1)
    start = time.monotonic()
    assert reader.wait(0.05) is False and time.monotonic() - start >= 0.04  # Nothing yet.
    writer.write(m.command_to_twist_stamped([0.5, 0.0, 0.0], 1.0))
    assert reader.wait(5.0) is True
    assert reader.wait(0.0) is True  # Still there: waiting took nothing.
    simulator = Simulator(subscriber)
    simulator.AdvanceTo(0.01)  # A step: the subscriber takes what arrived ...
    assert reader.wait(0.0) is False  # ... and nothing new is left.
    received = subscriber.GetOutputPort("receive_time").Eval(simulator.get_context())[0]
    assert received == 123.5  # On the given clock, not the context's time.


def test_publisher_and_subscriber_systems_carry_a_twist_between_participants():
    a = dds.DdsInterface(domain_id=DOMAIN)
    b = dds.DdsInterface(domain_id=DOMAIN)
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource([0.5, 0.1, -0.2]))
    encoder = builder.AddSystem(
        MessageEncoder({"command": 3}, lambda t, command: m.command_to_twist_stamped(command, t))
    )
    publisher = builder.AddSystem(
        DdsPublisherSystem(a, "test/cmd_vel", m.TWIST_STAMPED, publish_period=0.1)
    )
    subscriber = builder.AddSystem(DdsSubscriberSystem(b, "/test/cmd_vel", m.TWIST_STAMPED))
    decoder = builder.AddSystem(
        MessageDecoder(3, lambda msg: m.twist_stamped_to_command(msg, 3)[0], default=[9, 9, 9])
    )
    builder.Connect(source.get_output_port(), encoder.GetInputPort("command"))
    builder.Connect(encoder.GetOutputPort("message"), publisher.GetInputPort("message"))
    builder.Connect(subscriber.GetOutputPort("message"), decoder.GetInputPort("message"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    sub_context = subscriber.GetMyContextFromRoot(context)
    decoded = decoder.GetOutputPort("value")
    # Before anything arrived: the default, and NaN receive time.
    np.testing.assert_array_equal(decoded.Eval(decoder.GetMyContextFromRoot(context)), [9, 9, 9])
    assert np.isnan(subscriber.GetOutputPort("receive_time").Eval(sub_context)[0])
    assert publisher.writer.wait_for_readers(1)
    simulator.AdvanceTo(0.05)  # Published at t = 0 (Initialize).
    time.sleep(0.2)  # Delivery may be asynchronous; the subscriber takes it at a step.
    simulator.AdvanceTo(0.08)
    np.testing.assert_array_equal(
        decoded.Eval(decoder.GetMyContextFromRoot(context)), [0.5, 0.1, -0.2]
    )
    receive_time = subscriber.GetOutputPort("receive_time").Eval(sub_context)[0]
    assert 0.0 <= receive_time <= 0.08  # The context time of the step that took it.
    assert subscriber.GetOutputPort("count").Eval(sub_context)[0] == publisher.published == 1


def test_a_depth_image_crosses_between_participants_in_one_process():
    a = dds.DdsInterface(domain_id=DOMAIN)
    b = dds.DdsInterface(domain_id=DOMAIN)
    writer = a.writer("test/depth", m.IMAGE, dds.sensor_qos())
    reader = b.reader("test/depth", m.IMAGE, dds.sensor_qos())
    assert writer.wait_for_readers(1)
    depth = np.random.default_rng(0).uniform(0.1, 9.0, (480, 640)).astype(np.float32)
    msg = m.depth_to_image(depth, 3.0, "cbf_camera_optical")
    times = []
    for _ in range(20):
        start = time.perf_counter()
        writer.write(msg)
        sample = wait_for(reader.take)[-1]
        got = m.image_to_depth(sample.message())
        times.append(time.perf_counter() - start)
    np.testing.assert_array_equal(got, depth)
    print(f"640x480 32FC1 round trip median {1e3 * np.median(times):.2f} ms")


CHILD = textwrap.dedent(
    """
    import select, sys
    import numpy as np
    from nerfcbf_drake.ros2 import dds, messages as m
    interface = dds.DdsInterface()
    twist = interface.writer("test/cmd_vel", m.TWIST)
    image = interface.writer("test/depth", m.IMAGE, dds.sensor_qos())
    assert twist.wait_for_readers(1, 10) and image.wait_for_readers(1, 10)
    depth = (np.arange(480 * 640, dtype=np.float64) % 9000 / 1000 + 0.5).reshape(480, 640)
    for _ in range(400):  # Best effort: repeat until the parent says it has both (20 s).
        twist.write(m.command_to_twist([0.25, -0.5, 0.75]))
        image.write(m.depth_to_image(depth, 1.0, "cam", encoding="16UC1"))
        if select.select([sys.stdin], [], [], 0.05)[0]:
            break
    """
)


def test_a_twist_and_a_depth_image_cross_between_two_processes():
    interface = dds.DdsInterface(domain_id=DOMAIN)
    twists = interface.reader("test/cmd_vel", m.TWIST)
    images = interface.reader("test/depth", m.IMAGE, dds.sensor_qos())
    env = {**os.environ, "PYTHONPATH": REPO}
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD],
        stdin=subprocess.PIPE,
        text=True,
        env=env,
        cwd=REPO,
    )
    try:
        got_twist, got_image = [], []
        deadline = time.monotonic() + 20.0
        while not (got_twist and got_image) and time.monotonic() < deadline:
            got_twist += twists.take_messages()
            got_image += images.take_messages()
            if not (got_twist and got_image):
                time.sleep(0.01)
        child.stdin.write("done\n")
        child.stdin.flush()
        assert child.wait(timeout=20) == 0
    finally:
        if child.poll() is None:
            child.kill()
    np.testing.assert_array_equal(m.twist_to_command(got_twist[0], 3), [0.25, -0.5, 0.75])
    depth = (np.arange(480 * 640, dtype=np.float64) % 9000 / 1000 + 0.5).reshape(480, 640)
    received = m.image_to_depth(got_image[0])
    assert got_image[0].encoding == "16UC1"
    np.testing.assert_allclose(received, depth, rtol=0, atol=5e-4 + 1e-7)  # Millimetres.
