"""Scene loading: every supported format loads, renders where it should, and errors are clear."""

import base64
import json
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from nerfcbf_drake.cache import CACHE_ENV
from nerfcbf_drake.scenes.scene import (
    DEFAULT_SCENE_PATH,
    SceneError,
    add_scene_geometry,
    default_start_pose,
    load_scene,
)
from nerfcbf_drake.sensing.camera import display_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer

ORIGIN_FACING_X = planar_poses_to_X_WC([[0.0, 0.0, 0.0, 0.0]])  # Camera looks along +x.
RED, BLUE = (230, 30, 30), (20, 40, 220)

# A wall patch at x = 2 facing the camera: a red quad on the left (+y), a blue one on the
# right, as (4 corners, colour) with CCW winding seen from the camera.
QUADS = [
    (np.array([[2, 1, -0.5], [2, 0, -0.5], [2, 0, 0.5], [2, 1, 0.5]], float), RED),
    (np.array([[2, 0, -0.5], [2, -1, -0.5], [2, -1, 0.5], [2, 0, 0.5]], float), BLUE),
]


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv(CACHE_ENV, str(cache))
    return cache


def _render(scene, poses=ORIGIN_FACING_X):
    """Depth and colour images of the first pose, or of all when several are given."""
    renderer = SceneRenderer(scene, display_camera_config())
    depth, colour = renderer.render_depth(poses), renderer.render_color(poses)
    return (depth[0], colour[0]) if len(poses) == 1 else (depth, colour)


def _assert_patch_rendered(scene, colours=True):
    depth, colour = _render(scene)
    h, w = depth.shape
    assert depth[h // 2, w // 2] == pytest.approx(2.0, abs=1e-3)
    if colours:
        left, right = colour[h // 2, w // 2 - 40], colour[h // 2, w // 2 + 40]
        np.testing.assert_allclose(left, RED, atol=25)
        np.testing.assert_allclose(right, BLUE, atol=25)


def _ply_rows():
    vertices, faces = [], []
    for corners, rgb in QUADS:
        faces.append(list(range(len(vertices), len(vertices) + 4)))
        vertices += [(*c, -1.0, 0.0, 0.0, *rgb) for c in corners]
    return vertices, faces


PLY_VERTEX_HEADER = (
    "property float x\nproperty float y\nproperty float z\n"
    "property float nx\nproperty float ny\nproperty float nz\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\n"
)


def _write_ply_ascii(path):
    vertices, faces = _ply_rows()
    text = (
        f"ply\nformat ascii 1.0\ncomment test\nelement vertex {len(vertices)}\n"
        f"{PLY_VERTEX_HEADER}element face {len(faces)}\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    text += "".join(" ".join(f"{x:g}" for x in v) + "\n" for v in vertices)
    text += "".join(f"{len(f)} " + " ".join(map(str, f)) + "\n" for f in faces)
    path.write_text(text)
    return path


def _write_ply_binary(path, order="<", mixed=False):
    """Replica's layout: float xyz, normals, uchar colours; quads (or a quad + 2 triangles)."""
    vertices, faces = _ply_rows()
    if mixed:  # The blue quad as two triangles, to exercise variable-length face lists.
        faces = [faces[0], faces[1][:3], [faces[1][0], faces[1][2], faces[1][3]]]
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    header = (
        f"ply\nformat {fmt} 1.0\nelement vertex {len(vertices)}\n{PLY_VERTEX_HEADER}"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = b"".join(struct.pack(order + "6f3B", *v) for v in vertices)
    body += b"".join(
        struct.pack(order + "B", len(f)) + struct.pack(order + f"{len(f)}i", *f) for f in faces
    )
    path.write_bytes(header.encode() + body)
    return path


def _gltf_doc(binary):
    """A y-up glTF of the two quads (one primitive each, with normals); the node translation
    moves them +0.5 m along glTF x, so the mesh data sits at x = 1.5."""
    positions, indices = [], []
    for corners, _ in QUADS:
        base = len(positions)
        # Drake (x, y, z) = glTF (x, -z, y), so glTF = (x, z, -y).
        positions += [(c[0] - 0.5, c[2], -c[1]) for c in corners]
        indices += [base, base + 1, base + 2, base, base + 2, base + 3]
    pos = np.array(positions, np.float32)
    nrm = np.tile(np.array([-1, 0, 0], np.float32), (len(pos), 1))
    idx = np.array(indices, np.uint16)
    blob = pos.tobytes() + nrm.tobytes() + idx.tobytes()
    blob += b"\0" * (-len(blob) % 4)
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"translation": [0.5, 0.0, 0.0], "children": [1]}, {"mesh": 0}],
        "meshes": [
            {"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1}, "indices": 2, "mode": 4}]}
        ],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": len(pos),
                "type": "VEC3",
                "min": pos.min(0).tolist(),
                "max": pos.max(0).tolist(),
            },
            {"bufferView": 1, "componentType": 5126, "count": len(pos), "type": "VEC3"},
            {"bufferView": 2, "componentType": 5123, "count": len(idx), "type": "SCALAR"},
        ],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": pos.nbytes},
            {"buffer": 0, "byteOffset": pos.nbytes, "byteLength": nrm.nbytes},
            {"buffer": 0, "byteOffset": 2 * pos.nbytes, "byteLength": idx.nbytes},
        ],
        "buffers": [{"byteLength": len(blob)}],
    }
    if not binary:
        doc["buffers"][0]["uri"] = (
            "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
        )
    return doc, blob


def _write_glb(path):
    doc, blob = _gltf_doc(binary=True)
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    chunks += struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks)
    return path


def _write_textured_obj(directory, normals, texture_file="patch.png", encoding=".png"):
    """The patch as a textured OBJ (left half of the texture red, right half blue), its
    texture `texture_file` encoded as `encoding` (whatever its name says)."""
    texture = np.zeros((8, 16, 3), np.uint8)
    texture[:, :8], texture[:, 8:] = RED[::-1], BLUE[::-1]  # cv2 writes BGR.
    ok, data = cv2.imencode(
        encoding, texture, [cv2.IMWRITE_JPEG_QUALITY, 100] if encoding == ".jpg" else []
    )
    assert ok
    (directory / texture_file).write_bytes(data.tobytes())
    (directory / "patch.mtl").write_text(f"newmtl m\nKd 1 1 1\nmap_Kd {texture_file}\n")
    lines = ["mtllib patch.mtl", "usemtl m"]
    lines += ["v 2 1 -0.5", "v 2 -1 -0.5", "v 2 -1 0.5", "v 2 1 0.5"]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    if normals:
        lines += ["vn -1 0 0", "f 1/1/1 2/2/1 3/3/1", "f 1/1/1 3/3/1 4/4/1"]
    else:
        lines += ["f 1/1 2/2 3/3", "f 1/1 3/3 4/4"]
    path = directory / ("patch.obj" if normals else "patch_no_normals.obj")
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------------
# The shipped scene.


def test_default_scene_is_room1():
    scene = load_scene()
    assert scene.name == "room1" and scene.path == DEFAULT_SCENE_PATH
    assert scene.render_path == DEFAULT_SCENE_PATH
    assert scene.start_pose.shape == (4,)
    assert scene.vertices.dtype == np.float64 and scene.triangles.dtype == np.int64
    assert "standing_lamp" in scene.extra["objects"]
    assert load_scene(DEFAULT_SCENE_PATH.parent).path == DEFAULT_SCENE_PATH  # A directory.


def test_missing_default_scene_is_an_error_not_a_build(tmp_path, monkeypatch):
    """The library never builds Room1 (that is tooling, in diagrams/): it says how to."""
    import nerfcbf_drake.scenes.scene as scene_module

    target = tmp_path / "models" / "room1" / "room1.obj"
    monkeypatch.setattr(scene_module, "DEFAULT_SCENE_PATH", target)
    with pytest.raises(SceneError, match="shipped Room1 scene .*missing.*build_room1_scene"):
        load_scene()
    assert not target.parent.exists()


def test_default_start_pose_without_scene_json(tmp_path):
    for name in ("room1.obj", "room1.mtl", "room1_atlas.png"):
        shutil.copy(DEFAULT_SCENE_PATH.parent / name, tmp_path / name)
    scene = load_scene(tmp_path / "room1.obj")
    assert scene.start_pose is None
    x, y, z, yaw = default_start_pose(scene)
    lo, hi = scene.bounds
    assert z == pytest.approx(lo[2] + 1.0)
    assert np.isclose(np.cos(yaw) ** 2, 0, atol=1e-9) or np.isclose(np.sin(yaw) ** 2, 0, atol=1e-9)
    direction = np.round([np.cos(yaw), np.sin(yaw)]).astype(int)
    axis = int(np.argmax(np.abs(direction)))
    wall = hi[axis] if direction[axis] > 0 else lo[axis]
    assert abs(wall - (x, y)[axis]) == pytest.approx(2.5, abs=1e-6)
    depth = SceneRenderer(scene, display_camera_config()).render_depth(
        planar_poses_to_X_WC([[x, y, z, yaw]])
    )[0]
    assert depth[100, 240] == pytest.approx(2.5, abs=0.03)  # The wall straight ahead.


# ---------------------------------------------------------------------------------------------
# Formats.


def test_obj_with_texture(tmp_path):
    scene = load_scene(_write_textured_obj(tmp_path, normals=True))
    assert scene.render_path == scene.path and scene.triangles.shape == (2, 3)
    _assert_patch_rendered(scene)


def test_obj_without_normals_gets_a_cached_copy(tmp_path, private_cache):
    scene = load_scene(_write_textured_obj(tmp_path, normals=False))
    assert scene.render_path.parent == private_cache
    assert scene.extra["render_copy"] is True
    _assert_patch_rendered(scene)  # Texture still found through the rewritten material.


@pytest.mark.parametrize("texture_file", ["patch.jpg", "patch.png"])
def test_an_obj_with_a_jpeg_texture_renders_it_from_a_png_copy(
    tmp_path, private_cache, texture_file, capfd
):
    """Drake's VTK engine reads textures as PNG: a JPEG one (pybullet's stadium grass) logged
    VTK errors on every render and showed no texture. The render copy converts it, whatever
    the file's name says (a JPEG named .png too)."""
    from nerfcbf_drake.scenes.io import obj_textures_need_png

    obj = _write_textured_obj(tmp_path, normals=True, texture_file=texture_file, encoding=".jpg")
    assert obj_textures_need_png(obj)
    scene = load_scene(obj)
    assert scene.render_path.parent == private_cache and scene.extra["render_copy"]
    mtl = next(private_cache.glob("patch-*.mtl")).read_text()
    png = Path(mtl.split("map_Kd ")[1].split()[0])
    assert png.suffix == ".png" and png.parent == private_cache
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    _assert_patch_rendered(scene)
    assert "not a PNG" not in capfd.readouterr().err
    # A PNG texture needs no copy.
    assert not obj_textures_need_png(_write_textured_obj(tmp_path, normals=True))


def test_a_flat_scene_starts_above_its_floor(tmp_path):
    """A ground plane (pybullet's stadium.sdf is one) has nothing above its floor: the default
    start is START_HEIGHT above it (it was in it), and a start up to 2 m above counts as
    inside the scene."""
    from nerfcbf_drake.sim.preflight import start_pose_problem

    path = tmp_path / "ground.obj"
    path.write_text(
        "v -10 -10 0\nv 10 -10 0\nv 10 10 0\nv -10 10 0\nvn 0 0 1\n"
        "f 1//1 2//1 3//1\nf 1//1 3//1 4//1\n"
    )
    scene = load_scene(path)
    pose = default_start_pose(scene)
    assert pose[2] == pytest.approx(1.0)
    assert start_pose_problem(scene, pose) is None
    assert start_pose_problem(scene, [*pose[:2], 1.9, 0.0]) is None
    assert "outside scene" in start_pose_problem(scene, [*pose[:2], 2.1, 0.0])
    assert "below the floor" in start_pose_problem(scene, [*pose[:2], -0.1, 0.0])


@pytest.mark.parametrize("kind", ["ascii", "binary_le", "binary_be_mixed"])
def test_ply_with_vertex_colours(tmp_path, private_cache, kind):
    path = tmp_path / f"patch_{kind}.ply"
    if kind == "ascii":
        _write_ply_ascii(path)
    elif kind == "binary_le":
        _write_ply_binary(path)
    else:
        _write_ply_binary(path, order=">", mixed=True)
    scene = load_scene(path)
    assert scene.extra["format"] == "ply" and scene.extra["colors"]
    assert scene.triangles.shape == (4, 3) and scene.vertices.shape == (8, 3)
    np.testing.assert_allclose(scene.bounds[0], [2, -1, -0.5])
    np.testing.assert_allclose(scene.bounds[1], [2, 1, 0.5])
    assert scene.render_path.suffix == ".gltf" and scene.render_path.parent == private_cache
    _assert_patch_rendered(scene)  # The vertex colours show up in Drake's colour render.
    mtime = scene.render_path.stat().st_mtime_ns
    assert load_scene(path).render_path.stat().st_mtime_ns == mtime  # Conversion reused.


def test_ply_without_colours_renders_grey(tmp_path):
    vertices, faces = _ply_rows()
    text = (
        f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\nproperty double x\n"
        "property double y\nproperty double z\nelement face 2\n"
        "property list uchar uint vertex_index\nend_header\n"
    )
    text += "".join(f"{v[0]} {v[1]} {v[2]}\n" for v in vertices)
    text += "".join(f"4 {' '.join(map(str, f))}\n" for f in faces)
    (tmp_path / "grey.ply").write_text(text)
    scene = load_scene(tmp_path / "grey.ply")
    assert not scene.extra["colors"]
    depth, colour = _render(scene)
    assert depth[136, 240] == pytest.approx(2.0, abs=1e-3)
    assert np.ptp(colour[136, 200].astype(int)) < 10 and colour[136, 200].mean() > 60


@pytest.mark.parametrize("suffix", [".gltf", ".glb"])
def test_gltf_and_glb(tmp_path, private_cache, suffix):
    path = tmp_path / f"patch{suffix}"
    if suffix == ".gltf":
        path.write_text(json.dumps(_gltf_doc(binary=False)[0]))
    else:
        _write_glb(path)
    scene = load_scene(path)
    # The y-up file and its node transform come out in Drake's z-up frame.
    expected = np.vstack([corners for corners, _ in QUADS])
    np.testing.assert_allclose(scene.vertices, expected, atol=1e-6)
    assert scene.triangles.shape == (4, 3)
    if suffix == ".glb":
        assert scene.render_path.suffix == ".gltf" and scene.render_path.parent == private_cache
    else:
        assert scene.render_path == path
    _assert_patch_rendered(scene, colours=False)


def test_sdf_with_primitives_and_meshes(tmp_path):
    _write_textured_obj(tmp_path, normals=True)
    _write_ply_binary(tmp_path / "patch.ply")
    (tmp_path / "room.sdf").write_text("""<?xml version="1.0"?>
<sdf version="1.9">
  <model name="room">
    <static>true</static>
    <link name="patch">
      <visual name="scan"><geometry><mesh><uri>patch.ply</uri></mesh></geometry></visual>
    </link>
    <link name="wall">
      <pose>3 5 0 0 0 0</pose>
      <visual name="box">
        <geometry><box><size>0.2 4 3</size></box></geometry>
        <material><diffuse>0.9 0.1 0.1 1</diffuse></material>
      </visual>
      <collision name="box"><geometry><box><size>0.2 4 3</size></box></geometry></collision>
    </link>
    <link name="decor">
      <pose>0 -6 0 0 0 0</pose>
      <visual name="textured"><geometry><mesh><uri>patch.obj</uri><scale>2 2 2</scale></mesh>
      </geometry></visual>
      <visual name="post"><pose>1 0 0 0 0 0</pose>
        <geometry><cylinder><radius>0.1</radius><length>1</length></cylinder></geometry>
      </visual>
    </link>
  </model>
</sdf>
""")
    scene = load_scene(tmp_path / "room.sdf")
    assert scene.extra["format"] == "sdf"
    assert len(scene.geometries) == 4  # Visuals only, not the collision.
    lo, hi = scene.bounds
    np.testing.assert_allclose(lo, [0.9, -8.0, -1.5], atol=1e-9)  # Cylinder, scaled OBJ.
    np.testing.assert_allclose(hi, [4.0, 7.0, 1.5], atol=1e-9)  # Scaled OBJ (x), box.
    _assert_patch_rendered(scene)  # The PLY mesh, converted for the renderer.
    depth, colour = _render(scene, planar_poses_to_X_WC([[0.0, 5.0, 0.0, 0.0]]))
    assert depth[136, 240] == pytest.approx(2.9, abs=1e-3)  # The box's near face.
    r, g, b = colour[136, 240].astype(int)
    # Its SDF material. (With a glTF in the scene VTK shades everything physically based,
    # which desaturates Phong colours: (0.9, 0.1, 0.1) renders about (151, 77, 77).)
    assert r > g + 50 and r > b + 50


def test_add_scene_geometry_roles(tmp_path):
    from pydrake.geometry import Role, SceneGraph

    scene = load_scene(_write_textured_obj(tmp_path, normals=True))
    scene_graph = SceneGraph()
    add_scene_geometry(scene_graph, scene, roles=("illustration",))
    inspector = scene_graph.model_inspector()
    assert inspector.NumAnchoredGeometries() == 1
    assert inspector.NumGeometriesWithRole(Role.kIllustration) == 1
    assert inspector.NumGeometriesWithRole(Role.kPerception) == 0
    with pytest.raises(ValueError, match="unknown geometry roles"):
        add_scene_geometry(SceneGraph(), scene, roles=("proximity",))


# ---------------------------------------------------------------------------------------------
# Errors.


def test_missing_file():
    with pytest.raises(SceneError, match="scene file not found: .*nope.obj"):
        load_scene("/nonexistent/nope.obj")


def test_directory_without_scene_json(tmp_path):
    with pytest.raises(SceneError, match="scene.json"):
        load_scene(tmp_path)


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("room.fbx", b"Kaydara\n", r"unsupported scene format '\.fbx'"),
        ("bad.stl", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0\n", "holds no triangles"),
        ("empty.obj", b"", "is empty"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\n", "has no faces"),
        ("bad.obj", b"v 0 0 zero\n", "corrupt"),
        ("range.obj", b"v 0 0 0\nvn 0 0 1\nf 1 2 3\n", "corrupt.*out of bounds"),
        ("bad.ply", b"hello\n", "Not a ply file"),
        (
            "cloud.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n0 0 0\n",
            "no faces",
        ),
        (
            "short.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n\0\0\0\0",
            "truncated",
        ),
        ("odd.ply", b"ply\nformat binary_middle_endian 1.0\nend_header\n", "holds no triangles"),
        ("bad.gltf", b"{not json", "corrupt"),
        ("bad.glb", b"GLTF0000000000000000", "incorrect header"),
        ("bad.sdf", b"<sdf version='1.9'><model name='m'><link name='l'>", "could not be parsed"),
    ],
)
def test_clear_errors(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(SceneError, match=message) as info:
        load_scene(path)
    assert isinstance(info.value, ValueError)
    assert name in str(info.value)


# ---------------------------------------------------------------------------------------------
# Normals: Drake refuses OBJ faces without one; every path that renders an OBJ adds them.


def _obj_faces(path):
    """Face corners of an OBJ file as lists of 'v/t/n' strings."""
    return [line.split()[1:] for line in path.read_text().splitlines() if line.startswith("f ")]


def test_obj_with_partial_normals(tmp_path, private_cache):
    """One face with an authored normal, one without (negative indices): the copy keeps the
    authored normal, gives the other face its own, and renders."""
    path = tmp_path / "partial.obj"
    path.write_text(
        "v 2 1 -0.5\nv 2 -1 -0.5\nv 2 -1 0.5\nv 2 1 0.5\nvn -1 0 0\nf 1//1 2//1 3//1\nf -4 -2 -1\n"
    )
    scene = load_scene(path)
    assert scene.extra["render_copy"] and scene.render_path.parent == private_cache
    copy = scene.render_path
    normals = [
        list(map(float, line.split()[1:]))
        for line in copy.read_text().splitlines()
        if line.startswith("vn ")
    ]
    faces = _obj_faces(copy)
    assert all(len(c.split("/")) == 3 and c.split("/")[2] for f in faces for c in f)
    authored, computed = ({int(c.split("/")[2]) for c in f} for f in faces)
    assert len(authored) == len(computed) == 1
    np.testing.assert_allclose(normals[authored.pop() - 1], [-1, 0, 0])  # Renumbered, kept.
    np.testing.assert_allclose(normals[computed.pop() - 1], [-1, 0, 0], atol=1e-6)  # CCW.
    depth, _ = _render(scene)
    assert depth[136, 240] == pytest.approx(2.0, abs=1e-3)
    assert depth[136, 200] == pytest.approx(2.0, abs=1e-3) and depth[136, 280] == pytest.approx(
        2.0, abs=1e-3
    )  # Both triangles drawn.


def _write_urdf(path, mesh, rpy="0 0 0"):
    path.write_text(f"""<?xml version="1.0"?>
<robot name="room"><link name="base"><visual><origin rpy="{rpy}" xyz="0 0 0"/>
<geometry><mesh filename="{mesh}"/></geometry></visual></link></robot>
""")
    return path


def test_urdf_visual_obj_without_normals(tmp_path, private_cache):
    """The URDF's OBJ gets the same cached copy with normals as a bare OBJ (it used to fail
    in SceneGraph with `OBJ has no normals`)."""
    obj = _write_textured_obj(tmp_path, normals=False)
    scene = load_scene(_write_urdf(tmp_path / "room.urdf", obj.name))
    (geometry,) = scene.geometries
    assert Path(geometry.shape.source().path()).parent == private_cache
    _assert_patch_rendered(scene)


def test_a_urdf_colour_on_an_obj_with_materials_is_dropped(tmp_path, private_cache):
    """A URDF material colour on an OBJ that has its own materials is dropped from the
    geometry's properties (Drake ignores it and warns per engine: hundreds of lines in a
    monastery campaign); the OBJ's texture is what renders, as before. Without the MTL the
    colour stays."""
    obj = _write_textured_obj(tmp_path, normals=True)
    urdf = tmp_path / "coloured.urdf"
    urdf.write_text(f"""<?xml version="1.0"?>
<robot name="room"><link name="base"><visual><origin rpy="0 0 0" xyz="0 0 0"/>
<geometry><mesh filename="{obj.name}"/></geometry>
<material name="white"><color rgba="1 1 1 1"/></material></visual></link></robot>
""")
    (geometry,) = load_scene(urdf).geometries
    for props in (geometry.perception, geometry.illustration):
        assert props is not None and not props.HasProperty("phong", "diffuse")
    _assert_patch_rendered(load_scene(urdf))
    (tmp_path / "patch.mtl").unlink()
    plain = tmp_path / "plain"
    plain.mkdir()
    shutil.copy(obj, plain / obj.name)
    shutil.copy(urdf, plain / urdf.name)
    (geometry,) = load_scene(plain / urdf.name).geometries
    assert geometry.perception.HasProperty("phong", "diffuse")


def test_stl_alone_and_in_a_urdf(tmp_path, private_cache):
    """STL (common in URDFs; Drake does not render it) is shown through a grey glTF copy."""
    import trimesh

    patch = trimesh.Trimesh(
        np.vstack([corners for corners, _ in QUADS]),
        [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]],
        process=False,
    )
    (tmp_path / "patch.stl").write_bytes(trimesh.exchange.stl.export_stl(patch))
    for path in (tmp_path / "patch.stl", _write_urdf(tmp_path / "stl.urdf", "patch.stl")):
        scene = load_scene(path)
        (geometry,) = scene.geometries
        render = Path(geometry.shape.source().path())
        assert render.suffix == ".gltf" and render.parent == private_cache
        np.testing.assert_allclose(scene.bounds[0], [2, -1, -0.5], atol=1e-6)
        np.testing.assert_allclose(scene.bounds[1], [2, 1, 0.5], atol=1e-6)
        depth, colour = _render(scene)
        assert depth[136, 240] == pytest.approx(2.0, abs=1e-3)
        assert np.ptp(colour[136, 200].astype(int)) < 10 and colour[136, 200].mean() > 60


def test_scene_up_y_matches_a_urdf_rotation(tmp_path):
    """A y-up OBJ with up="y" lands where a URDF's +90 degree roll about x puts it."""
    obj = tmp_path / "yup.obj"  # A 2 x 1 x 3 box corner-soup, y-up: 3 m tall along +y.
    obj.write_text("v 0 0 0\nv 2 0 0\nv 2 3 1\nv 0 3 1\nvn 0 0 1\nf 1//1 2//1 3//1 4//1\n")
    as_urdf = load_scene(_write_urdf(tmp_path / "yup.urdf", obj.name, rpy="1.5707963267948966 0 0"))
    upright = load_scene(obj, up="y")
    np.testing.assert_allclose(upright.vertices, as_urdf.vertices, atol=1e-12)
    np.testing.assert_allclose(upright.bounds[0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(upright.bounds[1], [2, 0, 3], atol=1e-12)  # 3 m tall in z.
    assert upright.up == "y"
    X = upright.geometries[0].X_WG
    np.testing.assert_allclose(X.rotation().matrix() @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def _pybullet_data():
    pybullet_data = pytest.importorskip("pybullet_data")
    return Path(pybullet_data.getDataPath())


@pytest.mark.slow
def test_pybullet_monastery_urdf_and_bare_obj_agree():
    """pybullet's samurai.urdf (a y-up OBJ without normals under a URDF roll) loads and
    renders; the bare OBJ with up="y" lands upright on it; with up="z" it lies on its side."""
    data = _pybullet_data()
    urdf = load_scene(data / "samurai.urdf")
    upright = load_scene(data / "samurai_monastry.obj", up="y")
    lying = load_scene(data / "samurai_monastry.obj")
    assert len(urdf.triangles) == len(upright.triangles) > 100_000
    # The URDF's roll is 1.5707963 (not exactly pi/2): a few micrometres over 60 m.
    np.testing.assert_allclose(np.array(upright.bounds), np.array(urdf.bounds), atol=1e-5)
    height = np.ptp(upright.vertices[:, 2])
    assert 29 < height < 32 and np.ptp(lying.vertices[:, 2]) > 100
    pose = planar_poses_to_X_WC([[-15.5, 0.0, 1.3, 0.0]])  # Facing the main hall.
    depth_urdf, _ = _render(urdf, pose)
    depth_obj, _ = _render(upright, pose)
    hit = np.isfinite(depth_urdf)
    assert hit.mean() > 0.3
    np.testing.assert_array_equal(hit, np.isfinite(depth_obj))
    # Equal but for edge pixels (the URDF's roll is 0.03 microradians short of pi/2).
    assert (np.abs(depth_obj[hit] - depth_urdf[hit]) < 1e-3).mean() > 0.999
    depth_lying, _ = _render(lying, pose)  # On its side the view differs almost everywhere.
    assert (np.abs(np.nan_to_num(depth_lying - depth_urdf, posinf=9.0)) > 0.1).mean() > 0.5


def test_pybullet_kiva_shelf_sdf_loads_its_visual():
    """pybullet's kiva_shelf/model.sdf has a Gazebo-era `concave` attribute and two collision
    elements of one name: Drake rejects the file. Its one visual (an STL pod, rolled +90
    degrees, the model 1 m along y) loads from the lenient copy, where it is in the file."""
    scene = load_scene(_pybullet_data() / "kiva_shelf" / "model.sdf")
    (geometry,) = scene.geometries
    assert Path(geometry.shape.source().path()).suffix != ""  # The pod's mesh (or its copy).
    lo, hi = scene.bounds
    np.testing.assert_allclose(lo, [-0.44, 0.558, 0.0], atol=5e-3)
    np.testing.assert_allclose(hi, [0.44, 1.442, 2.367], atol=5e-3)


def _write_quirky_urdf(
    folder,
    limit='lower="1" upper="-1"',
    xyz="0.5, 0, 0",
    mesh="package://parts/patch.obj",
    joint="prismatic",
):
    """A URDF with what pybullet accepts and Drake does not, one quirk per argument: its mesh
    in a folder `parts` beside the file's folder."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "quirky.urdf"
    path.write_text(f"""<!-- written by a tool -->
<?xml version="1.0"?>
<robot name="quirky">
  <link name="base"/>
  <link name="slider">
    <visual><origin rpy="0 0 0" xyz="{xyz}"/>
      <geometry><mesh filename="{mesh}" scale="1 1 1 1"/></geometry>
      <material name="undefined_here"/>
    </visual>
  </link>
  <joint name="slide" type="{joint}">
    <parent link="base"/><child link="slider"/><axis xyz="1 0 0"/>
    <limit effort="0" lower="{limit.split('"')[1]}" upper="{limit.split('"')[3]}" velocity="1"/>
  </joint>
</robot>
""")
    return path


def test_a_urdf_drake_rejects_or_would_abort_on_loads_at_its_zero_configuration(tmp_path):
    """Joint limits lower > upper (pybullet's "no limit") end Drake's process with a failed
    DRAKE_DEMAND: this test would not return if the file reached Drake's parser. With that,
    an XML declaration after a comment, "0.5, 0, 0", a four-number scale, an undefined bare
    material, a spherical joint and a package:// mesh found beside the file's folder, the
    scene loads its visual at the zero configuration, 0.5 m along x."""
    parts = tmp_path / "parts"
    parts.mkdir()
    plain = load_scene(_write_textured_obj(parts, normals=True))
    for kwargs in ({}, {"joint": "spherical", "limit": 'lower="-1" upper="1"'}):
        scene = load_scene(_write_quirky_urdf(tmp_path / "robot", **kwargs))
        (geometry,) = scene.geometries
        np.testing.assert_allclose(
            np.array(scene.bounds), np.array(plain.bounds) + [0.5, 0, 0], atol=1e-9
        )
    with pytest.raises(
        SceneError,
        match=r"quirky.urdf could not be parsed: .*joint's lower "
        r"limit lies above its upper limit",
    ):
        load_scene(_write_quirky_urdf(tmp_path / "gone", mesh="package://nowhere/patch.obj"))
    with pytest.raises(SceneError, match=r"quirky.urdf could not be parsed: ") as error:
        load_scene(
            _write_quirky_urdf(tmp_path / "xacro", limit='lower="-1" upper="1"', xyz="$(arg x) 0 0")
        )  # A xacro expression: no copy helps.
    assert "\n" not in str(error.value)


# ---------------------------------------------------------------------------------------------
# Far from the origin: float32 rendering.


def _write_box_room(path, centre, half=2.0):
    """A closed cube room (faces wound to face inward) centred at `centre`, as an OBJ or a
    double-precision PLY."""
    c = np.asarray(centre, float)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half
    quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ]  # -x, +x, -y, +y, -z, +z walls, normals pointing in.
    rows = [f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f}" for p in corners + c]
    if path.suffix == ".ply":
        text = (
            "ply\nformat ascii 1.0\nelement vertex 8\nproperty double x\n"
            "property double y\nproperty double z\nelement face 6\n"
            "property list uchar int vertex_indices\nend_header\n"
        )
        text += "".join(r + "\n" for r in rows)
        text += "".join("4 " + " ".join(map(str, q)) + "\n" for q in quads)
    else:
        text = "".join(f"v {r}\n" for r in rows)
        text += "".join("f " + " ".join(str(i + 1) for i in q) + "\n" for q in quads)
    path.write_text(text)
    return path


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_far_scene_is_recentred_and_renders_exact_depth(tmp_path, suffix):
    """A room 1.2e6 m from the origin, where float32 values lie 12.5 cm apart: a PLY's glTF
    copy would render it 15 mm off (measured). It is recentred, world = file - offset, and
    depth is exact."""
    centre = np.array([1234567.89, -987654.32, 0.0])
    scene = load_scene(_write_box_room(tmp_path / f"far{suffix}", centre, half=3.0))
    np.testing.assert_allclose(scene.offset, np.round(centre))
    np.testing.assert_allclose(scene.vertices.mean(axis=0), centre - scene.offset, atol=1e-6)
    assert np.abs(scene.vertices).max() < 4.0
    c = centre - scene.offset  # The room's centre in the (recentred) world frame.
    steps = np.linspace(-2.0, 2.5, 10)
    depth, _ = _render(
        scene, planar_poses_to_X_WC([[c[0] + dx, c[1] + 0.1, 0.2, 0.0] for dx in steps])
    )
    np.testing.assert_allclose(depth[:, 136, 240], 3.0 - steps, atol=1e-3)  # The +x wall.


def test_far_scene_run_reports_its_offset(tmp_path):
    """A run in a recentred scene says in metrics.json how its poses map to the file's frame."""
    from diagrams.room1_teleop import main

    centre = np.array([1234567.89, -987654.32, 0.0])
    room = _write_box_room(tmp_path / "far.obj", centre, half=3.0)
    start = centre - np.round(centre) + [0.5, 0.0, 0.0]
    assert (
        main(
            [
                "--headless",
                "--predictor",
                "ground-truth",
                "--policy",
                "stop",
                "--duration",
                "0.2",
                "--scene",
                str(room),
                "--out",
                str(tmp_path / "run"),
                "--start",
                *map(str, start),
                "0",
            ]
        )
        == 0
    )
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    np.testing.assert_allclose(metrics["scene_offset_m"], np.round(centre))
    np.testing.assert_allclose(
        np.add(metrics["start"][:3], metrics["scene_offset_m"]), centre + [0.5, 0.0, 0.0], atol=1e-6
    )  # Back in the file's frame.


def test_far_scene_json_start_pose_follows_the_offset(tmp_path):
    centre = np.array([5.0e5, 0.0, 0.0])
    _write_box_room(tmp_path / "far.obj", centre)
    (tmp_path / "scene.json").write_text(
        json.dumps({"mesh": "far.obj", "start_pose": [5.0e5 + 1.0, 0.5, 0.0, 0.0]})
    )
    scene = load_scene(tmp_path)
    np.testing.assert_allclose(scene.start_pose, [1.0, 0.5, 0.0, 0.0])


def test_far_sdf_primitives_are_recentred(tmp_path):
    (tmp_path / "far.sdf").write_text("""<?xml version="1.0"?>
<sdf version="1.9"><model name="far"><static>true</static>
  <link name="wall"><pose>3000002 -3000000 0 0 0 0</pose>
    <visual name="box"><geometry><box><size>0.2 4 3</size></box></geometry></visual>
  </link></model></sdf>
""")
    scene = load_scene(tmp_path / "far.sdf")
    np.testing.assert_allclose(scene.offset, [3000002, -3000000, 0])
    depth, _ = _render(scene, planar_poses_to_X_WC([[-2.0, 0.0, 0.0, 0.0]]))
    assert depth[136, 240] == pytest.approx(1.9, abs=1e-3)


@pytest.mark.parametrize(
    "name, message",
    [
        ("wide.obj", "spans 6e\\+04 m, more than float32"),
        ("far.gltf", "glTF file .*far.gltf lies .* from its origin"),
    ],
)
def test_scenes_float32_cannot_hold_are_refused(tmp_path, name, message):
    path = tmp_path / name
    if name == "wide.obj":  # Two triangles 60 km apart: no shift brings both near 0.
        path.write_text(
            "v -3e4 0 0\nv -3e4 1 0\nv -3e4 0 1\nv 3e4 0 0\nv 3e4 1 0\nv 3e4 0 1\n"
            "f 1 2 3\nf 4 5 6\n"
        )
    else:
        doc, _ = _gltf_doc(binary=False)
        doc["nodes"][0]["translation"] = [2.0e6, 0.0, 0.0]
        path.write_text(json.dumps(doc))
    with pytest.raises(SceneError, match=message):
        load_scene(path)


# ---------------------------------------------------------------------------------------------
# More errors: one line, naming the file.


def test_model_and_option_errors(tmp_path):
    urdf = _write_urdf(tmp_path / "missing_mesh.urdf", "nowhere.obj")
    with pytest.raises(SceneError, match=r"missing_mesh.urdf.*nowhere.obj.*does not exist"):
        load_scene(urdf)
    _write_urdf(tmp_path / "dae.urdf", "part.dae")
    (tmp_path / "part.dae").write_text("<COLLADA/>\n")
    with pytest.raises(SceneError, match=r"dae.urdf, visual .*part.dae.*unsupported extension"):
        load_scene(tmp_path / "dae.urdf")
    obj = _write_textured_obj(tmp_path, normals=True)
    with pytest.raises(SceneError, match="scene_up must be one of z, y, got 'x'"):
        load_scene(obj, up="x")
    gltf = tmp_path / "patch.gltf"
    gltf.write_text(json.dumps(_gltf_doc(binary=False)[0]))
    with pytest.raises(SceneError, match="patch.gltf: glTF is y-up"):
        load_scene(gltf, up="y")
    (tmp_path / "scene.json").write_text("{oops")
    with pytest.raises(SceneError, match="scene.json is not valid JSON"):
        load_scene(obj)


@pytest.mark.parametrize("case", ["missing", "extension", "corrupt", "urdf_mesh", "scene_up"])
def test_cli_prints_one_line_and_exits_2(tmp_path, capsys, case):
    from diagrams.room1_teleop import main

    scene, extra = tmp_path / "room.obj", []
    if case == "extension":
        scene = tmp_path / "room.fbx"
        scene.write_text("Kaydara\n")
    elif case == "corrupt":
        scene.write_bytes(b"v 0 0 zero\nf 1 2 3\n")
    elif case == "urdf_mesh":
        scene = _write_urdf(tmp_path / "room.urdf", "nowhere.obj")
    elif case == "scene_up":  # The YAML key (the flag's choices are argparse's): the config's
        # validation names it before the scene is read.
        scene = _write_textured_obj(tmp_path, normals=True)
        (tmp_path / "c.yaml").write_text("scene_up: x\n")
        extra = ["--config", str(tmp_path / "c.yaml")]
    code = main(
        [
            "--headless",
            "--predictor",
            "ground-truth",
            "--policy",
            "stop",
            "--duration",
            "0.1",
            "--scene",
            str(scene),
        ]
        + extra
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: "), err
    named = "scene_up must be one of z, y, got 'x'" if case == "scene_up" else scene.name
    assert named in err[0] and "Traceback" not in err[0]


def test_cli_scene_up_reaches_the_run(tmp_path, capsys):
    """`--scene-up y` stands a y-up room upright for the whole run: a start 4 m along +y and
    1.5 m up is inside it only when rotated (the start check rejects it otherwise)."""
    from diagrams.room1_teleop import main

    room = _write_box_room(tmp_path / "yup_room.obj", [0.0, 1.5, 0.0], half=np.array([2, 1.5, 5]))
    args = [
        "--headless",
        "--predictor",
        "ground-truth",
        "--policy",
        "stop",
        "--duration",
        "0.2",
        "--scene",
        str(room),
        "--start",
        "0",
        "4",
        "1.5",
        "0",
    ]
    assert main(args + ["--scene-up", "y"]) == 0
    assert main(args) == 2
    assert "outside" in capsys.readouterr().err
