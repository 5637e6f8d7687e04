"""MCAP recordings (nerfcbf_drake/ros2/record.py, `--record` on diagrams.room1_teleop): read
back with the `mcap` reader, every record decoded with rosbags' ROS 2 Jazzy definitions."""

import csv
from collections import defaultdict

import numpy as np
import pytest
from mcap.reader import make_reader

from diagrams.room1_teleop import main
from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.options import load_yaml
from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.ros2 import record
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES
from nerfcbf_drake.sensing.rig import make_rig

# Near the wall the default start faces, so the filter intervenes within the run.
NEAR_WALL = ["--start", "-2.0795", "1.5", "-0.408", "1.570796"]


def read_mcap(path):
    """(header, {topic: [(log_time ns, schema name, decoded message)]}, metadata)."""
    topics = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            assert (schema.encoding, channel.message_encoding) == ("ros2msg", "cdr")
            decoded = m.deserialize(message.data, schema.name)
            assert decoded.__msgtype__ == schema.name
            topics[channel.topic].append((message.log_time, schema.name, decoded))
        metadata = {r.name: r.metadata for r in reader.iter_metadata()}
    assert summary is not None and summary.statistics.message_count == sum(
        len(v) for v in topics.values()
    )
    return header, topics, metadata


def test_recorder_writes_ros2_mcap_with_schemas_and_metadata(tmp_path):
    path = tmp_path / "r.mcap"
    recorder = record.McapRecorder(path, {"config": "robot: single\n"})
    depth = np.linspace(0.5, 3.0, 68 * 120, dtype=np.float32).reshape(68, 120)
    for k in range(3):
        t = 0.1 * k
        recorder.write("/d", m.depth_to_image(depth + k, t, "cam"), t)
        recorder.write("/cmd", m.command_to_twist_stamped([k, 0.0, 0.5], t), t)
    with pytest.raises(ValueError, match="/cmd carries geometry_msgs/msg/TwistStamped"):
        recorder.write("/cmd", m.depth_to_image(depth, 0.0, "cam"), 0.0)
    recorder.close()
    recorder.close()  # Idempotent.
    header, topics, metadata = read_mcap(path)
    assert header.profile == "ros2"
    assert metadata == {record.METADATA_NAME: {"config": "robot: single\n"}}
    assert [t for t, _, _ in topics["/d"]] == [0, 100_000_000, 200_000_000]
    for k, (_, _, msg) in enumerate(topics["/d"]):
        np.testing.assert_array_equal(m.image_to_depth(msg), depth + k)
    np.testing.assert_array_equal(
        m.twist_stamped_to_command(topics["/cmd"][2][2], 3)[0], [2, 0, 0.5]
    )
    with open(path, "rb") as f:
        schemas = make_reader(f).get_summary().schemas.values()
        texts = {s.name: s.data.decode() for s in schemas}
    assert "MSG: std_msgs/Header" in texts[m.IMAGE] and "uint8[] data" in texts[m.IMAGE]


@pytest.mark.parametrize(
    "name, words", [("run.bag", r"name it \*\.mcap"), ("missing/run.mcap", "does not exist")]
)
def test_bad_record_paths(tmp_path, name, words):
    with pytest.raises(UserError, match=words):
        record.check_record_path(str(tmp_path / name))


def test_filter_reason():
    assert record.filter_reason({"intervened": 0.0, "fault": 0.0}) == ("", "ok")
    assert record.filter_reason({"intervened": 1.0}) == ("barrier", "ok")
    assert record.filter_reason({"intervened": 1.0, "infeasible": 1.0})[0].startswith("no cert")
    assert record.filter_reason({"intervened": 1.0, "fault": 1.0}) == ("fault: braking", "fault")


def log_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_teleop_record_holds_every_tick_as_the_log_does(tmp_path):
    path, out = tmp_path / "run.mcap", tmp_path / "out"
    argv = ["--headless", "--policy", "forward", "--predictor", "ground-truth", "--rig", "front"]
    argv += ["--duration", "1.5", "--out", str(out), "--record", str(path)] + NEAR_WALL
    assert main(argv) == 0
    header, topics, metadata = read_mcap(path)
    assert header.profile == "ros2"
    rows = log_rows(out / "log.csv")
    ticks = [int(round(float(r["t"]) * 1e9)) for r in rows]
    expected = {
        "/cbf_camera/depth/image_raw": m.IMAGE,
        "/cbf_camera/depth/camera_info": m.CAMERA_INFO,
        "/cbf_camera/color/image_raw": m.IMAGE,
        "/odom": m.ODOMETRY,
        "/tf": m.TF_MESSAGE,
        "/tf_static": m.TF_MESSAGE,
        "/ground_truth/pose": m.POSE_STAMPED,
        "/cmd_vel_in": m.TWIST_STAMPED,
        "/cmd_vel_out": m.TWIST_STAMPED,
        "/safety_filter/state": m.DIAGNOSTIC_ARRAY,
    }
    assert {topic: records[0][1] for topic, records in topics.items()} == expected
    for topic, records in topics.items():
        if topic == "/tf_static":  # Once, at the first tick: the camera's mount on the body.
            assert [t for t, _, _ in records] == ticks[:1]
            (mount,) = records[0][2].transforms
            assert (mount.header.frame_id, mount.child_frame_id) == (
                "base_link",
                "cbf_camera_optical_frame",
            )
            np.testing.assert_allclose(
                m.transform_stamped_to_X(mount).GetAsMatrix4(),
                make_rig("front").cameras[0].X_BC().GetAsMatrix4(),
                atol=1e-12,
            )
            continue
        assert [t for t, _, _ in records] == ticks, topic  # One per tick, at the tick.
    config = load_yaml(TeleopConfig, text=metadata[record.METADATA_NAME]["config"])
    assert (config.predictor, config.rig, config.duration) == ("ground-truth", "front", 1.5)
    intervened = 0
    for row, (_, _, cmd_in), (_, _, cmd_out), (_, _, state), (_, _, odom), (_, _, tf) in zip(
        rows,
        topics["/cmd_vel_in"],
        topics["/cmd_vel_out"],
        topics["/safety_filter/state"],
        topics["/odom"],
        topics["/tf"],
    ):
        u0 = m.twist_stamped_to_command(cmd_in, 3)[0]
        u = m.twist_stamped_to_command(cmd_out, 3)[0]
        names = ("v_forward", "v_left", "yaw_rate")
        np.testing.assert_array_equal(u0, [float(row[f"nominal_{n}"]) for n in names])
        np.testing.assert_array_equal(u, [float(row[f"command_{n}"]) for n in names])
        filter_state = m.diagnostics_to_filter_state(state, DIAGNOSTIC_NAMES)
        for name in ("h", "intervened", "fault"):
            np.testing.assert_array_equal(filter_state.values[name], float(row[name]))
        assert filter_state.reason == ("barrier" if filter_state.intervened else "")
        intervened += filter_state.intervened
        est = [float(row[f"est_{k}"]) for k in ("x", "y", "z", "yaw")]
        np.testing.assert_allclose(m.odometry_to_state(odom, 4), est, rtol=0, atol=1e-12)
        (base,) = tf.transforms  # odom -> base_link: the same estimate.
        assert (base.header.frame_id, base.child_frame_id) == ("odom", "base_link")
        np.testing.assert_allclose(
            m.transform_stamped_to_X(base).translation(), est[:3], rtol=0, atol=1e-12
        )
    assert intervened > 0  # The run reached the barrier: the record shows the filter acting.
    color = topics["/cbf_camera/color/image_raw"][0][2]
    assert color.encoding == "rgb8" and color.header.frame_id == "cbf_camera_optical_frame"
    rgb = m.image_to_color(color)
    assert rgb.shape[:2] == (color.height, color.width) and rgb.std() > 0  # A real render.
    depth = m.image_to_depth(topics["/cbf_camera/depth/image_raw"][0][2])
    np.testing.assert_allclose(np.nanmin(depth), float(rows[0]["min_depth"]), rtol=1e-6)
