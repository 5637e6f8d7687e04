"""Tracking health and map staleness: the monitor, NerfSlam's ports, and the filter braking."""

import numpy as np
import pytest
from box_rooms import small_box_map, small_box_scene
from pydrake.systems.analysis import Simulator

from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES, VisualCbfFilter
from nerfcbf_drake.safety.predictors import GroundTruthPredictor
from nerfcbf_drake.sensing.camera import cbf_camera_config
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.slam.core import NerfSlamCore
from nerfcbf_drake.slam.health import (
    SLAM_HEALTH_NAMES,
    StalenessConfig,
    TrackingHealthConfig,
    TrackingHealthMonitor,
    apply_planar_motion,
    planar_motion_disagreement,
    stale_pixels,
)
from nerfcbf_drake.slam.system import NerfSlam
from nerfcbf_drake.timing import CONTROL_PERIOD_S
from tests.test_nerf_slam_system import images

START = np.array([-0.8, -0.6, 1.0, 0.6])
COMMAND = np.array([0.3, 0.0, 0.0])  # 3 cm per tick along the body x axis.
HEALTH = {name: i for i, name in enumerate(SLAM_HEALTH_NAMES)}


def test_monitor_hysteresis_and_reasons():
    monitor = TrackingHealthMonitor(TrackingHealthConfig(recover_frames=3))
    good = dict(
        valid_fraction=0.9,
        blank=False,
        inlier_fraction=0.9,
        residual=0.004,
        motion_error=0.002,
        motion_yaw_error=0.001,
    )
    assert all(monitor.update(**good) for _ in range(5))
    np.testing.assert_allclose(monitor.level, 0.004)
    assert not monitor.update(**{**good, "motion_error": 0.2})
    assert "20.0 cm from the motion model" in monitor.reason
    assert not monitor.update(**good) and not monitor.update(**good)  # 2 good: still not.
    assert monitor.update(**good) and monitor.reason == ""  # The 3rd good frame recovers.
    assert not monitor.update(**{**good, "blank": True, "valid_fraction": 0.0})
    assert "blank frame" in monitor.reason
    monitor = TrackingHealthMonitor()
    monitor.update(**good)
    assert not monitor.update(**{**good, "inlier_fraction": 0.1})
    assert "inlier fraction 0.10" in monitor.reason
    monitor = TrackingHealthMonitor()
    monitor.update(**good)
    assert not monitor.update(**{**good, "residual": 0.03})  # > max(2 cm, 4 x 0.4 cm).
    assert "residual" in monitor.reason
    with pytest.raises(ValueError, match="recover_frames"):
        TrackingHealthMonitor(TrackingHealthConfig(recover_frames=0))


def test_an_unverified_view_passes_within_its_dead_reckoning_and_proves_nothing():
    """A view that reaches mostly unexplored space (`unverified`) passes while the dead
    reckoning since the last verified frame is within its limits, fails beyond; it neither
    moves the levels nor clears a fault."""
    c = TrackingHealthConfig(
        recover_frames=2, dead_reckoning_translation=0.1, dead_reckoning_yaw=0.15
    )
    monitor = TrackingHealthMonitor(c)
    good = dict(
        valid_fraction=0.9,
        blank=False,
        inlier_fraction=0.9,
        residual=0.004,
        motion_error=0.002,
        motion_yaw_error=0.001,
    )
    unverified = {
        **good,
        "inlier_fraction": 0.0,
        "residual": np.nan,
        "motion_error": 0.5,
        "stale_fraction": 1.0,
        "unverified": True,
    }
    assert monitor.update(**good)
    assert monitor.update(**unverified, dead_reckoning=(0.09, 0.1)) and monitor.frame_ok
    assert monitor.unverified and monitor.inlier_level == 0.9 and monitor.level == 0.004
    assert not monitor.update(**unverified, dead_reckoning=(0.11, 0.0))
    assert "unverified" in monitor.reason and "11.0 cm" in monitor.reason
    assert not monitor.update(**unverified, dead_reckoning=(0.0, 0.2))
    # Unhealthy: unverified frames within the limits pass but do not recover it...
    assert not monitor.update(**unverified, dead_reckoning=(0.0, 0.0)) and monitor.frame_ok
    assert not monitor.update(**unverified, dead_reckoning=(0.0, 0.0))
    assert not monitor.update(**good)  # ...two verified good frames do.
    assert monitor.update(**good) and not monitor.unverified
    with pytest.raises(ValueError, match="dead_reckoning_translation"):
        TrackingHealthMonitor(TrackingHealthConfig(dead_reckoning_translation=0.0))


def test_planar_motion_disagreement_compares_motions_in_their_own_start_frames():
    # Tracked: 1 m ahead and 10 cm left, +0.05 rad, from the origin facing +x. Odometry: 1 m
    # ahead from elsewhere, facing +y (the same motion in its own frame, less the 10 cm).
    tracked_old, tracked_now = np.array([0.0, 0, 1, 0]), np.array([1.0, 0.1, 1, 0.05])
    odo_old, odo_now = np.array([5.0, 5, 1, np.pi / 2]), np.array([5.0, 6, 1, np.pi / 2])
    translation, yaw = planar_motion_disagreement(tracked_old, tracked_now, odo_old, odo_now)
    np.testing.assert_allclose([translation, yaw], [0.1, 0.05], atol=1e-12)
    # The odometry's motion applied to the tracked start: 1 m ahead along +x, no turn.
    np.testing.assert_allclose(
        apply_planar_motion(tracked_old, odo_old, odo_now), [1.0, 0.0, 0.0], atol=1e-12
    )
    # Yaw wraps: +pi - 0.01 against -pi + 0.01 is 0.02 apart.
    _, yaw = planar_motion_disagreement(
        np.array([0, 0, 0, 0.0]),
        np.array([0, 0, 0, np.pi - 0.01]),
        np.array([0, 0, 0, 0.0]),
        np.array([0, 0, 0, -np.pi + 0.01]),
    )
    np.testing.assert_allclose(yaw, 0.02, atol=1e-9)


def test_blank_means_no_measurement_and_a_view_of_nothing_in_range_is_not_blank():
    from nerfcbf_drake.slam.health import blank_frame

    live = np.full((4, 5, 3), 90, np.uint8)
    depth = np.full((4, 5), 2.0, np.float32)
    assert blank_frame(live, depth, 0.002) == (False, 1.0)
    # Nothing within range (Drake's +inf): open space, a measurement, no return.
    assert blank_frame(live, np.full_like(depth, np.inf), 0.002) == (False, 0.0)
    # No data (0: nearer than the range or a dead sensor; NaN): blank.
    assert blank_frame(live, np.zeros_like(depth), 0.002) == (True, 0.0)
    assert blank_frame(live, np.full_like(depth, np.nan), 0.002) == (True, 0.0)
    assert blank_frame(np.zeros_like(live), depth, 0.002) == (True, 1.0)  # Black colour.
    some = np.zeros_like(depth)
    some[0, 0] = 1.5
    assert blank_frame(live, some, 0.002) == (False, 0.05)
    assert blank_frame(live, some, 0.1)[0]


def test_monitor_fails_a_frame_that_drifted_from_the_odometry():
    c = TrackingHealthConfig(odometry_translation=0.05, odometry_yaw=0.05, odometry_rate=0.1)
    good = dict(
        valid_fraction=0.9,
        blank=False,
        inlier_fraction=0.9,
        residual=0.004,
        motion_error=0.002,
        motion_yaw_error=0.001,
    )
    monitor = TrackingHealthMonitor(c)
    # 5 cm + 10 % of 1 m driven = 15 cm allowed; 0.05 + 10 % of 0.5 rad = 0.1 rad.
    assert monitor.update(**good, odometry=(0.149, 0.099, 1.0, 0.5, 2.0))
    assert monitor.update(**good, odometry=None)  # Not applicable (a jump, the start).
    assert not monitor.update(**good, odometry=(0.151, 0.0, 1.0, 0.5, 2.0))
    assert (
        "pose drifted 15.1 cm / 0.00 rad from the odometry over 2.0 s (1.00 m driven"
        in monitor.reason
    )
    monitor = TrackingHealthMonitor(c)
    assert not monitor.update(**good, odometry=(0.0, 0.101, 1.0, 0.5, 2.0))
    assert monitor.odometry_drifted(0.0, 0.101, 1.0, 0.5)
    assert not monitor.odometry_drifted(0.0, 0.099, 1.0, 0.5)
    with pytest.raises(ValueError, match="odometry_window"):
        TrackingHealthMonitor(TrackingHealthConfig(odometry_window=-1.0))
    with pytest.raises(ValueError, match="odometry_yaw"):
        TrackingHealthMonitor(TrackingHealthConfig(odometry_yaw=0.0))
    with pytest.raises(ValueError, match="blank_valid_fraction"):
        TrackingHealthMonitor(
            TrackingHealthConfig(blank_valid_fraction=0.1, min_valid_fraction=0.05)
        )


def test_stale_pixels_threshold_scales_with_depth():
    observed = np.array([[1.0, 1.0, 3.0, np.inf, 0.0, 2.0]])
    rendered = np.array([[1.02, 1.05, 3.10, 1.0, 1.0, np.inf]])
    config = StalenessConfig(floor=0.03, sigmas=3.0)
    # Perfect sensor: the 3 cm floor; holes (inf, 0) say nothing; a surface the map lacks is
    # stale.
    np.testing.assert_array_equal(
        stale_pixels(observed, rendered, config), [[False, True, True, False, False, True]]
    )
    # sigma(z) = 0.005 z^2: 3 sigma is 1.5 cm at 1 m (the floor holds), 13.5 cm at 3 m (the
    # 10 cm disagreement is noise there).
    np.testing.assert_array_equal(
        stale_pixels(observed, rendered, config, sigma=lambda z: 0.005 * z**2),
        [[False, True, False, False, False, True]],
    )


@pytest.fixture(scope="module")
def box():
    camera = cbf_camera_config()
    return small_box_map(), SceneRenderer(small_box_scene(), camera), camera


def run_slam(nerf_map, renderer, camera, poses, blank=(), sparse=(), **kwargs):
    """Runs NerfSlam (mapping off; `kwargs` to its constructor) over true poses, the command
    COMMAND applied every tick; frames in `blank` are all-zero depth and black colour, frames
    in `sparse` keep one depth return in 100 (the rest +inf: nothing in range, open sky).
    Returns (system, [(tracking_ok, state_estimate) per tick])."""
    system = NerfSlam(
        make_model("single"), NerfSlamCore(nerf_map, camera), poses[0], mapping="off", **kwargs
    )
    context = system.CreateDefaultContext()
    system.GetInputPort("applied_command").FixValue(context, COMMAND)
    simulator = Simulator(system, context)
    outputs = []
    for k, pose in enumerate(poses):
        color, depth = images(renderer, pose)
        if k in blank:
            depth.get_mutable_value().mutable_data[:] = 0.0
            color.get_mutable_value().mutable_data[:, :, :3] = 0
        if k in sparse:
            data = depth.get_mutable_value().mutable_data
            keep = np.zeros(data.shape, bool)
            keep.reshape(-1)[::100] = True
            data[~keep] = np.inf
        system.GetInputPort("color_image").FixValue(context, color)
        system.GetInputPort("depth_image").FixValue(context, depth)
        simulator.AdvanceTo((k + 0.5) * CONTROL_PERIOD_S)
        np.testing.assert_array_equal(
            system.GetOutputPort("tracking_health").Eval(context), system.health_rows[-1]
        )
        outputs.append(
            (
                system.GetOutputPort("tracking_ok").Eval(context)[0],
                system.GetOutputPort("state_estimate").Eval(context).copy(),
            )
        )
    return system, outputs


def drive(box, poses, blank=()):
    """`run_slam` on the box map; returns (tracking_ok per tick, the health rows)."""
    system, outputs = run_slam(*box, poses, blank)
    return np.array([ok for ok, _ in outputs]), np.array(system.health_rows)


def map_with_margin(box, tmp_path, margin):
    """A copy of the box map whose checkpoint margin is `margin` (m)."""
    from nerfcbf_drake.nerf.checkpoint import load_map, save_map
    from nerfcbf_drake.nerf.map import CALIBRATION_KEY

    copy = load_map(save_map(box[0], tmp_path / "map.pt"), small_box_scene())
    copy.metadata[CALIBRATION_KEY] = {"margin_m": margin, "delta": 0.01, "confidence": 0.95}
    return copy


def true_poses(n, jump_at=None, jump=(0.0, 0.2), start=START):
    model = make_model("single")
    poses = [np.asarray(start, dtype=np.float64)]
    for k in range(1, n):
        pose = model.step(poses[-1], COMMAND, CONTROL_PERIOD_S)[0]
        if k == jump_at:
            pose = pose + np.array([jump[0], jump[1], 0.0, 0.0])  # Teleported between ticks.
        poses.append(pose)
    return np.array(poses)


def test_pose_jump_is_unhealthy_at_once_then_recovers(box):
    ok, rows = drive(box, true_poses(12, jump_at=4))
    np.testing.assert_array_equal(ok[:4], 1.0)  # No false alarm before the jump.
    assert ok[4] == 0.0  # The jump's own tick.
    assert rows[4, HEALTH["frame_ok"]] == 0.0
    recovered = 4 + np.argmax(ok[4:] == 1.0)
    assert ok[-1] == 1.0 and recovered <= 4 + 1 + 3  # 3 good frames after the bad one.
    np.testing.assert_array_equal(ok[recovered:], 1.0)


def test_blanked_camera_is_unhealthy_while_blank_then_recovers(box):
    ok, rows = drive(box, true_poses(12), blank=(3, 4, 5))
    np.testing.assert_array_equal(ok[:3], 1.0)
    np.testing.assert_array_equal(ok[3:6], 0.0)
    np.testing.assert_array_equal(rows[3:6, HEALTH["valid_fraction"]], 0.0)
    np.testing.assert_array_equal(ok[6:8], 0.0)  # Hysteresis: 3 good frames needed.
    np.testing.assert_array_equal(ok[8:], 1.0)


def test_a_sparse_view_is_unverified_dead_reckoning_not_a_blank_fault(box):
    """Frames with 1 % of the pixels returning (open sky) are not tracked: unverified, they
    pass while the dead reckoning since the last verified frame stays within 10 cm (3 cm per
    tick here), then fail; an all-zero frame is still blank."""
    system, outputs = run_slam(*box, true_poses(12), blank=(10,), sparse=(3, 4, 5, 6, 7))
    ok = np.array([o for o, _ in outputs])
    rows = np.array(system.health_rows)
    np.testing.assert_allclose(rows[3:8, HEALTH["valid_fraction"]], 0.01, atol=0.002)
    np.testing.assert_array_equal(rows[3:8, HEALTH["unverified"]], 1.0)
    # 3, 6 and 9 cm of dead reckoning pass; 12 and 15 cm fail.
    np.testing.assert_array_equal(rows[3:8, HEALTH["frame_ok"]], [1, 1, 1, 0, 0])
    np.testing.assert_array_equal(ok[:6], 1.0)
    np.testing.assert_array_equal(ok[6:8], 0.0)
    assert rows[10, HEALTH["unverified"]] == 0.0 and rows[10, HEALTH["frame_ok"]] == 0.0
    assert rows[10, HEALTH["valid_fraction"]] == 0.0
    assert "blank frame" in system.health.reason
    # The estimate over the sparse frames is the motion model's: the true poses.
    for k in range(3, 8):
        np.testing.assert_allclose(outputs[k][1][:2], true_poses(12)[k][:2], atol=0.01)


def slid_poses(n, slide):
    """True poses that slide `slide` m per tick sideways (world y) beyond COMMAND's motion:
    what a tracker sees when the robot slips slowly, or what it reports when it drifts."""
    poses = true_poses(n)
    poses[:, 1] += slide * np.arange(n)
    return poses


def test_a_slow_slide_under_the_motion_test_is_caught_by_the_odometry(box, caplog):
    """Tracked and odometry motion part by 2 cm per tick (the motion test allows 8 cm per
    tick): the odometry test fails the frame once the window holds more than 5 cm plus 5 %
    of the distance driven, and the estimate takes the odometry's motion. Here the images
    are right (the robot slips): relocalisation finds the true pose again, the window starts
    there, and the slide fails it again before three good frames could clear the fault, so
    tracking stays unhealthy (the filter brakes) for as long as the two disagree. A straight
    drive longer than the window raises no alarm."""
    _, rows = drive(box, true_poses(26))
    np.testing.assert_array_equal(rows[:, HEALTH["tracking_ok"]], 1.0)
    assert np.nanmax(rows[:, HEALTH["odometry_error"]]) < 0.01
    assert np.nanmax(rows[:, HEALTH["odometry_yaw_error"]]) < 0.01
    assert np.isnan(rows[0, HEALTH["odometry_error"]])  # No window before the first frame.
    poses = slid_poses(14, 0.02)
    with caplog.at_level("WARNING", logger="nerfcbf_drake.slam.system"):
        system, outputs = run_slam(*box, poses)
    rows = np.array(system.health_rows)
    assert rows[1, HEALTH["motion_error"]] < 0.03  # Each tick passes the motion test...
    first = int(np.argmax(rows[:, HEALTH["frame_ok"]] == 0.0))
    assert first == 3  # ...the window does not: 6 cm > 5 cm + 5 % of 9 cm at tick 3.
    np.testing.assert_allclose(rows[first, HEALTH["odometry_error"]], 0.06, atol=0.01)
    unhealthy = [r.getMessage() for r in caplog.records if "tracking unhealthy" in r.getMessage()]
    assert len(unhealthy) == 1 and "from the odometry over 0.3 s" in unhealthy[0]
    # The estimate at the failing frame is the odometry's, not the slid pose.
    np.testing.assert_allclose(outputs[first][1][1], true_poses(14)[first][1], atol=0.01)
    np.testing.assert_array_equal([ok for ok, _ in outputs][first:], 0.0)


def test_a_jump_counts_only_where_the_view_supports_it(box):
    """A tracked pose that jumped from the motion model's is kept (a kidnap) only when the map
    explains clearly more of the view there than at the motion model's pose; otherwise the
    jump is the tracker sliding (`NerfSlam._jump_supported`)."""
    from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC

    poses = true_poses(3)
    system, _ = run_slam(*box, poses)
    X_true = planar_poses_to_X_WC(poses[-1][None])[0]
    X_off = X_true.copy()
    X_off[:3, 3] += np.array([0.0, 0.09, 0.0])
    assert system._jump_supported(None, X_true, X_off)  # The robot moved: the view says so.
    assert not system._jump_supported(None, X_off, X_true)  # The tracker slid off.
    assert not system._jump_supported(None, X_true, X_true)  # No gain, no jump.


def test_filter_brakes_and_flags_while_tracking_is_unhealthy(box):
    _, renderer, camera = box
    model = make_model("single")
    system = VisualCbfFilter(model, GroundTruthPredictor(small_box_scene(), camera))
    context = system.CreateDefaultContext()
    _, depth = images(renderer, START)
    system.GetInputPort("depth_image").FixValue(context, depth)
    system.GetInputPort("nominal_command").FixValue(context, COMMAND)
    system.GetInputPort("state_estimate").FixValue(context, START)
    simulator = Simulator(system, context)
    fault = DIAGNOSTIC_NAMES.index("fault")
    simulator.AdvanceTo(1.0 * CONTROL_PERIOD_S)  # Unconnected: healthy, the nominal passes.
    np.testing.assert_allclose(system.GetOutputPort("command").Eval(context), COMMAND)
    assert system.GetOutputPort("diagnostics").Eval(context)[fault] == 0.0
    system.GetInputPort("tracking_ok").FixValue(context, [0.0])
    simulator.AdvanceTo(2.0 * CONTROL_PERIOD_S)
    np.testing.assert_allclose(
        system.GetOutputPort("command").Eval(context), model.brake_command(START, CONTROL_PERIOD_S)
    )
    diagnostics = system.GetOutputPort("diagnostics").Eval(context)
    assert diagnostics[fault] == 1.0 and np.isfinite(diagnostics[0])  # h still reported.
    system.GetInputPort("tracking_ok").FixValue(context, [1.0])
    simulator.AdvanceTo(3.0 * CONTROL_PERIOD_S)
    np.testing.assert_allclose(system.GetOutputPort("command").Eval(context), COMMAND)


@pytest.mark.slow  # ~50 s on 2 loaded cores (the box map's training included).
def test_closed_loop_jump_and_blank_camera_brake_flagged_then_recover(tmp_path, monkeypatch):
    """The teleop diagram with NeRF foresight and live tracking in the box room: the robot
    teleported 20 cm sideways between two ticks, later SLAM's depth blanked (all zero) for 3
    ticks; the filter brakes with the fault flag on the very tick, and drives again after
    recovery."""
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.nerf.checkpoint import save_map
    from nerfcbf_drake.sim.diagram import build_teleop_diagram, create_context
    from nerfcbf_drake.slam import system as slam_system
    from nerfcbf_drake.timing import FILTER_OFFSET_S, PLANT_OFFSET_S

    scene = small_box_scene()
    map_path = save_map(small_box_map(), tmp_path / "box_map.pt")
    config = TeleopConfig(
        policy="forward",
        scene=str(scene.path),
        map=str(map_path),
        mapping="off",
        rig="front",
        start=[-1.6, 0.0, 1.0, 0.0],
        robot="single",
        headless=True,
    )
    diagram, systems = build_teleop_diagram(config, scene=scene)
    context = create_context(diagram, systems)
    simulator = Simulator(diagram, context)
    station_context = systems.station.GetMyContextFromRoot(context)
    filter_context = systems.safety_filter.GetMyContextFromRoot(context)
    fault = DIAGNOSTIC_NAMES.index("fault")
    blinded = {"on": False}
    read = slam_system.depth_image_to_array
    monkeypatch.setattr(
        slam_system,
        "depth_image_to_array",
        lambda image: np.zeros_like(read(image)) if blinded["on"] else read(image),
    )
    faults, speeds = [], []
    for k in range(20):
        if k == 4:  # Teleported between ticks 3 and 4.
            x = systems.station.GetOutputPort("state").Eval(station_context).copy()
            x[1] += 0.2
            systems.station.initialize(context, x)
        blinded["on"] = k in (12, 13, 14)
        simulator.AdvanceTo(k * CONTROL_PERIOD_S + 0.5 * (FILTER_OFFSET_S + PLANT_OFFSET_S))
        faults.append(
            systems.safety_filter.GetOutputPort("diagnostics").Eval(filter_context)[fault]
        )
        speeds.append(systems.safety_filter.GetOutputPort("command").Eval(filter_context)[0])
    faults, speeds = np.array(faults), np.array(speeds)
    np.testing.assert_array_equal(faults[:4], 0.0)  # No false alarm before.
    assert faults[4] == 1.0 and speeds[4] == 0.0  # The jump's own tick: braked, flagged.
    assert faults[8:12].max() == 0.0 and speeds[8:12].max() > 0.0  # Recovered, driving.
    np.testing.assert_array_equal(faults[12:15], 1.0)  # Blank: flagged on each tick...
    np.testing.assert_array_equal(speeds[12:15], 0.0)
    np.testing.assert_array_equal(faults[-3:], 0.0)  # ...and healthy 3 good frames later.


def test_suspicious_frames_and_relocalisation_verdicts():
    monitor = TrackingHealthMonitor(TrackingHealthConfig(inlier_drop=0.15))
    good = dict(
        valid_fraction=0.9,
        blank=False,
        inlier_fraction=0.98,
        residual=0.004,
        motion_error=0.002,
        motion_yaw_error=0.001,
    )
    assert not monitor.suspicious(0.1)  # No running level yet: nothing to compare with.
    monitor.update(**good)
    np.testing.assert_allclose(monitor.inlier_level, 0.98)
    assert not monitor.suspicious(0.84) and monitor.suspicious(0.82)
    assert monitor.suspicious(np.nan)
    # The search found the tracked pose again (or nothing better): no fault.
    assert monitor.relocalisation_verdict(0.75, 0.76, 0.20, 0.0) == ("confirmed", "")
    assert monitor.relocalisation_verdict(0.75, 0.99, 0.02, 0.01) == ("confirmed", "")
    # Clearly better 20 cm away, back to the level: diverged; better but not back: lost.
    verdict, reason = monitor.relocalisation_verdict(0.75, 0.99, 0.20, 0.0)
    assert verdict == "diverged" and "relocalised 20.0 cm" in reason
    verdict, reason = monitor.relocalisation_verdict(0.40, 0.60, 0.0, 0.1)
    assert verdict == "lost" and "0.40 -> 0.60" in reason
    assert not monitor.update(**good, divergence=reason) and monitor.reason.startswith(reason)
    np.testing.assert_allclose(monitor.inlier_level, 0.98)  # A failed frame: level unchanged.
    with pytest.raises(ValueError, match="inlier_drop"):
        TrackingHealthMonitor(TrackingHealthConfig(inlier_drop=1.5))


def test_relocalisation_recovers_a_jump_beyond_the_trackers_basin(box):
    """A 20 cm sideways offset of the guess: Gauss-Newton stays near the guess (its outlier
    band is 12 cm), the grid search + refinement lands on the true pose."""
    from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
    from nerfcbf_drake.slam.relocalise import RelocalisationConfig, candidate_poses, relocalise

    nerf_map, renderer, camera = box
    core = NerfSlamCore(nerf_map, camera)
    truth = np.array([-1.0, 0.0, 1.0, 0.0])
    X_true = planar_poses_to_X_WC(truth[None])[0]
    X_guess = planar_poses_to_X_WC((truth + [0.0, 0.2, 0.0, 0.0])[None])[0]
    depth = renderer.render_depth(X_true[None])[0]
    X_tracked = core.track(None, depth, X_guess)
    tracked_error = np.linalg.norm(X_tracked[:3, 3] - X_true[:3, 3])
    assert tracked_error > 0.1  # The defect: the tracker keeps (most of) the wrong guess.
    X, fit = relocalise(core, core.last_points, X_tracked)
    np.testing.assert_allclose(X[:3, 3], X_true[:3, 3], atol=0.02)
    assert fit["inlier_fraction"] > core.last_fit["inlier_fraction"] + 0.1
    # The grid: 7 x 7 offsets x 7 yaws by default, the tracked pose among them.
    poses = candidate_poses(X_tracked, RelocalisationConfig())
    assert len(poses) == 7**3
    assert np.min(np.abs(poses - X_tracked).reshape(len(poses), -1).max(axis=1)) < 1e-12
    with pytest.raises(ValueError, match="step"):
        RelocalisationConfig(step=0.0).validate()


def test_jump_is_relocalised_on_its_own_tick(box):
    """NerfSlam adopts the relocalised pose on the jump's tick (flagged), so the estimate is
    right again at once, not only after the motion-model test's 3 recovery frames."""
    # Facing the far wall: the floor, ceiling and side walls fit the sideways-jumped pose.
    poses = true_poses(8, jump_at=4, jump=(0.0, 0.2), start=[-1.6, 0.0, 1.0, 0.0])
    system, outputs = run_slam(*box, poses)
    errors = [
        np.linalg.norm(estimate[:2] - pose[:2]) for (_, estimate), pose in zip(outputs, poses)
    ]
    rows = np.array(system.health_rows)
    assert rows[4, HEALTH["frame_ok"]] == 0.0
    np.testing.assert_array_less(np.array(errors), 0.02)  # Including the jump's tick.
    np.testing.assert_array_equal(rows[:4, HEALTH["relocalised"]], 0.0)  # Not tried before.
    assert rows[4, HEALTH["relocalised"]] == 2.0  # Diverged: the relocalised pose adopted.
    assert rows[4, HEALTH["relocalise_distance"]] > 0.1


def drive_late(box, poses, latency, connect_frame_time, drop=()):
    """NerfSlam (mapping off) reading at tick k the frame of tick k - latency (none yet: an
    all-zero frame at -inf); ticks in `drop` deliver no new frame (the previous one again).
    Returns (estimate errors, frame-state errors, health rows)."""
    nerf_map, renderer, camera = box
    system = NerfSlam(make_model("single"), NerfSlamCore(nerf_map, camera), poses[0], mapping="off")
    context = system.CreateDefaultContext()
    system.GetInputPort("applied_command").FixValue(context, COMMAND)
    simulator = Simulator(system, context)
    errors, frame_errors, shown = [], [], -1
    for k, pose in enumerate(poses):
        if k - latency >= 0 and k not in drop:
            shown = k - latency
        color, depth = images(renderer, poses[max(shown, 0)])
        if shown < 0:
            depth.get_mutable_value().mutable_data[:] = 0.0
        system.GetInputPort("color_image").FixValue(context, color)
        system.GetInputPort("depth_image").FixValue(context, depth)
        if connect_frame_time:
            system.GetInputPort("frame_time").FixValue(
                context, [shown * CONTROL_PERIOD_S if shown >= 0 else -np.inf]
            )
        simulator.AdvanceTo((k + 0.5) * CONTROL_PERIOD_S)
        errors.append(
            np.linalg.norm(system.GetOutputPort("state_estimate").Eval(context)[:2] - pose[:2])
        )
        frame_errors.append(
            np.linalg.norm(
                system.GetOutputPort("frame_state_estimate").Eval(context)[:2]
                - poses[max(shown, 0)][:2]
            )
        )
    return np.array(errors), np.array(frame_errors), np.array(system.health_rows)


def test_late_frames_are_tracked_at_their_own_time(box):
    """Frames 2 ticks late (and one dropped): tracked at the frame's tick and propagated with
    the commands since, the estimate stays within 1 cm; read as current (frame_time
    unconnected) the tracker drags the estimate back towards the old pose."""
    poses = true_poses(12)
    errors, frame_errors, rows = drive_late(box, poses, 2, True, drop=(7,))
    np.testing.assert_array_less(errors, 0.01)
    np.testing.assert_array_less(frame_errors, 0.01)
    # Ticks 0 and 1 (nothing delivered yet) and 7 (the dropped frame) are dead reckoning:
    # no frame judged, the verdict kept.
    judged = np.isfinite(rows[:, HEALTH["frame_ok"]])
    np.testing.assert_array_equal(np.flatnonzero(~judged), [0, 1, 7])
    np.testing.assert_array_equal(rows[:, HEALTH["tracking_ok"]], 1.0)
    stale_errors, _, _ = drive_late(box, poses, 2, False)
    assert stale_errors[4:].mean() > 0.03  # About the 6 cm the robot moved in 2 ticks.


@pytest.mark.parametrize("error", [0.0, 0.06])
def test_a_map_with_injected_error_raises_the_margin_online(box, tmp_path, error):
    """A copy of the box map whose surfaces all lie `error` farther than they are (its SDF
    lowered by that), with a checkpoint margin of 2 cm: the live scores (map min depth minus
    the frame's) raise the margin in effect to about the error, and the predictor uses it;
    the clean map's scores (~1 cm) leave the checkpoint's margin as it is."""
    import torch

    from nerfcbf_drake.nerf.predictor import NerfPredictor

    _, renderer, camera = box
    copy = map_with_margin(box, tmp_path, 0.02)
    with torch.no_grad():
        copy.field.sdf -= error
    copy.commit()
    system, _ = run_slam(copy, renderer, camera, true_poses(6))
    rows = np.array(system.health_rows)
    np.testing.assert_array_equal(rows[:, HEALTH["tracking_ok"]], 1.0)
    scores = rows[:, HEALTH["margin_score"]]
    # The envelope of the live scores (too few for a 1 % bound), never below 2 cm.
    np.testing.assert_allclose(
        rows[:, HEALTH["margin"]], np.maximum(0.02, np.maximum.accumulate(scores))
    )
    assert copy.calibrated_margin == 0.02
    if error:
        assert scores.min() > 0.03 and copy.margin > 0.04
    else:
        assert scores.max() < 0.02 and copy.margin == 0.02
    assert NerfPredictor(copy, camera).margin == copy.margin


@pytest.mark.parametrize("skip_new_objects", [True, False])
def test_a_box_put_down_after_mapping_is_neither_map_error_nor_a_tracking_fault(
    box, tmp_path, skip_new_objects
):
    """The box room's map, then a 0.4 x 0.4 x 1.6 m box put down 0.9 m ahead of the robot:
    the staleness monitor flags it, but it is the world's change, not the map's error: the
    live margin stays at the checkpoint's 2 cm and tracking stays healthy with its inlier
    fraction judged on the points the map should explain. Scoring the box in (the old rule,
    `skip_new_objects=False`) raises the whole map's margin by decimetres."""
    from nerfcbf_drake.scenes.boxes import SceneBox, add_boxes
    from nerfcbf_drake.slam.online_margin import OnlineMarginConfig

    camera = box[2]
    copy = map_with_margin(box, tmp_path, 0.02)
    ahead = START[:2] + 0.9 * np.array([np.cos(START[3]), np.sin(START[3])])
    changed = add_boxes(
        small_box_scene(), [SceneBox([ahead[0], ahead[1], 0.8], [0.4, 0.4, 1.6], float(START[3]))]
    )
    system, _ = run_slam(
        copy,
        SceneRenderer(changed, camera),
        camera,
        true_poses(8),
        online_margin=OnlineMarginConfig(skip_new_objects=skip_new_objects),
    )
    rows = np.array(system.health_rows)
    assert rows[:, HEALTH["stale_pixels"]].min() >= 200  # The box is seen, flagged stale.
    np.testing.assert_array_equal(rows[:, HEALTH["tracking_ok"]], 1.0)
    assert rows[:, HEALTH["inlier_fraction"]].min() > 0.9
    if skip_new_objects:
        assert copy.margin < 0.03, copy.margin
    else:
        assert copy.margin > 0.3, copy.margin
