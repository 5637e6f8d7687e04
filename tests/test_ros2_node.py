"""The filter as a ROS 2 node (nerfcbf_drake/ros2/node.py): a robot's messages in over DDS on
loopback, the filtered command and the state out; a depth source that stops, stamps out of
order and a malformed image each brake it, with the state naming the input."""

import math
import os
import time

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.ros2 import dds
from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.ros2.node import (
    LATE_HEALTH,
    NodeTimeouts,
    NodeTopics,
    build_filter_node,
    run_on_arrival,
    wall_clock,
)
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES
from nerfcbf_drake.scenes.scene import load_scene
from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
from nerfcbf_drake.sensing.rig import make_rig
from nerfcbf_drake.sim.diagram import make_controller, make_predictor

DOMAIN = 100 + os.getpid() % 100
POSE = np.array([-2.0795, 2.5, -0.408, math.pi / 2])  # 0.17 m before the wall it faces.


@pytest.fixture(autouse=True)
def loopback(monkeypatch):
    monkeypatch.setenv("CYCLONEDDS_URI", dds.cyclonedds_config("lo"))


class Robot:
    """The robot's side: publishes depth, odometry and the nominal; reads what the node says."""

    def __init__(self, interface, topics):
        self.depth = interface.writer(topics.depth[0], m.IMAGE, dds.sensor_qos())
        self.odom = interface.writer(topics.odom, m.ODOMETRY, dds.sensor_qos())
        self.cmd = interface.writer(topics.cmd_vel_in, m.TWIST_STAMPED)
        self.out = interface.reader(topics.cmd_vel_out, m.TWIST_STAMPED)
        self.state = interface.reader(topics.state, m.DIAGNOSTIC_ARRAY)
        for writer in (self.depth, self.odom, self.cmd):
            assert writer.wait_for_readers(1)


def last(reader, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    got = []
    while time.monotonic() < deadline:
        got += reader.take_messages()
        if got:
            time.sleep(0.01)  # Anything else of this tick.
            return (got + reader.take_messages())[-1]
        time.sleep(0.002)
    raise AssertionError("the node published nothing")


def front_node(scene, prefix, timeouts=None, clock=None):
    """(node, its robot's side, the ground-truth predictor): a single-integrator filter node on
    the front camera over `scene`, its topics under `prefix`."""
    config = TeleopConfig(robot="single", predictor="ground-truth", rig="front").validate()
    config = config.resolved()
    rig = make_rig("front")
    model = config.make_robot().model
    predictor = make_predictor("ground-truth", scene, rig.camera)
    controller = make_controller(config, model, predictor, scene)
    topics = NodeTopics(
        depth=[f"{prefix}/cbf_camera/depth/image_raw"],
        odom=f"{prefix}/odom",
        cmd_vel_in=f"{prefix}/cmd_vel_in",
        cmd_vel_out=f"{prefix}/cmd_vel_out",
        state=f"{prefix}/safety_filter/state",
    )
    node = build_filter_node(
        dds.DdsInterface(domain_id=DOMAIN),
        controller,
        [rig.camera],
        ["depth_image"],
        topics,
        timeouts,
        clock=clock,
    )
    return node, Robot(dds.DdsInterface(domain_id=DOMAIN), topics), predictor


@pytest.mark.slow
def test_the_node_filters_and_brakes_on_a_stale_out_of_order_or_bad_source():
    node, robot, predictor = front_node(
        load_scene(None),
        f"node_test_{os.getpid()}",
        NodeTimeouts(source_timeout=0.15, cmd_vel_timeout=0.5),
    )
    topics = node.guard.topics
    simulator = Simulator(node.diagram)
    simulator.Initialize()
    depth = predictor.predict_depth(planar_poses_to_X_WC(POSE[None]))[0]

    def tick(k, send_depth=True, image=None, odom_stamp=None):
        """Publish this tick's inputs, run the node through tick k's decision, read it."""
        t = simulator.get_context().get_time()
        if send_depth:
            robot.depth.write(m.depth_to_image(depth if image is None else image, t, "cam"))
        robot.odom.write(m.state_to_odometry(POSE, t if odom_stamp is None else odom_stamp))
        robot.cmd.write(m.command_to_twist_stamped([1.0, 0.0, 0.0], t))
        simulator.AdvanceTo(0.1 * k + 0.002)
        u = m.twist_stamped_to_command(last(robot.out), 3)[0]
        msg = last(robot.state)
        return u, m.diagnostics_to_filter_state(msg, DIAGNOSTIC_NAMES), msg.status[0]

    # Inputs arriving: the filter slows the robot short of the wall, healthy.
    u, state, status = tick(1)
    assert 0.0 <= u[0] < 1.0 and state.intervened and state.health == "ok"
    assert status.level == 1 and status.message == "barrier"
    # The depth publisher stops: at most two ticks later the node brakes, naming the input.
    braked_at = None
    for k in (2, 3, 4):
        u, state, status = tick(k, send_depth=False)
        if state.health != "ok":
            braked_at = k
            break
    assert braked_at is not None and braked_at <= 3
    np.testing.assert_array_equal(u, [0.0, 0.0, 0.0])
    assert state.health.startswith(f"{topics.depth[0]}: older than source_timeout")
    assert status.level == 2 and state.values["fault"] == 1.0
    # It comes back: filtering resumes.
    u, state, _ = tick(braked_at + 1)
    assert state.health == "ok" and 0.0 <= u[0] < 1.0
    # Stamps out of order, then an image of another size: brake, named.
    u, state, _ = tick(braked_at + 2, odom_stamp=0.0)
    assert state.health == f"{topics.odom}: stamps out of order"
    np.testing.assert_array_equal(u, [0.0, 0.0, 0.0])
    u, state, _ = tick(braked_at + 3, image=np.ones((10, 10), np.float32))
    assert "10x10, the camera's is 68x120" in state.health
    np.testing.assert_array_equal(u, [0.0, 0.0, 0.0])


def test_run_on_arrival_ticks_when_the_frames_are_in_and_without_them_after_a_period():
    """A node run by `run_on_arrival` (ages on the wall clock): with no frames it still ticks,
    one period apart, braking on the never-received source; with a depth frame and odometry
    in, it ticks without waiting and decides on them (healthy: the nominal passes)."""
    from box_rooms import small_box_scene

    node, robot, predictor = front_node(
        small_box_scene(), f"arrival_test_{os.getpid()}", clock=wall_clock
    )
    topics = node.guard.topics
    waits = []
    for reader in node.frame_readers:

        def wait(timeout_s, reader=reader, inner=reader.wait):
            waits.append(inner(timeout_s))
            return waits[-1]

        reader.wait = wait
    simulator = Simulator(node.diagram)
    simulator.Initialize()

    start = time.monotonic()
    assert run_on_arrival(node, simulator, 0.2) == 3  # Ticks 0, 1 and 2.
    assert time.monotonic() - start >= 0.2 and not any(waits)  # Two waits of a period.
    state = m.diagnostics_to_filter_state(last(robot.state), DIAGNOSTIC_NAMES)
    assert state.health == f"{topics.depth[0]}: never received"

    pose = np.array([-0.5, -0.2, 1.0, math.pi])  # Facing a wall 0.9 m away: nothing to filter.
    depth = predictor.predict_depth(planar_poses_to_X_WC(pose[None]))[0]
    waits.clear()
    now = time.time()
    robot.depth.write(m.depth_to_image(depth, now, "cam"))
    robot.odom.write(m.state_to_odometry(pose, now))
    robot.cmd.write(m.command_to_twist_stamped([1.0, 0.0, 0.0], now))
    assert run_on_arrival(node, simulator, 0.3) == 1
    # Both frames were in: no wait for the period (then the late-decision checks: nothing
    # newer came while it decided).
    assert waits[:2] == [True, True] and not any(waits[2:])
    state = m.diagnostics_to_filter_state(last(robot.state), DIAGNOSTIC_NAMES)
    u = m.twist_stamped_to_command(last(robot.out), 3)[0]
    assert state.health == "ok" and state.values["fault"] == 0.0
    np.testing.assert_allclose(u, [1.0, 0.0, 0.0])  # The nominal, decided on these frames.

    # A newer frame arrives while the tick decides: the decision answers a state the robot
    # has left, so its command is withheld (the robot's own timeout brakes it), and said.
    decide = node.controller.decide

    def a_frame_arrives_while_it_decides(*args, **kwargs):
        robot.depth.write(m.depth_to_image(depth, time.time(), "cam"))
        time.sleep(0.05)  # Delivered before the command's publication.
        return decide(*args, **kwargs)

    node.controller.decide = a_frame_arrives_while_it_decides
    now = time.time()
    robot.depth.write(m.depth_to_image(depth, now, "cam"))
    robot.odom.write(m.state_to_odometry(pose, now))
    assert run_on_arrival(node, simulator, 0.4) == 1
    state = m.diagnostics_to_filter_state(last(robot.state), DIAGNOSTIC_NAMES)
    assert state.health == LATE_HEALTH and node.late.withheld == 1
    assert robot.out.take_messages() == []  # No command for the state the robot has left.


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--source-timeout", "0"], "--source-timeout must be > 0, got 0.0"),
        (["--cmd-vel-timeout", "nan"], "--cmd-vel-timeout must be > 0, got nan"),
        (["--rig", "nope"], "unknown rig 'nope'"),
        (["--rig", "front", "--depth-topic", "a", "--depth-topic", "b"], "reads 1 camera(s)"),
    ],
)
def test_node_cli_errors_are_one_line(capsys, flags, words):
    from diagrams.ros2_filter import main

    assert main(["--predictor", "ground-truth"] + flags) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and words in err and "Traceback" not in err
