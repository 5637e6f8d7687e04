"""The simulator as a ROS 2 robot (nerfcbf_drake/ros2/robot.py, diagrams.room1_sim_robot): in
process, its messages and its command timeout; as three processes on loopback (sim robot,
filter node, scripted teleop), the worst case against a wall by ground truth beside the
in-process loop; and the robot's process killed mid-run and restarted under the node."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.ros2 import dds
from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.ros2.robot import MakeSimRobotDiagram, SimRobotTopics
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES, depth_image_to_array

ROOT = Path(__file__).resolve().parent.parent
DOMAIN = 100 + (os.getpid() + 37) % 100


@pytest.fixture(autouse=True)
def loopback(monkeypatch):
    monkeypatch.setenv("CYCLONEDDS_URI", dds.cyclonedds_config("lo"))


def take_all(reader, timeout_s=1.0, at_least=1):
    """The messages that arrive on `reader` within `timeout_s` (returns early at `at_least`)."""
    got, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline and len(got) < at_least:
        got += reader.take_messages()
        time.sleep(0.002)
    return got


def test_sim_robot_publishes_its_cameras_and_odometry_and_brakes_on_a_stale_command():
    config = TeleopConfig(robot="single", rig="front", start=[-2.0795, 0.5, -0.408, math.pi / 2])
    prefix = f"sim_robot_test_{os.getpid()}"
    topics = SimRobotTopics.for_cameras(["cbf_camera"], f"{prefix}/odom", f"{prefix}/cmd_vel")
    topics.depth = [f"{prefix}/{t}" for t in topics.depth]
    topics.camera_info = [f"{prefix}/{t}" for t in topics.camera_info]
    robot = MakeSimRobotDiagram(
        config, dds.DdsInterface(domain_id=DOMAIN), topics, cmd_vel_timeout=0.25
    )
    peer = dds.DdsInterface(domain_id=DOMAIN)
    depth = peer.reader(topics.depth[0], m.IMAGE, dds.sensor_qos())
    info = peer.reader(topics.camera_info[0], m.CAMERA_INFO, dds.sensor_qos())
    odom = peer.reader(topics.odom, m.ODOMETRY, dds.sensor_qos())
    cmd = peer.writer(topics.cmd_vel, m.TWIST_STAMPED)
    assert cmd.wait_for_readers(1)
    simulator = Simulator(robot.diagram)
    robot.initialize(simulator.get_mutable_context())
    simulator.Initialize()
    context = simulator.get_context()
    station_context = robot.station.GetMyContextFromRoot(context)

    # No command yet: the robot stays where it started; what it publishes is its true state.
    simulator.AdvanceTo(0.05)
    odoms = take_all(odom)
    np.testing.assert_allclose(m.odometry_to_state(odoms[-1], 4), config.start, atol=1e-12)
    image = take_all(depth)[-1]
    truth = depth_image_to_array(
        robot.station.GetOutputPort("cbf_camera.depth_image").Eval(station_context)
    )
    np.testing.assert_array_equal(m.image_to_depth(image, robot.cameras[0]), truth)
    assert image.header.frame_id == "cbf_camera_optical_frame"
    m.check_camera_info(take_all(info)[-1], robot.cameras[0])

    # A command arrives: the robot moves by it at its next tick, 0.1 s at 0.5 m/s forward.
    cmd.write(m.command_to_twist_stamped([0.5, 0.0, 0.0], 0.05))
    time.sleep(0.05)
    simulator.AdvanceTo(0.15)
    y = m.odometry_to_state(take_all(odom)[-1], 4)[1]
    np.testing.assert_allclose(y, config.start[1] + 0.05, atol=1e-9)
    # It goes quiet: taken at 0.0515 s, it moves the robot at the ticks of 0.102 and 0.202 s;
    # at 0.302 s it is older than the timeout (0.25 s) and the robot brakes (zero velocity).
    simulator.AdvanceTo(0.85)
    take_all(odom, 0.2, at_least=100)
    simulator.AdvanceTo(0.95)
    y_later = m.odometry_to_state(take_all(odom)[-1], 4)[1]
    np.testing.assert_allclose(y_later, config.start[1] + 0.1, atol=1e-9)
    metrics = robot.metrics(context)
    assert metrics["commands_received"] == 1 and not metrics["collided"]
    assert metrics["fresh_command_steps"] == 2 and metrics["steps"] == 10
    np.testing.assert_allclose(metrics["travelled_m"], 0.1, atol=1e-9)
    np.testing.assert_array_equal(robot.log.table()["command_fresh"][:4], [0, 1, 1, 0])
    # The true clearance the log holds is the evaluator's of the logged position.
    table = robot.log.table()
    expected = robot.evaluator.clearance([table["x"][-1], table["y"][-1], table["z"][-1]])
    np.testing.assert_allclose(table["true_clearance"][-1], expected)


@contextmanager
def processes(env):
    """Starts processes (`start(name, args)`), each killed (and reaped) on the way out."""
    started = {}

    def start(name, args, out_dir):
        log = open(out_dir / f"{name}.txt", "w")
        started[name] = (
            subprocess.Popen(
                [sys.executable, *args], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT
            ),
            log,
        )
        return started[name][0]

    try:
        yield start
    finally:
        for process, log in started.values():
            if process.poll() is None:
                process.kill()
            process.wait(timeout=30)
            log.close()


def wait_for_line(path, words, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and words in path.read_text():
            return
        time.sleep(0.2)
    raise AssertionError(f"{path.name}: no '{words}' in {timeout_s} s:\n{path.read_text()}")


def loop_env(domain):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONPATH=str(ROOT))
    env.pop("CYCLONEDDS_URI", None)  # Each process binds lo itself (DdsInterface).
    return env


def stop(process, timeout_s=60):
    """SIGTERM: the sim robot writes its outputs on the way out (status 143)."""
    process.send_signal(signal.SIGTERM)
    return process.wait(timeout=timeout_s)


@pytest.mark.slow
def test_three_processes_stop_short_of_the_wall_as_the_in_process_loop(tmp_path):
    from nerfcbf_drake.sim.episode import run_episode

    env = loop_env(DOMAIN + 1)
    with processes(env) as start:
        robot = start(
            "robot",
            ["-m", "diagrams.room1_sim_robot", "--rig", "front", "--out", str(tmp_path / "r")],
            tmp_path,
        )
        node = start(
            "node",
            ["-m", "diagrams.ros2_filter", "--predictor", "ground-truth", "--rig", "front"],
            tmp_path,
        )
        wait_for_line(tmp_path / "robot.txt", "room1_sim_robot: domain", 120)
        wait_for_line(tmp_path / "node.txt", "ros2_filter: domain", 120)
        teleop = start(
            "teleop",
            ["tools/ros2_scripted_teleop.py", "--speed", "1.0", "--duration", "6"],
            tmp_path,
        )
        assert teleop.wait(timeout=120) == 0
        assert stop(robot) == 143
        node.kill()
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    teleop_summary = json.loads((tmp_path / "teleop.txt").read_text())
    assert teleop_summary["filtered_seen"] > 40  # The node filtered the teleop's commands.
    assert metrics["fresh_command_steps"] > 40 and metrics["travelled_m"] > 2.0
    assert not metrics["collided"] and metrics["min_true_clearance_m"] > 0.0

    # The in-process loop from the same start, same nominal (1 m/s forward), same filter.
    config = TeleopConfig(
        policy="forward", predictor="ground-truth", rig="front", headless=True, duration=6.0
    )
    in_process, _ = run_episode(config)
    assert not in_process["collided"]
    gap = abs(metrics["stop_distance_m"] - in_process["final_true_clearance_m"])
    print(
        f"stop distance: three processes {metrics['stop_distance_m']:.4f} m, in process "
        f"{in_process['final_true_clearance_m']:.4f} m, gap {gap:.4f} m; min true clearance "
        f"{metrics['min_true_clearance_m']:.4f} m"
    )
    assert gap <= 0.02


@pytest.mark.slow
def test_the_node_brakes_when_the_robot_is_killed_and_resumes_when_it_restarts(tmp_path):
    env = loop_env(DOMAIN + 2)
    interface = dds.DdsInterface(domain_id=DOMAIN + 2)
    states = interface.reader("safety_filter/state", m.DIAGNOSTIC_ARRAY)
    cmd = interface.writer("cmd_vel_in", m.TWIST_STAMPED)
    robot_args = ["-m", "diagrams.room1_sim_robot", "--rig", "front"]
    with processes(env) as start:
        start(
            "node",
            ["-m", "diagrams.ros2_filter", "--predictor", "ground-truth", "--rig", "front"],
            tmp_path,
        )
        robot = start("robot", robot_args, tmp_path)
        assert cmd.wait_for_readers(1, 120)

        def drive(seconds, until=None):
            """Publishes 0.3 m/s forward at 10 Hz; returns [(stamp, state, command)]."""
            got, end = [], time.time() + seconds
            while time.time() < end:
                cmd.write(m.command_to_twist_stamped([0.3, 0.0, 0.0], time.time()))
                for msg in states.take_messages():
                    state = m.diagnostics_to_filter_state(msg, DIAGNOSTIC_NAMES)
                    got.append((m.stamp_seconds(msg.header.stamp), state))
                if until is not None and got and until(got[-1][1]):
                    break
                time.sleep(0.1)
            return got

        healthy = drive(120, until=lambda s: s.health == "ok")
        assert healthy and healthy[-1][1].health == "ok"
        drive(1.0)
        killed_at = time.time()
        robot.kill()
        robot.wait(timeout=30)
        after = drive(2.0)
        braked = [i for i, (_, s) in enumerate(after) if s.health != "ok"]
        assert braked, "the node never braked"
        first = braked[0]
        # Within two filter periods of the kill: at most two healthy ticks after it.
        healthy_after_kill = [s for stamp, s in after[:first] if stamp > killed_at]
        print(
            f"killed: {len(healthy_after_kill)} healthy tick(s) after the kill, braking "
            f"{after[first][0] - killed_at:.3f} s after it"
        )
        assert len(healthy_after_kill) <= 2
        state = after[first][1]
        assert state.health.startswith("cbf_camera/depth/image_raw: older than source_timeout")
        assert state.values["fault"] == 1.0
        assert all(s.health != "ok" for _, s in after[first:])

        restarted_at = time.time()
        start("robot2", robot_args, tmp_path)
        resumed = drive(120, until=lambda s: s.health == "ok")
        print(f"restarted: healthy again {resumed[-1][0] - restarted_at:.1f} s after the restart")
        assert resumed[-1][1].health == "ok" and resumed[-1][1].values["fault"] == 0.0


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--cmd-vel-timeout", "0"], "--cmd-vel-timeout must be > 0, got 0.0"),
        (["--rig", "nope"], "invalid choice: 'nope'"),
        (["--start", "100", "0", "0", "0"], "start pose"),
    ],
)
def test_sim_robot_cli_errors_are_one_line(capsys, flags, words):
    from diagrams.room1_sim_robot import main

    try:
        code = main(flags)
    except SystemExit as e:  # argparse's usage errors exit from the parser.
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and words in err and "Traceback" not in err
