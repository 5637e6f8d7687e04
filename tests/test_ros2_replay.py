"""Replay of recorded bags through the filter (nerfcbf_drake/ros2/replay.py, diagrams.replay)."""

import json

import numpy as np
import pytest

from diagrams.replay import main as replay_main
from diagrams.room1_teleop import main as teleop_main
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.ros2 import record
from nerfcbf_drake.ros2.replay import ReplayTopics, bag_config, read_bag, replay_inputs
from nerfcbf_drake.sensing.camera import PinholeCameraConfig, cbf_camera_config

CAMERA = cbf_camera_config()


def write_bag(path, config_text=None, info_camera=CAMERA):
    """Depth at 0, 0.1, 0.2 s; odometry from 0.05 s; nominals at 0 and 0.15 s."""
    recorder = record.McapRecorder(path, {"config": config_text} if config_text else None)
    for k in range(3):
        t = 0.1 * k
        depth = np.full(CAMERA.shape, 1.0 + k, np.float32)
        recorder.write("/cam/depth/image_raw", m.depth_to_image(depth, t, "cam"), t)
        recorder.write("/cam/depth/camera_info", m.camera_info(info_camera, t, "cam"), t)
    for t, x in ((0.05, 1.0), (0.12, 2.0), (0.2, 3.0)):
        recorder.write("/odom", m.state_to_odometry([x, 0.0, 0.0, 0.0], t), t)
    for t, v in ((0.0, 0.5), (0.15, 0.25)):
        recorder.write("/cmd_vel_in", m.command_to_twist_stamped([v, 0.0, 0.0], t), t)
    recorder.close()


def test_replay_inputs_take_the_newest_of_each_input_at_each_frame(tmp_path):
    write_bag(tmp_path / "b.mcap")
    bag = read_bag(tmp_path / "b.mcap")
    inputs = replay_inputs(bag, ReplayTopics(["/cam/depth/image_raw"]), [CAMERA], 4, 3)
    np.testing.assert_allclose(inputs.times, [0.1, 0.2])  # No odometry before 0.05 s.
    np.testing.assert_array_equal([d[0][0, 0] for d in inputs.depth], [2.0, 3.0])
    np.testing.assert_array_equal(inputs.states[:, 0], [1.0, 3.0])  # 0.05 s; 0.2 s (not 0.12).
    np.testing.assert_array_equal(inputs.nominals[:, 0], [0.5, 0.25])


def test_replay_refuses_a_camera_that_is_not_the_filters(tmp_path):
    write_bag(tmp_path / "b.mcap", info_camera=PinholeCameraConfig(fx=70.0, fy=70.0))
    bag = read_bag(tmp_path / "b.mcap")
    with pytest.raises(UserError, match="/cam/depth/camera_info: CameraInfo.k: fx is 70.0"):
        replay_inputs(bag, ReplayTopics(["/cam/depth/image_raw"]), [CAMERA], 4, 3)


def test_replay_names_a_missing_or_mistyped_topic(tmp_path):
    write_bag(tmp_path / "b.mcap")
    bag = read_bag(tmp_path / "b.mcap")
    with pytest.raises(UserError, match="no topic /depth .*topics: /cam/depth/camera_info"):
        replay_inputs(bag, ReplayTopics(["/depth"]), [CAMERA], 4, 3)
    with pytest.raises(UserError, match="topic /odom is nav_msgs/msg/Odometry, expected"):
        replay_inputs(
            bag, ReplayTopics(["/cam/depth/image_raw"], cmd_vel_in="/odom"), [CAMERA], 4, 3
        )


def test_bags_that_cannot_be_read_or_lack_a_config(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        read_bag(tmp_path / "nope.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(UserError, match="not a readable MCAP file"):
        read_bag(tmp_path / "junk.mcap")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="empty: not a readable rosbag2"):
        read_bag(tmp_path / "empty")
    write_bag(tmp_path / "b.mcap")
    with pytest.raises(UserError, match="holds no nerfcbf_drake config .*--config FILE"):
        bag_config(read_bag(tmp_path / "b.mcap"))
    write_bag(tmp_path / "c.mcap", config_text="robot: double\n")
    assert bag_config(read_bag(tmp_path / "c.mcap")).robot == "double"


def test_a_rosbag2_sqlite3_bag_reads_as_the_mcap_does(tmp_path):
    from rosbags.rosbag2 import Writer

    bag_dir = tmp_path / "bag"
    with Writer(bag_dir, version=9) as writer:  # sqlite3, rosbag2's default storage.
        connection = writer.add_connection("/cmd_vel_in", m.TWIST_STAMPED, typestore=m.TYPESTORE)
        for k in range(3):
            msg = m.command_to_twist_stamped([0.1 * k, 0.0, 0.0], 0.1 * k)
            writer.write(connection, int(k * 1e8), m.serialize(msg))
    records = read_bag(bag_dir).messages("/cmd_vel_in", m.TWIST_STAMPED)
    assert [t for t, _ in records] == [0, 100_000_000, 200_000_000]
    np.testing.assert_array_equal(
        [m.twist_stamped_to_command(msg, 3)[0][0] for _, msg in records], [0.0, 0.1, 0.2]
    )


def test_replay_cli_errors_are_one_line(tmp_path, capsys):
    assert replay_main([str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and "no such file" in err and "Traceback" not in err
    write_bag(tmp_path / "b.mcap")
    assert replay_main([str(tmp_path / "b.mcap"), "--out", str(tmp_path / "o")]) == 2
    assert "--config FILE" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # A refused input leaves nothing behind.


@pytest.mark.slow
@pytest.mark.parametrize(
    "robot, rig", [("single", "front"), ("double", "front"), ("single", "ring4-tall")]
)
def test_replaying_a_recorded_episode_reproduces_its_filtered_commands(tmp_path, robot, rig):
    """Ground-truth foresight, true state, perfect sensor: the replayed filter reads the
    recorded depth (32FC1: exact), nominal (float64: exact) and state (Odometry: the position
    exact, yaw through a quaternion and the double integrator's world velocity through the
    body frame, both within ~1e-16) and decides the same commands."""
    bag = tmp_path / "run.mcap"
    argv = ["--headless", "--policy", "forward", "--predictor", "ground-truth", "--rig", rig]
    argv += ["--robot", robot, "--duration", "2", "--record", str(bag)]
    argv += ["--start", "-2.0795", "1.2", "-0.408", "1.570796"]  # Near the wall ahead.
    assert teleop_main(argv) == 0
    out = tmp_path / "replay"
    assert replay_main([str(bag), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["decisions"] == 20 and summary["intervened"] > 0
    assert summary["max_abs_difference_to_recorded_command"] <= 1e-9
    published = read_bag(out / "replay.mcap")
    recorded = read_bag(bag)
    for topic in ("/cmd_vel_out", "/safety_filter/state"):
        assert [t for t, _ in published.topics[topic][1]] == [
            t for t, _ in recorded.topics[topic][1]
        ]
    replayed = [
        m.twist_stamped_to_command(msg, 3)[0]
        for _, msg in published.messages("/cmd_vel_out", m.TWIST_STAMPED)
    ]
    original = [
        m.twist_stamped_to_command(msg, 3)[0]
        for _, msg in recorded.messages("/cmd_vel_out", m.TWIST_STAMPED)
    ]
    np.testing.assert_allclose(replayed, original, rtol=0, atol=1e-9)
