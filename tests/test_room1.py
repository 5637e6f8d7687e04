"""The Room1 stand-in: deterministic, Replica's extents, sound normals, the start view."""

import json

import cv2
import numpy as np
import pytest
from pydrake.geometry import MakeRenderEngineVtk, SceneGraph
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder

from diagrams import room1_generator as room1
from nerfcbf_drake.scenes.mesh_distance import MeshDistance
from nerfcbf_drake.scenes.scene import (
    DEFAULT_SCENE_PATH,
    add_scene_geometry,
    default_start_pose,
    load_scene,
    scene_render_engine_params,
)
from nerfcbf_drake.sensing.camera import (
    cbf_camera_config,
    display_camera_config,
    planar_poses_to_X_WC,
)
from nerfcbf_drake.sensing.drake_render import SceneRenderer

REPLICA_MIN = np.array([-5.403, -3.039, -1.408])  # meters.
REPLICA_MAX = np.array([1.244, 2.689, 1.345])  # meters.
CAMERA_Z = -1.408 + 1.0  # meters; 1 m above the floor.


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return room1.build_room1(tmp_path_factory.mktemp("room1_a"))


@pytest.fixture(scope="module")
def scene(built):
    return load_scene(built)


def _read_obj_faces(path):
    """(positions, normals, faces as (F, 3, 2) [position index, normal index])."""
    v, vn, faces = [], [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            v.append([float(t) for t in line.split()[1:]])
        elif line.startswith("vn "):
            vn.append([float(t) for t in line.split()[1:]])
        elif line.startswith("f "):
            faces.append(
                [[int(c.split("/")[0]) - 1, int(c.split("/")[2]) - 1] for c in line.split()[1:]]
            )
    return np.array(v), np.array(vn), np.array(faces)


@pytest.mark.slow
def test_build_is_deterministic(built, tmp_path):
    again = room1.build_room1(tmp_path)
    for name, path in room1.room1_files(built.parent).items():
        assert path.read_bytes() == (again.parent / name).read_bytes(), f"{name} differs"


def test_shipped_assets_are_up_to_date(built):
    for name, path in room1.room1_files(DEFAULT_SCENE_PATH.parent).items():
        assert path.is_file(), (
            f"shipped asset {path} missing: run python -m diagrams.build_room1_scene"
        )
        fresh = built.parent / name
        if name.endswith(".png"):  # Compare pixels: PNG bytes depend on the zlib build.
            np.testing.assert_array_equal(cv2.imread(str(path)), cv2.imread(str(fresh)))
        else:
            assert path.read_bytes() == fresh.read_bytes(), (
                f"{path} is stale: run python -m diagrams.build_room1_scene"
            )


def test_extents_match_replica_room1(scene):
    lo, hi = scene.bounds
    np.testing.assert_allclose(lo, REPLICA_MIN, atol=1e-3)
    np.testing.assert_allclose(hi, REPLICA_MAX, atol=1e-3)


def test_size_is_modest(scene, built):
    assert 5_000 <= len(scene.triangles) <= 50_000
    total = sum(p.stat().st_size for p in room1.room1_files(built.parent).values())
    assert total < 4e6, f"assets take {total / 1e6:.1f} MB"


def test_vertex_normals_agree_with_ccw_winding(built):
    v, vn, faces = _read_obj_faces(built)
    p = v[faces[:, :, 0]]
    geometric = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    shading = vn[faces[:, :, 1]].sum(axis=1)
    assert np.all(np.einsum("ij,ij->i", geometric, shading) > 0)
    assert np.allclose(np.linalg.norm(vn, axis=1), 1.0, atol=1e-3)


def test_room_shell_faces_inward(built):
    """Faces on the bounding box are floor, ceiling and walls (furniture keeps a gap), and
    all of them face into the room."""
    v, vn, faces = _read_obj_faces(built)
    corners = v[faces[:, :, 0]]
    normal = vn[faces[:, 0, 1]]
    for axis in range(3):
        for bound, inward in ((REPLICA_MIN[axis], 1.0), (REPLICA_MAX[axis], -1.0)):
            on_plane = np.all(np.abs(corners[:, :, axis] - bound) < 1e-6, axis=1)
            assert on_plane.sum() == 2, (axis, bound, on_plane.sum())
            assert np.all(normal[on_plane, axis] * inward > 0.999)


def test_objects_stay_inside_and_out_of_the_start_view(scene):
    start = scene.start_pose
    for name, box in scene.extra["objects"].items():
        lo, hi = np.array(box["min"]), np.array(box["max"])
        assert np.all(lo >= REPLICA_MIN - 1e-6) and np.all(hi <= REPLICA_MAX + 1e-6), name
        if name.startswith(("wall", "floor", "ceiling", "baseboards", "socket")) or name in (
            "picture_0",
            "picture_1",
        ):
            continue  # The north wall and what hangs flat on it may be seen.
        # Plan-view test against the 90 degree cone toward +y (with a 15 cm margin).
        corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        ahead = corners[:, 1] - start[1]
        lateral = np.abs(corners[:, 0] - start[0])
        in_cone = (ahead > -0.15) & (lateral < ahead + 0.15)
        spans = (lo[0] < start[0] < hi[0]) and hi[1] > start[1]
        assert not in_cone.any() and not spans, f"{name} intrudes on the start view"


def test_start_pose_is_stored_and_default(scene):
    expected = [-2.0795, 0.189, CAMERA_Z, np.pi / 2]
    np.testing.assert_allclose(scene.start_pose, expected, atol=1e-6)
    np.testing.assert_allclose(default_start_pose(scene), expected, atol=1e-6)
    doc = json.loads((scene.path.parent / "scene.json").read_text())
    assert doc["mesh"] == "room1.obj"


def test_start_view_sees_only_the_wall_and_floor(scene):
    """CBF-camera depth equals that of an empty room (wall at 2.5 m, floor below) within 3 cm."""
    config = cbf_camera_config()
    depth = SceneRenderer(scene, config).render_depth(planar_poses_to_X_WC([scene.start_pose]))[0]
    slope = config.pixel_rays()[:, :, 1]  # Downward ray slope per unit depth.
    # A ray meets the floor (1 m below) at depth 1/slope, the wall at 2.5 m.
    expected = np.where(slope > 0, np.minimum(2.5, 1.0 / np.maximum(slope, 1e-9)), 2.5)
    assert np.all(np.abs(depth - expected) < 0.03), np.abs(depth - expected).max()
    wall = expected == 2.5
    assert wall.mean() > 0.8  # Only the bottom rows see the floor.
    assert 2.47 < depth[wall].min() and depth[wall].max() < 2.501
    # The wall is perpendicular: away from pictures and the socket, depth is exactly 2.5 m.
    assert np.median(depth[wall]) == pytest.approx(2.5, abs=1e-3)


def test_straight_corridor_to_the_wall_is_clear(scene):
    """Driving straight from the start pose, only the wall (and its picture) comes close."""
    md = MeshDistance(scene.vertices, scene.triangles)
    steps = np.linspace(0.0, 2.4, 25)
    points = np.tile(scene.start_pose[:3], (len(steps), 1))
    points[:, 1] += steps
    clearance = md.distance(points)
    expected = np.minimum(1.0, 2.5 - steps)  # Floor 1 m below, wall ahead.
    assert np.all(clearance > expected - 0.025)  # A picture is at most 2.5 cm proud.
    assert np.all(clearance <= expected + 1e-9)


def test_thin_lamp_pole_shows_in_display_depth(scene):
    lamp = scene.extra["scene_json"]["lamp_pole"]
    camera = np.array([-1.0, -1.2])
    offset = np.array([lamp["x"], lamp["y"]]) - camera
    distance = np.linalg.norm(offset)
    pose = [camera[0], camera[1], CAMERA_Z + 0.3, np.arctan2(offset[1], offset[0])]
    config = display_camera_config()
    depth = SceneRenderer(scene, config).render_depth(planar_poses_to_X_WC([pose]))[0]
    centre = int(config.cx)
    row = depth[config.height // 2, centre - 12 : centre + 13]  # The pole is straight ahead.
    hits = np.flatnonzero(np.abs(row - (distance - lamp["radius"])) < 0.02)
    # A 2.5 cm pole at 2.3 m spans about 2.6 pixels at fx = 240; behind it is the far wall.
    assert 1 <= len(hits) <= 4, row
    assert np.all(np.delete(row, hits) > distance + 0.2), row


def _render_colour_lit(scene, poses, config):
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(scene_render_engine_params()))
    add_scene_geometry(scene_graph, scene, roles=("perception",))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    camera = config.color_camera()
    return np.array(
        [
            np.asarray(
                query.RenderColorImage(camera, scene_graph.world_frame_id(), RigidTransform(X)).data
            )[:, :, :3]
            for X in planar_poses_to_X_WC(poses)
        ]
    )


VIEWS = np.array(
    [
        [-2.0795, 0.189, CAMERA_Z, np.pi / 2],  # The start view.
        [-2.0, -0.2, CAMERA_Z, -np.pi / 2],  # The sofa.
        [-2.0, 0.5, CAMERA_Z, np.pi],  # The window wall.
        [-3.0, 0.0, CAMERA_Z, 0.0],  # The shelves.
        [-1.5, 1.0, CAMERA_Z, -2.3],
        [-3.5, 1.5, CAMERA_Z, -0.8],
    ]
)


def test_colour_views_are_lit_and_textured(scene):
    """With the recommended lights no visible face is black, and images carry texture."""
    images = _render_colour_lit(scene, VIEWS, cbf_camera_config())
    for k, image in enumerate(images):
        gray = image.mean(axis=2)
        assert gray.mean() > 60, f"view {k} too dark: {gray.mean():.0f}"
        assert (image.max(axis=2) < 15).mean() < 0.01, f"view {k} has black faces"
        gradient = np.abs(np.diff(gray, axis=1)).mean() + np.abs(np.diff(gray, axis=0)).mean()
        assert gradient > 3.0, f"view {k} looks untextured ({gradient:.1f})"


def test_faces_seen_head_on_are_bright_with_the_default_light(scene):
    """Drake's default headlight: walls faced head-on render bright, so winding is right."""
    config = cbf_camera_config()
    images = SceneRenderer(scene, config).render_color(planar_poses_to_X_WC(VIEWS[:4]))
    for image in images:
        centre = image[10:40, 30:90].mean()
        assert centre > 80
