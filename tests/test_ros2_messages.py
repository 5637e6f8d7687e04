"""The ROS 2 conversions (nerfcbf_drake/ros2/messages.py), each round-tripped through rosbags'
own CDR (serialize_cdr / deserialize_cdr with the ROS 2 Jazzy definitions)."""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from nerfcbf_drake.ros2 import messages as m
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES
from nerfcbf_drake.sensing.camera import PinholeCameraConfig, cbf_camera_config


def cdr(message):
    """The message after a trip through its CDR bytes."""
    return m.deserialize(m.serialize(message), message.__msgtype__)


def test_depth_32fc1_round_trip_is_exact_with_zero_and_inf():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.01, 9.0, (68, 120)).astype(np.float32)
    depth[0, 0], depth[1, 1] = 0.0, np.inf  # Contact and beyond range keep their meaning.
    msg = cdr(m.depth_to_image(depth, 12.3, "cbf_camera_optical"))
    assert (msg.encoding, msg.height, msg.width, msg.step) == ("32FC1", 68, 120, 480)
    assert msg.header.frame_id == "cbf_camera_optical"
    assert isinstance(msg.data, np.ndarray)  # A buffer, never a list.
    out = m.image_to_depth(msg, cbf_camera_config())
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, depth)


def test_depth_16uc1_is_millimetres_and_no_return_reads_nan():
    depth = np.array([[1.2344, 0.0015, np.inf], [np.nan, 70.0, 3.0]], np.float32)
    msg = cdr(m.depth_to_image(depth, 0.0, "cam", encoding="16UC1"))
    assert (msg.encoding, msg.step) == ("16UC1", 6)
    np.testing.assert_array_equal(msg.data.view("<u2").reshape(2, 3), [[1234, 2, 0], [0, 0, 3000]])
    out = m.image_to_depth(msg)
    np.testing.assert_allclose(out[0, :2], [1.234, 0.002], rtol=0, atol=1e-7)
    assert np.isnan(out[0, 2]) and np.isnan(out[1, 0]) and np.isnan(out[1, 1])
    assert out[1, 2] == np.float32(3.0)


def test_big_endian_depth_is_read_in_its_byte_order():
    depth = np.array([[1.5, 2.25]], np.float32)
    msg = m.depth_to_image(depth, 0.0, "cam")
    msg.is_bigendian = 1
    msg.data = depth.astype(">f4").view(np.uint8).reshape(-1)
    np.testing.assert_array_equal(m.image_to_depth(cdr(msg)), depth)


@pytest.mark.parametrize(
    "change, words",
    [
        (dict(encoding="mono8"), "Image.encoding is 'mono8'"),
        (dict(step=100), "Image.step is 100"),
        (dict(height=3), "Image.data has 32640 bytes"),
    ],
)
def test_bad_depth_images_name_the_field(change, words):
    msg = m.depth_to_image(np.ones((68, 120), np.float32), 0.0, "cam")
    for key, value in change.items():
        setattr(msg, key, value)
    with pytest.raises(m.MessageError, match=words.replace("(", r"\(")):
        m.image_to_depth(cdr(msg))


def test_depth_of_another_size_than_the_camera_is_refused():
    msg = m.depth_to_image(np.ones((480, 640), np.float32), 0.0, "cam")
    with pytest.raises(m.MessageError, match="480x640, the camera's is 68x120"):
        m.image_to_depth(msg, cbf_camera_config())


def test_colour_round_trips_and_bgr_is_reordered():
    rng = np.random.default_rng(1)
    rgba = rng.integers(0, 256, (4, 5, 4), dtype=np.uint8)
    for image in (rgba, rgba[:, :, :3]):
        msg = cdr(m.color_to_image(image, 0.5, "cam"))
        assert msg.encoding == ("rgba8" if image.shape[2] == 4 else "rgb8")
        np.testing.assert_array_equal(m.image_to_color(msg), image)
    bgr = m.color_to_image(rgba[:, :, 2::-1], 0.5, "cam")
    bgr.encoding = "bgr8"
    np.testing.assert_array_equal(m.image_to_color(cdr(bgr)), rgba[:, :, :3])


def test_camera_info_is_ros_pixel_convention_and_reads_back():
    camera = cbf_camera_config()
    msg = cdr(m.camera_info(camera, 1.0, "cbf_camera_optical"))
    assert (msg.width, msg.height, msg.distortion_model) == (120, 68, "plumb_bob")
    np.testing.assert_allclose(msg.k, [60.0, 0, 59.45, 0, 60.0, 33.45, 0, 0, 1])
    np.testing.assert_allclose(
        np.asarray(msg.p).reshape(3, 4)[:, :3], np.asarray(msg.k).reshape(3, 3)
    )
    back = m.camera_from_info(msg, camera)
    for name in ("width", "height", "fx", "fy", "cx", "cy", "depth_max"):
        assert getattr(back, name) == pytest.approx(getattr(camera, name), abs=1e-12)
    m.check_camera_info(msg, camera)  # Its own info fits.


def test_camera_info_that_does_not_match_the_camera_is_refused():
    camera = cbf_camera_config()
    other = PinholeCameraConfig(fx=61.0)
    with pytest.raises(m.MessageError, match="CameraInfo.k: fx is 61.0"):
        m.check_camera_info(m.camera_info(other, 0.0, "cam"), camera)
    msg = m.camera_info(camera, 0.0, "cam")
    msg.d = np.array([0.1, 0, 0, 0, 0])
    with pytest.raises(m.MessageError, match="CameraInfo.d must be zero"):
        m.check_camera_info(msg, camera)


@pytest.mark.parametrize(
    "command, fields",
    [
        ([0.7, -0.3], dict(lx=0.7, az=-0.3)),
        ([0.7, 0.2, -0.3], dict(lx=0.7, ly=0.2, az=-0.3)),
        ([0.7, 0.2, 0.1, -0.3], dict(lx=0.7, ly=0.2, lz=0.1, az=-0.3)),
    ],
)
def test_commands_cross_as_rep103_twists(command, fields):
    msg = cdr(m.command_to_twist(command))
    got = dict(
        lx=msg.linear.x,
        ly=msg.linear.y,
        lz=msg.linear.z,
        ax=msg.angular.x,
        ay=msg.angular.y,
        az=msg.angular.z,
    )
    assert got == {**dict(lx=0.0, ly=0.0, lz=0.0, ax=0.0, ay=0.0, az=0.0), **fields}
    np.testing.assert_array_equal(m.twist_to_command(msg, len(command)), command)
    stamped = cdr(m.command_to_twist_stamped(command, 2.5))
    u, t = m.twist_stamped_to_command(stamped, len(command))
    np.testing.assert_array_equal(u, command)
    assert (t, stamped.header.frame_id) == (2.5, "base_link")


def test_a_twist_component_the_robot_lacks_is_ignored_and_nan_refused():
    msg = m.command_to_twist([0.5, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(m.twist_to_command(msg, 2), [0.5, 0.3])
    msg.linear.y = math.nan
    with pytest.raises(m.MessageError, match="Twist.linear.y is nan"):
        m.twist_to_command(msg, 3)


def test_stamps_are_nanoseconds():
    msg = m.stamp(12.3456789012)
    assert (msg.sec, msg.nanosec) == (12, 345678901)
    assert m.stamp_seconds(m.stamp(0.1)) == pytest.approx(0.1, abs=1e-12)
    with pytest.raises(m.MessageError, match="stamp"):
        m.stamp(-1.0)


def test_planar_pose_and_X_WB_round_trip():
    pose = np.array([1.5, -2.0, 0.4, 2.9])
    msg = cdr(m.pose_to_pose_stamped(pose, 3.0))
    assert msg.header.frame_id == "map"
    np.testing.assert_allclose(m.pose_stamped_to_planar(msg), pose, rtol=0, atol=1e-15)
    X = RigidTransform(RollPitchYaw(0.1, -0.2, 0.3), [1.0, 2.0, 3.0])
    X_back = m.pose_stamped_to_X_WB(cdr(m.pose_to_pose_stamped(X, 0.0)))
    np.testing.assert_allclose(X_back.GetAsMatrix4(), X.GetAsMatrix4(), atol=1e-14)


def test_a_pose_that_is_not_a_rotation_is_refused():
    msg = m.pose_to_pose_stamped([0, 0, 0, 0], 0.0)
    msg.pose.orientation.w = 2.0
    with pytest.raises(m.MessageError, match="PoseStamped.pose.orientation is not a unit"):
        m.pose_stamped_to_planar(msg)


@pytest.mark.parametrize(
    "state",
    [
        [1.0, 2.0, 0.5, 0.3],
        [1.0, 2.0, 0.5, 0.3, -0.4],
        [1.0, 2.0, 0.5, 2.3, 0.4, -0.2],
        [1.0, 2.0, 0.5, -1.3, 0.4, -0.2, 0.1],
    ],
)
def test_odometry_round_trips_states_with_the_twist_in_the_body_frame(state):
    msg = cdr(m.state_to_odometry(state, 0.2))
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    np.testing.assert_allclose(m.odometry_to_state(msg, len(state)), state, rtol=0, atol=1e-15)
    if len(state) >= 6:  # World velocity -> body frame: forward = v . heading.
        yaw = state[3]
        forward = math.cos(yaw) * state[4] + math.sin(yaw) * state[5]
        assert msg.twist.twist.linear.x == pytest.approx(forward, abs=1e-15)


def test_filter_state_crosses_as_diagnostic_array_exactly():
    rng = np.random.default_rng(2)
    diagnostics = rng.normal(size=len(DIAGNOSTIC_NAMES))
    diagnostics[DIAGNOSTIC_NAMES.index("intervened")] = 1.0
    diagnostics[DIAGNOSTIC_NAMES.index("fault")] = 0.0
    diagnostics[DIAGNOSTIC_NAMES.index("min_depth")] = np.nan
    state = m.filter_state_from_diagnostics(diagnostics, DIAGNOSTIC_NAMES, reason="barrier")
    msg = cdr(m.filter_state_to_diagnostics(state, 0.3, hardware_id="visual_cbf_filter"))
    status = msg.status[0]
    assert (status.level, status.name, status.message) == (1, m.FILTER_STATUS_NAME, "barrier")
    back = m.diagnostics_to_filter_state(msg, DIAGNOSTIC_NAMES)
    np.testing.assert_array_equal(list(back.values.values()), diagnostics)
    assert (back.reason, back.health, back.intervened) == ("barrier", "ok", True)
    assert back.barrier == diagnostics[0]
    faulted = m.FilterState({"h": 1.0, "fault": 0.0}, health="depth_image: stale")
    assert cdr(m.filter_state_to_diagnostics(faulted, 0.0)).status[0].level == 2


def test_a_diagnostic_array_without_the_filter_status_is_refused():
    state = m.FilterState({"h": 1.0})
    msg = m.filter_state_to_diagnostics(state, 0.0)
    msg.status[0].values[0].value = "high"
    with pytest.raises(m.MessageError, match=r"values\['h'\] is 'high', not a number"):
        m.diagnostics_to_filter_state(msg, ["h"])
    msg.status[0].name = "other"
    with pytest.raises(m.MessageError, match="no status named"):
        m.diagnostics_to_filter_state(msg, ["h"])


def test_transforms_cross_as_tf_messages_and_read_back():
    """A TransformStamped of a RigidTransform or a planar pose, in a TFMessage, round trips
    through rosbags' CDR to the same transform (frames kept)."""
    from pydrake.math import RigidTransform, RollPitchYaw

    X = RigidTransform(RollPitchYaw(0.1, -0.2, 0.3), [1.0, 2.0, 3.0])
    msg = m.tf_message(
        [
            m.transform_stamped(X, 1.5, "base_link", "cam_optical_frame"),
            m.transform_stamped([0.5, -1.0, 0.2, np.pi / 2], 1.5, "odom", "base_link"),
        ]
    )
    back = m.deserialize(m.serialize(msg), m.TF_MESSAGE)
    mount, base = back.transforms
    assert (mount.header.frame_id, mount.child_frame_id) == ("base_link", "cam_optical_frame")
    assert m.stamp_seconds(mount.header.stamp) == 1.5
    np.testing.assert_allclose(
        m.transform_stamped_to_X(mount).GetAsMatrix4(), X.GetAsMatrix4(), atol=1e-15
    )
    expected = RigidTransform(RollPitchYaw(0.0, 0.0, np.pi / 2), [0.5, -1.0, 0.2])
    np.testing.assert_allclose(
        m.transform_stamped_to_X(base).GetAsMatrix4(), expected.GetAsMatrix4(), atol=1e-15
    )
