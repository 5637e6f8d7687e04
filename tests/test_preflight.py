"""Start-pose checks by ground truth: free space only, else a one-line reason."""

import logging

import numpy as np
import pytest
from box_rooms import write_box_room_obj

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.scenes.scene import default_start_pose, load_scene
from nerfcbf_drake.sim.preflight import (
    check_start_pose,
    enclosed_fraction,
    first_hits,
    sphere_directions,
    start_pose_problem,
)


@pytest.fixture(scope="module")
def room1():
    return load_scene()


# Room1's object boxes (models/room1/scene.json): the sofa spans x -3.2..-1.0,
# y -2.989..-2.089, z -1.408..-0.508; its base is a closed block. The north wall is y = 2.689.
@pytest.mark.parametrize(
    "pose, reason",
    [
        ([-2.1, -2.6, -1.2, 0.0], "inside an object or outside the room"),  # In the sofa's base.
        ([1.053, 0.514, -0.458, 0.0], "into a surface"),  # Mid-shelf: the body cuts a board.
        ([-2.0, 2.66, 0.0, 0.0], "into a surface"),  # 8 mm from the north wall: body in it.
        ([-2.0, 2.9, 0.0, 0.0], "outside scene"),  # Behind the north wall.
        ([-2.0, 0.0, -1.5, 0.0], "below the floor"),
        ([-2.0, 0.0, -1.38, 0.0], "into a surface"),  # Centre above the floor, body through it.
        ([np.nan, 0.0, 0.0, 0.0], "four finite numbers"),
        ([0.0, 0.0, 0.0, np.inf], "four finite numbers"),
    ],
)
def test_unusable_start_poses_are_named(room1, pose, reason):
    problem = start_pose_problem(room1, pose)
    assert problem is not None and reason in problem and "\n" not in problem
    with pytest.raises(UserError, match="--allow-unsafe-start"):
        check_start_pose(room1, pose)


@pytest.mark.parametrize(
    "pose",
    [
        None,  # The scene's default.
        [-2.1, -1.35, -1.2, 0.0],  # Under the coffee table, between its legs: free space.
        [-2.0, 0.0, -1.408 + 0.06, 1.0],  # 1 cm of air below the body.
        [-2.08, 2.6, -0.408, 0.0],  # 1.8 cm of air between the body and the north wall.
    ],
)
def test_free_start_poses_pass(room1, pose):
    pose = default_start_pose(room1) if pose is None else pose
    assert start_pose_problem(room1, pose) is None
    assert check_start_pose(room1, pose) is None


def test_allow_unsafe_start_warns_instead(room1, caplog):
    with caplog.at_level(logging.WARNING):
        problem = check_start_pose(room1, [-2.1, -2.6, -1.2, 0.0], allow_unsafe=True)
    assert "inside an object" in problem and "starting anyway" in caplog.text


def test_ray_hits_and_facing():
    # One triangle in the plane x = 1, CCW seen from the origin (its normal points at -x).
    vertices = np.array([[1.0, -1.0, -1.0], [1.0, 1.0, -1.0], [1.0, 0.0, 1.0]])
    vertices = (
        vertices[[0, 2, 1]]
        if np.cross(vertices[1] - vertices[0], vertices[2] - vertices[0])[0] > 0
        else vertices
    )
    triangles = np.array([[0, 1, 2]])
    directions = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.6, 0.8, 0.0]])
    distance, back = first_hits(vertices, triangles, np.zeros(3), directions)
    np.testing.assert_allclose(distance, [1.0, np.inf, np.inf])
    assert not back[0]
    distance, back = first_hits(vertices, triangles, np.array([2.0, 0.0, 0.0]), -directions)
    np.testing.assert_allclose(distance[0], 1.0)
    assert back[0]  # From x = 2 the triangle is seen from behind.
    d = sphere_directions()
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert abs(d.mean(axis=0)).max() < 0.05  # Even spread.


def test_scene_with_flipped_winding_falls_back_to_bounds_and_clearance(tmp_path):
    scene = load_scene(write_box_room_obj(tmp_path))
    inside_box = [1.1, -0.2, 0.4, 0.0]  # Centre of the default table-sized block.
    assert "inside an object" in start_pose_problem(scene, inside_box)
    scene.triangles = scene.triangles[:, ::-1].copy()  # Every triangle faces away.
    scene.extra.pop("winding_usable", None)
    assert enclosed_fraction(scene, default_start_pose(scene)[:3]) > 0.5
    assert start_pose_problem(scene, inside_box) is None  # Cannot tell: not refused.
    assert "below the floor" in start_pose_problem(scene, [0.0, 0.0, -0.1, 0.0])


def test_ray_cast_in_triangle_blocks_matches_one_block(room1):
    origin = np.asarray(default_start_pose(room1)[:3])
    whole = first_hits(
        room1.vertices, room1.triangles, origin, sphere_directions(), chunk=len(room1.triangles)
    )
    blocks = first_hits(room1.vertices, room1.triangles, origin, sphere_directions(), chunk=700)
    np.testing.assert_array_equal(whole[0], blocks[0])
    np.testing.assert_array_equal(whole[1], blocks[1])
    assert np.all(np.isfinite(whole[0]))  # A closed room: every ray from inside hits.
