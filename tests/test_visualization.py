"""Meshcat views in isolation (no browser): geometry helpers, SafetyFilterViewer, the wiring.

A Meshcat server runs in-process; the tests check what the viewer sent with `HasPath`,
`GetSliderValue` and the `ViewFrame`/`TrailPainter` state the viewer keeps.
"""

import numpy as np
import pytest
from loopback import loopback_meshcat
from pydrake.systems.analysis import Simulator

from nerfcbf_drake.robots.dynamics import (
    DoubleIntegratorModel,
    DubinsCarModel,
    SingleIntegratorModel,
)
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES
from nerfcbf_drake.sensing.camera import cbf_camera_config
from nerfcbf_drake.sim import visualization as viz
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S, PLANT_OFFSET_S


@pytest.fixture(scope="module")
def meshcat_server():
    return loopback_meshcat()


@pytest.fixture
def meshcat(meshcat_server):
    meshcat_server.Delete()
    meshcat_server.DeleteAddedControls()
    yield meshcat_server
    meshcat_server.Delete()
    meshcat_server.DeleteAddedControls()


def diagnostics(h=-1.0, h_next=-0.8, intervention=0.0, intervened=False, infeasible=False):
    values = dict(
        h=h,
        h_next=h_next,
        intervention=intervention,
        intervened=float(intervened),
        infeasible=float(infeasible),
        candidates=1.0,
        compute_ms=1.0,
        min_depth=0.1 - h,
        fault=0.0,
    )
    return np.array([values[name] for name in DIAGNOSTIC_NAMES])


class ViewerRig:
    """A SafetyFilterViewer alone in a Simulator with fixed input values."""

    def __init__(self, meshcat, model=None, d_c=0.1, **kwargs):
        self.model = model or SingleIntegratorModel()
        self.viewer = viz.SafetyFilterViewer(
            meshcat, self.model, cbf_camera_config(), d_c, **kwargs
        )
        self.simulator = Simulator(self.viewer)
        self.context = self.simulator.get_mutable_context()
        self.ticks = 0
        self.set(
            state=np.r_[0.0, 0.0, 1.0, 0.0, np.zeros(self.model.state_size - 4)],
            nominal=np.zeros(self.model.command_size),
            command=np.zeros(self.model.command_size),
            diag=diagnostics(),
        )

    def set(self, state=None, nominal=None, command=None, diag=None):
        for name, value in (
            ("state", state),
            ("nominal_command", nominal),
            ("command", command),
            ("diagnostics", diag),
        ):
            if value is not None:
                self.viewer.GetInputPort(name).FixValue(self.context, np.asarray(value, float))

    def tick(self, **values):
        """Sets the inputs and runs up to just after the next control tick's publish."""
        self.set(**values)
        if self.ticks == 0:
            self.simulator.Initialize()
        self.simulator.AdvanceTo(self.ticks * CONTROL_PERIOD_S + PLANT_OFFSET_S)
        self.ticks += 1
        return self.viewer.last


# --- Geometry helpers ------------------------------------------------------------------------


def test_frustum_corners_match_the_cbf_camera_field_of_view():
    camera = cbf_camera_config()
    corners = viz.frustum_corners_B(camera, 2.0)
    # Body frame: x forward, y left, z up; the image's top-left corner is up and to the left.
    np.testing.assert_allclose(corners[:, 0], 2.0)
    np.testing.assert_allclose(
        corners[0, 1:], [2.0 * camera.cx / camera.fx, 2.0 * camera.cy / camera.fy]
    )
    np.testing.assert_allclose(
        corners[2, 1:],
        [
            -2.0 * (camera.width - camera.cx) / camera.fx,
            -2.0 * (camera.height - camera.cy) / camera.fy,
        ],
    )
    half_fov_deg = np.degrees(np.arctan2(corners[0, 1], 2.0))
    assert 44.0 < half_fov_deg < 46.0  # About 90 degrees across.
    (start, end), (dc_start, dc_end) = viz.frustum_segments(camera, 2.0, 0.1)
    assert start.shape == end.shape == (3, 8)
    np.testing.assert_allclose(start[:, :4], 0.0)  # Four edges from the optical centre.
    np.testing.assert_allclose(dc_start[0], 0.1)  # The d_c rectangle sits at depth d_c.
    assert dc_start.shape == dc_end.shape == (3, 4)


def test_arrow_mesh_points_along_the_vector_and_vanishes_when_tiny():
    vertices, faces = viz.arrow_mesh([0.0, 0.5], 0.03)
    assert vertices.shape == (3, 14) and faces.shape == (3, 6)
    tips = vertices[:, np.argmax(vertices[1])]
    np.testing.assert_allclose(tips, [0.0, 0.5, 0.0], atol=1e-12)
    assert vertices[1].min() == pytest.approx(0.0)
    assert faces.max() < vertices.shape[1]
    assert viz.arrow_mesh([1e-4, 0.0], 0.03) is None


def test_arrow_mesh_points_up_or_down_for_a_vertical_vector():
    """A robot that climbs: the arrow follows the vertical part, its flat arrows cross it."""
    vertices, _ = viz.arrow_mesh([0.0, 0.0, -0.5], 0.03)
    np.testing.assert_allclose(vertices[:, np.argmin(vertices[2])], [0.0, 0.0, -0.5], atol=1e-12)
    assert vertices[2].max() == pytest.approx(0.0)
    # Both flat arrows are 2.5 x 0.03 wide at the head: along world y and along world x.
    np.testing.assert_allclose(np.abs(vertices[:2]).max(axis=1), [1.25 * 0.03] * 2, atol=1e-12)
    slanted, _ = viz.arrow_mesh([0.3, 0.0, 0.4], 0.03)
    np.testing.assert_allclose(slanted[:, np.argmax(slanted[2])], [0.3, 0.0, 0.4], atol=1e-12)


def test_ribbon_mesh_covers_each_segment():
    starts = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    ends = np.array([[1.0, 0.0, 1.0], [1.0, 2.0, 1.0]])
    vertices, faces = viz.ribbon_mesh(starts, ends, 0.02)
    assert vertices.shape == (3, 16) and faces.shape == (3, 8)
    assert faces.dtype == np.int32 and faces.max() == 15
    np.testing.assert_allclose(vertices[0].min(), 0.0)
    np.testing.assert_allclose(vertices[1].max(), 2.0)
    np.testing.assert_allclose(vertices[1].min(), -0.01)  # Half the width beside segment 0.
    np.testing.assert_allclose(vertices[0].max(), 1.01)  # And beside segment 1.
    np.testing.assert_allclose(vertices[2].min(), 1.0 - 0.01)  # The vertical strip.


def test_command_vectors_in_the_world_frame():
    yaw90 = [0.0, 0.0, 1.0, np.pi / 2]
    np.testing.assert_allclose(
        viz.command_vector_world(SingleIntegratorModel(), yaw90, [1.0, 0.5, 0.3]),
        [-0.5, 1.0],
        atol=1e-12,
    )
    np.testing.assert_allclose(
        viz.command_vector_world(DubinsCarModel(), yaw90, [2.0, 0.3]), [0.0, 2.0], atol=1e-12
    )
    # Double integrator: the commanded acceleration, not the velocity in the state.
    np.testing.assert_allclose(
        viz.command_vector_world(DoubleIntegratorModel(), yaw90 + [5.0, 0.0], [1.0, 0.0, 0.0]),
        [0.0, 1.0],
        atol=1e-12,
    )
    assert viz.ARROW_QUANTITY["double"] == "acceleration"
    # A model that climbs: [v_forward, v_left, v_up, yaw_rate] -> a 3-D world vector.
    from nerfcbf_drake.robots.toplevel import RateLimitedVelocity3DModel

    model = RateLimitedVelocity3DModel()
    state = np.r_[yaw90, np.zeros(model.state_size - 4)]
    np.testing.assert_allclose(
        viz.command_vector_world(model, state, [1.0, 0.5, -0.4, 0.2]), [-0.5, 1.0, -0.4], atol=1e-12
    )
    assert viz.ARROW_QUANTITY["ratelimited3d"] == "velocity"  # Its command is a velocity target.


def test_gauge_fill_is_centred_on_h_zero():
    assert viz.gauge_fill(-10.0) == pytest.approx(-viz.GAUGE_HALF_HEIGHT)
    assert viz.gauge_fill(10.0) == pytest.approx(viz.GAUGE_HALF_HEIGHT)
    assert viz.gauge_fill(-np.inf) == -viz.GAUGE_HALF_HEIGHT
    assert viz.gauge_fill(np.inf) == viz.GAUGE_HALF_HEIGHT  # Unusable image: full alarm.
    assert np.isnan(viz.gauge_fill(np.nan))
    assert 0.0 < viz.gauge_fill(0.0) <= viz.GAUGE_MIN_FILL
    near, far = viz.gauge_fill(-0.1), viz.gauge_fill(-1.0)
    assert far < near < 0.0  # Safer (more negative h): longer bar downwards.


def test_decision_colors():
    assert viz.decision_color(False, False) == viz.PASS_COLOR
    assert viz.decision_color(True, False) == viz.INTERVENE_COLOR
    assert viz.decision_color(True, True) == viz.INFEASIBLE_COLOR
    assert viz.decision_color(False, False, np.nan) == viz.UNKNOWN_COLOR


# --- SafetyFilterViewer ----------------------------------------------------------------------


def test_viewer_ports_and_timing(meshcat):
    rig = ViewerRig(meshcat)
    v = rig.viewer
    assert [v.get_input_port(i).get_name() for i in range(v.num_input_ports())] == [
        "state",
        "nominal_command",
        "command",
        "diagnostics",
    ]
    assert v.num_output_ports() == 0
    assert v.GetInputPort("diagnostics").size() == len(DIAGNOSTIC_NAMES)
    assert FILTER_OFFSET_S < viz.VIEW_OFFSET_S < PLANT_OFFSET_S
    assert rig.tick() is not None
    assert v.last.t == pytest.approx(viz.VIEW_OFFSET_S)
    rig.tick()
    assert v.last.t == pytest.approx(CONTROL_PERIOD_S + viz.VIEW_OFFSET_S)


def test_viewer_draws_static_parts_on_initialization(meshcat):
    rig = ViewerRig(meshcat)
    rig.simulator.Initialize()
    p = viz.VIEW_PATH
    for path in (
        "robot/frustum/lines",
        "robot/frustum/d_c",
        "robot/frustum/faces",
        "robot/h_gauge/back",
        "robot/h_gauge/zero",
    ):
        assert meshcat.HasPath(f"{p}/{path}"), path
    assert not meshcat.HasPath(f"{p}/trail/pass/0")
    for label, _, _ in viz.SLIDERS:
        assert label in meshcat.GetSliderNames()


def test_viewer_shows_h_and_switches_colour_with_intervened(meshcat):
    rig = ViewerRig(meshcat)
    frame = rig.tick(
        nominal=[1.0, 0.0, 0.0], command=[1.0, 0.0, 0.0], diag=diagnostics(h=-0.9, h_next=-0.8)
    )
    assert frame.gauge_color == viz.PASS_COLOR and not frame.intervened
    assert frame.gauge_fill == pytest.approx(viz.gauge_fill(-0.9)) and frame.gauge_fill < 0
    assert meshcat.HasPath(f"{viz.VIEW_PATH}/robot/h_gauge/fill")
    assert meshcat.GetSliderValue(viz.SLIDERS[0][0]) == pytest.approx(-0.9, abs=1e-3)
    assert meshcat.GetSliderValue(viz.SLIDERS[1][0]) == pytest.approx(-0.8, abs=1e-3)
    np.testing.assert_allclose(frame.nominal_vector, frame.filtered_vector)

    frame = rig.tick(
        nominal=[1.0, 0.0, 0.0],
        command=[0.2, 0.3, 0.0],
        diag=diagnostics(h=-0.05, h_next=-0.03, intervention=0.86, intervened=True),
    )
    assert frame.gauge_color == viz.INTERVENE_COLOR and frame.intervened
    assert frame.gauge_fill == pytest.approx(viz.gauge_fill(-0.05))
    assert meshcat.GetSliderValue(viz.SLIDERS[2][0]) == pytest.approx(0.86, abs=1e-3)
    np.testing.assert_allclose(frame.nominal_vector, [1.0, 0.0])
    np.testing.assert_allclose(frame.filtered_vector, [0.2, 0.3])
    for which in ("nominal", "filtered"):
        assert meshcat.HasPath(f"{viz.VIEW_PATH}/arrows/{which}/arrow")

    frame = rig.tick(
        diag=diagnostics(h=0.2, h_next=0.1, intervention=1.0, intervened=True, infeasible=True)
    )
    assert frame.gauge_color == viz.INFEASIBLE_COLOR and frame.gauge_fill > 0
    assert meshcat.GetSliderValue(viz.SLIDERS[0][0]) == pytest.approx(0.2, abs=1e-3)
    # A NaN h (no decision yet) neither crashes nor leaves a stale slider value.
    frame = rig.tick(diag=diagnostics(h=np.nan, h_next=np.nan, intervention=np.nan))
    assert np.isnan(frame.gauge_fill) and frame.gauge_color == viz.UNKNOWN_COLOR
    for label, _, _ in viz.SLIDERS:
        assert np.isnan(meshcat.GetSliderValue(label)), label
    # The next decision shows again.
    rig.tick(diag=diagnostics(h=-0.4, h_next=-0.3, intervention=0.0))
    assert meshcat.GetSliderValue(viz.SLIDERS[0][0]) == pytest.approx(-0.4, abs=1e-3)


def test_trail_segments_take_the_colour_of_the_decision_that_drove_them(meshcat):
    rig = ViewerRig(meshcat)
    trail = rig.viewer.trail
    rig.tick(state=[0.0, 0.0, 1.0, 0.0], diag=diagnostics(intervened=False))
    assert trail.segment_counts == {"pass": 0, "intervene": 0}  # Nothing travelled yet.
    # Decision at tick 1 intervenes; the move that led here came from tick 0's pass.
    rig.tick(state=[0.1, 0.0, 1.0, 0.0], diag=diagnostics(intervened=True))
    assert trail.segment_counts == {"pass": 1, "intervene": 0}
    rig.tick(state=[0.15, 0.0, 1.0, 0.0], diag=diagnostics(intervened=True))
    assert trail.segment_counts == {"pass": 1, "intervene": 1}
    # Standing still adds nothing.
    rig.tick(state=[0.15, 0.0, 1.0, 0.0], diag=diagnostics(intervened=False))
    assert trail.segment_counts == {"pass": 1, "intervene": 1}
    rig.tick(state=[0.3, 0.0, 1.0, 0.0], diag=diagnostics(intervened=False))
    assert trail.segment_counts == {"pass": 2, "intervene": 1}
    assert meshcat.HasPath(f"{viz.VIEW_PATH}/trail/pass/0")
    assert meshcat.HasPath(f"{viz.VIEW_PATH}/trail/intervene/0")
    # Re-initializing the simulation clears the trail.
    rig.simulator.Initialize()
    assert trail.segment_counts == {"pass": 0, "intervene": 0}
    assert not meshcat.HasPath(f"{viz.VIEW_PATH}/trail/pass/0")


def test_trail_painter_chunks_and_forgets_the_oldest(meshcat):
    trail = viz.TrailPainter(meshcat, "/test_trail", chunk_segments=3, max_segments=7)
    for k in range(10):
        trail.add([0.1 * k, 0.0, 0.0], [0.1 * (k + 1), 0.0, 0.0], intervened=False)
    assert trail.segment_counts["pass"] == 10
    # Chunks of 3: 0, 1, 2 are full (sent when they filled), 3 is open with 1 segment, sent
    # at the next flush; keeping <= 7 dropped chunk 0.
    assert not meshcat.HasPath(trail.chunk_path("pass", 3))
    trail.flush()
    assert not meshcat.HasPath(trail.chunk_path("pass", 0))
    for k in (1, 2, 3):
        assert meshcat.HasPath(trail.chunk_path("pass", k))
    trail.reset()
    assert not meshcat.HasPath("/test_trail")


def test_viewer_tick_is_cheap(meshcat):
    rig = ViewerRig(meshcat)
    times = []
    for k in range(30):
        frame = rig.tick(
            state=[0.05 * k, 0.0, 1.0, 0.0],
            nominal=[1.0, 0.0, 0.0],
            command=[0.5, 0.1, 0.0],
            diag=diagnostics(h=-1.0 + 0.03 * k, intervened=k % 2 == 1),
        )
        times.append(frame.publish_ms)
    assert np.median(times) < 5.0, times  # A few ms at most (measured ~0.5 ms).


def test_double_integrator_viewer_draws_accelerations(meshcat):
    rig = ViewerRig(meshcat, model=DoubleIntegratorModel())
    frame = rig.tick(
        state=[0.0, 0.0, 1.0, 0.0, 0.8, 0.0],
        nominal=[1.0, 0.0, 0.0],
        command=[-2.0, 0.0, 0.0],
        diag=diagnostics(intervened=True),
    )
    np.testing.assert_allclose(frame.nominal_vector, [1.0, 0.0])
    np.testing.assert_allclose(frame.filtered_vector, [-2.0, 0.0])


def test_initial_camera_stays_inside_the_room(meshcat):
    rig = ViewerRig(meshcat, room_bounds=([-3.0, -2.0, 0.0], [3.0, 2.0, 2.5]))
    camera, target = rig.viewer.initial_camera_pose([-2.5, 0.0, 1.0, 0.0])
    assert np.all(camera >= [-3.0 + viz.CAMERA_WALL_MARGIN, -2.0, 0.0])
    assert np.all(camera <= [3.0, 2.0, 2.5 - viz.CAMERA_WALL_MARGIN])
    np.testing.assert_allclose(target, [-2.5 + viz.CAMERA_AHEAD, 0.0, 1.0])


# --- Wiring into the teleop diagram ----------------------------------------------------------


def test_add_meshcat_views_in_the_teleop_diagram(meshcat, box_room):
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.sim.diagram import build_teleop_diagram, create_context

    config = TeleopConfig(
        policy="forward", scene=str(box_room), start=[-1.5, 0.0, 1.0, 0.0], predictor="ground-truth"
    )
    diagram, systems = build_teleop_diagram(config, meshcat=meshcat)
    views = systems.visualizer
    assert isinstance(views, viz.MeshcatViews)
    assert views.visualizer is not None
    viewer = views.safety_filter_viewer
    simulator = Simulator(diagram, create_context(diagram, systems))
    simulator.AdvanceTo(1.0)
    assert meshcat.HasPath(f"/drake/visualizer/{systems.scene.name}")
    assert meshcat.HasPath(f"{viz.VIEW_PATH}/robot/frustum/lines")
    # The viewer shows the decision the logger recorded at the same tick.
    row = systems.logger.table()
    assert viewer.last.t == pytest.approx(0.9 + viz.VIEW_OFFSET_S)
    np.testing.assert_allclose(viewer.last.position, [row["x"][-1], row["y"][-1], row["z"][-1]])
    assert viewer.last.h == pytest.approx(row["h"][-1])
    # Forward at 1 m/s from 4.5 m away: the filter lets it pass, the trail is all blue.
    assert viewer.trail.segment_counts["pass"] == 9
    assert viewer.trail.segment_counts["intervene"] == 0
    np.testing.assert_allclose(viewer.last.nominal_vector, [1.0, 0.0])


def test_rig_frustums_and_the_camera_that_set_the_minimum(meshcat, box_room):
    """A rig draws one frustum per camera, and the viewer follows the filter's `min_camera`:
    0.4 m in front of the wall behind (the side walls 2 m away), it is the back camera."""
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.sim.diagram import build_teleop_diagram, create_context

    config = TeleopConfig(
        policy="stop",
        scene=str(box_room),
        start=[-2.6, 0.0, 1.0, 0.0],
        predictor="ground-truth",
        rig="ring4",
    )
    diagram, systems = build_teleop_diagram(config, meshcat=meshcat)
    viewer = systems.visualizer.safety_filter_viewer
    Simulator(diagram, create_context(diagram, systems)).AdvanceTo(0.3)
    for name in ("frustum", "frustum_left", "frustum_back", "frustum_right"):
        for part in ("lines", "d_c", "faces"):
            assert meshcat.HasPath(f"{viz.VIEW_PATH}/robot/{name}/{part}")
    assert viewer.last.min_camera == 2  # rig order: front, left, back, right.
    # The strip of the four depth images the filter read, every 4th pixel of each.
    assert meshcat.HasPath(f"{viz.VIEW_PATH}/robot/depth_strip")
    assert viewer.last.strip_points == 4 * 17 * 30
    np.testing.assert_allclose(viewer.last.h, 0.1 - 0.4, atol=2e-3)  # d_c - true range.


def test_quadrotor_body_and_its_six_frustums_follow_the_true_body(meshcat, box_room):
    """The quadrotor: Meshcat draws its hub, arms and rotors (the source `quadrotor`), and the
    viewer's robot frame (the cube6 rig's six
    frustums) follows the body's level mount, not the top-level reference."""
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.sim.diagram import build_teleop_diagram, create_context
    from nerfcbf_drake.sim.policies import ScriptSegment

    config = TeleopConfig(
        robot="quadrotor",
        policy="scripted",
        script=[ScriptSegment(0.0, [0.8, 0.0, 0.4, 0.0])],  # forward and up.
        scene=str(box_room),
        start=[-1.5, 0.0, 1.0, 0.0],
        predictor="ground-truth",
    )
    diagram, systems = build_teleop_diagram(config, meshcat=meshcat)
    assert systems.rig.name == "cube6"
    views = systems.visualizer
    viewer = views.safety_filter_viewer
    assert viewer.follow_body and viewer.HasInputPort("body_pose")
    simulator = Simulator(diagram, create_context(diagram, systems))
    t_draw = 0.9 + viz.VIEW_OFFSET_S
    simulator.AdvanceTo(t_draw)
    for part in ("hub", "arm_x", "arm_y", "rotor_0", "rotor_3"):
        assert meshcat.HasPath(f"/drake/visualizer/quadrotor_body/{part}")
    for name in ("frustum", "frustum_left", "frustum_back", "frustum_right"):
        assert meshcat.HasPath(f"{viz.VIEW_PATH}/robot/{name}/lines")
    for name in ("frustum_up", "frustum_down"):
        assert meshcat.HasPath(f"{viz.VIEW_PATH}/robot/{name}/faces")
    # The true body, which lags the reference by its tracking error, is where the view is.
    context = simulator.get_context()
    X_WB = systems.station.GetOutputPort("body_pose").Eval(
        systems.station.GetMyContextFromRoot(context)
    )
    reference = systems.station.GetOutputPort("state").Eval(
        systems.station.GetMyContextFromRoot(context)
    )
    assert viewer.last.t == pytest.approx(t_draw)
    np.testing.assert_allclose(viewer.last.position, X_WB.translation(), atol=1e-12)
    assert np.linalg.norm(X_WB.translation() - reference[:3]) > 1e-3
    assert X_WB.translation()[2] > 1.1  # It climbed.
    X_level = viewer.robot_frame_pose(viewer.GetMyContextFromRoot(context))
    np.testing.assert_allclose(X_level.translation(), X_WB.translation(), atol=1e-12)
    np.testing.assert_allclose(X_level.rotation().matrix()[2], [0.0, 0.0, 1.0], atol=1e-12)
    # The arrows are 3-D: the climb shows.
    assert viewer.last.nominal_vector.shape == (3,)
    np.testing.assert_allclose(viewer.last.nominal_vector, [0.8, 0.0, 0.4], atol=1e-9)
    assert views.visualizer is not None


def test_depth_strip_lays_the_images_out_and_colours_by_depth():
    images = np.full((2, 8, 8), 0.5, np.float32)
    images[1] = np.inf  # nothing in range: grey.
    xyz, rgb = viz.depth_strip_points(images, stride=4, width=0.2, gap=0.0, far=1.0)
    assert xyz.shape == (3, 8) and rgb.shape == (3, 8)
    # Left to right in rig order: the first image's points lie at larger y (the body's left).
    assert xyz[1, :4].min() > xyz[1, 4:].max()
    np.testing.assert_allclose(xyz[1].mean(), viz.STRIP_ORIGIN_B[1] + 0.05, atol=1e-6)
    np.testing.assert_array_equal(rgb[:, 0], [127, 80, 127])  # 0.5 of far: half red, half blue.
    np.testing.assert_array_equal(rgb[:, 4:], 90)


def test_slam_health_viewer_shows_staleness_and_tracking(meshcat):
    from nerfcbf_drake.slam.health import SLAM_HEALTH_NAMES

    viewer = viz.SlamHealthViewer(meshcat, min_stale_pixels=40)
    context = viewer.CreateDefaultContext()
    health = dict.fromkeys(SLAM_HEALTH_NAMES, 0.0)
    simulator = Simulator(viewer, context)
    for k, (ok, stale_pixels, fraction) in enumerate([(1.0, 3, 0.0004), (0.0, 695, 0.085)]):
        health.update(tracking_ok=ok, stale_pixels=stale_pixels, stale_fraction=fraction)
        viewer.get_input_port(0).FixValue(context, list(health.values()))
        simulator.AdvanceTo(k * CONTROL_PERIOD_S + 0.5 * (FILTER_OFFSET_S + PLANT_OFFSET_S))
        assert meshcat.GetSliderValue("SLAM tracking ok") == pytest.approx(ok)
        assert meshcat.GetSliderValue("Stale map fraction") == pytest.approx(fraction, abs=1e-3)
        assert viewer.stale_shown == (stale_pixels >= 40)
    assert meshcat.HasPath(viewer.marker_path)


def test_heavy_messages_are_throttled(meshcat):
    """The depth strip goes out every STRIP_EVERY_TICKS ticks, the trail's open chunk every
    TRAIL_FLUSH_TICKS; the robot's pose every tick."""
    from pydrake.common.value import AbstractValue
    from pydrake.systems.sensors import ImageDepth32F

    from nerfcbf_drake.sensing.rig import make_rig

    rig = make_rig("ring4")
    viewer_rig = ViewerRig(meshcat, rig=rig)
    image = ImageDepth32F(rig.camera.width, rig.camera.height)
    image.mutable_data[:] = 1.0
    for c in rig.cameras:
        viewer_rig.viewer.GetInputPort(f"depth_image_{c.name}").FixValue(
            viewer_rig.context, AbstractValue.Make(image)
        )
    viewer_rig.viewer.GetInputPort("min_camera").FixValue(viewer_rig.context, [0.0])
    strip = f"{viz.VIEW_PATH}/robot/depth_strip"
    trail = f"{viz.VIEW_PATH}/trail/pass/0"
    sent_strip, sent_trail = [], []
    for k in range(2 * viz.TRAIL_FLUSH_TICKS):
        meshcat.Delete(strip)
        viewer_rig.tick(state=[0.1 * k, 0.0, 1.0, 0.0])
        sent_strip.append(meshcat.HasPath(strip))
        sent_trail.append(meshcat.HasPath(trail))
        meshcat.Delete(trail)
    assert sent_strip == [k % viz.STRIP_EVERY_TICKS == 0 for k in range(len(sent_strip))]
    assert sent_trail == [(k + 1) % viz.TRAIL_FLUSH_TICKS == 0 for k in range(len(sent_trail))]
    assert viewer_rig.viewer.last.strip_points == 4 * 17 * 30  # Still shown between sends.
    assert viewer_rig.viewer.trail.segment_counts["pass"] == 2 * viz.TRAIL_FLUSH_TICKS - 1
