"""The 3-D rig: pitched mounts, the `cube6` rig seeing every direction of the sphere (so a
robot that climbs and descends is watched where it moves), and `vertical_coverage_deg` over
pitched cameras agreeing with the yaw-only rigs' closed form."""

import dataclasses
import math

import numpy as np
import pytest

from nerfcbf_drake.robots.robot import make_robot
from nerfcbf_drake.sensing.camera import cbf_camera_config
from nerfcbf_drake.sensing.rig import (
    CameraRig,
    RigCamera,
    fibonacci_sphere,
    make_rig,
    seen_directions,
    unseen_directions,
    vertical_coverage_deg,
)


def test_pitched_mounts_point_the_optical_axis_up_and_down():
    up = RigCamera("up", pitch_deg=90.0).X_BC().rotation().matrix()
    np.testing.assert_allclose(up[:, 2], [0.0, 0.0, 1.0], atol=1e-15)
    tilted = RigCamera("t", yaw_deg=90.0, pitch_deg=30.0).X_BC().rotation().matrix()
    s = math.sqrt(3) / 2
    np.testing.assert_allclose(tilted[:, 2], [0.0, s, 0.5], atol=1e-15)
    # The image's "down" (+y in C) stays in the vertical plane of the optical axis.
    np.testing.assert_allclose(tilted[:, 1], [0.0, 0.5, -s], atol=1e-15)
    with pytest.raises(ValueError, match="pitch_deg must be in"):
        CameraRig("bad", [RigCamera("x", pitch_deg=95.0)]).validate()


def test_cube6_sees_every_direction_of_the_sphere():
    rig = make_rig("cube6")
    assert len(rig) == 6 and rig.metric == "range" and rig.camera.shape == (122, 122)
    # Each face's half-view: atan(61 / 60), a little over the cube's 45 degrees. A direction
    # d is seen by the face of its largest component |d_a| since |d_b| / |d_a| <= 1 < 61/60;
    # the worst directions are the cube's corners and edges, then a dense lattice.
    cam = rig.camera
    assert min(cam.cx, cam.width - cam.cx) / cam.fx > 1.0
    assert min(cam.cy, cam.height - cam.cy) / cam.fy > 1.0
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    edges = np.array([[1, 1, 0], [1, 0, 1], [0, 1, 1], [-1, 1, 0], [0, -1, -1], [1, 0, -1]])
    axes = np.vstack([np.eye(3), -np.eye(3)])
    special = np.vstack([corners, edges, axes]).astype(float)
    assert seen_directions(rig, special).all()
    assert len(unseen_directions(rig, fibonacci_sphere(100_000))) == 0
    np.testing.assert_allclose(vertical_coverage_deg(rig, np.arange(0.0, 360.0, 7.5)), 90.0)


def test_ring_rigs_miss_the_poles_the_quadrotor_can_climb_to():
    for name in ("ring4", "ring4-tall"):
        rig = make_rig(name)
        assert not seen_directions(rig, [[0, 0, 1.0], [0, 0, -1.0]]).any()
        assert len(unseen_directions(rig, fibonacci_sphere(2000))) > 200


def test_vertical_coverage_matches_the_closed_form_for_yaw_only_rigs():
    tall = make_rig("ring4-tall")
    np.testing.assert_allclose(
        vertical_coverage_deg(tall, [0.0, 45.0]),
        [
            math.degrees(math.atan(49.95 / 60)),
            math.degrees(math.atan(49.95 / 60 * math.cos(math.pi / 4))),
        ],
        rtol=1e-9,
    )
    # A camera pitched up 40 degrees no longer sees the horizon in front (its lower edge is at
    # 40 - 29.5 = 10.5 degrees up): the coverage there is 0; paired with one pitched down it
    # sees [-69.5, 69.5] on its axis, the gap at the horizon closed by overlapping halves.
    paper = cbf_camera_config()
    up = CameraRig("up", [RigCamera("u", paper, pitch_deg=40.0)])
    np.testing.assert_allclose(vertical_coverage_deg(up, 0.0), 0.0)
    pair = CameraRig(
        "pair",
        [
            RigCamera("u", dataclasses.replace(paper), pitch_deg=20.0),
            RigCamera("d", dataclasses.replace(paper), pitch_deg=-20.0),
        ],
    )
    half = math.degrees(math.atan(33.95 / 60))
    np.testing.assert_allclose(vertical_coverage_deg(pair, 0.0), 20.0 + half, rtol=1e-9)


def test_the_quadrotors_reach_at_d_c_is_inside_cube6():
    """Every point a surface at range d_c could touch the quadrotor's body from, at any
    attitude, lies in a direction the level rig sees (all directions): the rig's minimum range
    is then the true clearance of the camera centre, whatever the roll and pitch."""
    robot = make_robot("quadrotor")
    rig = make_rig("cube6")
    d = fibonacci_sphere(20_000) * robot.default_d_c
    assert seen_directions(rig, d).all()
