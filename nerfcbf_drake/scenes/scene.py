"""Room scenes: a `Scene` assembled from a scene file and registered with SceneGraph.

A `Scene` is a static room: the geometries Drake renders and shows, plus the world-frame
triangle soup used for ground-truth clearance (see `nerfcbf_drake.scenes.mesh_distance`). Reading
the
mesh formats is `nerfcbf_drake.scenes.io`'s job (trimesh); this module decides what Drake
renders, where.

Formats (`load_scene`):
  * `.obj`: rendered as is, or from a cached copy with a normal on every face when some or all
    faces have none (Drake's OBJ loader refuses those).
  * `.ply` (e.g. Replica's quads with `x y z nx ny nz red green blue`): converted to a cached
    glTF with the vertex colours as `COLOR_0` and an unlit material, which RenderEngineVtk
    renders with the scan's own colours.
  * `.stl`: converted to a cached glTF (grey), like a PLY without colours.
  * `.gltf`: rendered as is; `.glb` (which Drake does not render) is converted to a cached
    `.gltf` + `.bin`. glTF is y-up; like Drake, the triangle soup is rotated to z-up.
  * `.sdf` / `.urdf`: parsed with Drake's Parser; every visual geometry (meshes and primitives)
    is registered as anchored geometry at its default world pose (mesh visuals get the same
    render copies as the files above), and the triangle soup is tessellated from those shapes.
  * A directory, or a `scene.json` next to the mesh: names the mesh and a default start pose.
  * A shipped scene's name (`room1`, `multiroom`, `corridor_poles`, `office`): its folder under
    models/ (`assets.shipped_scene_dir`).

`up="y"` (`scene_up` in the config, `--scene-up` on the command line) rotates a y-up file (the
usual convention of OBJ exporters) by +90 degrees about x, into Drake's z-up world.

Float32: glTF stores positions in float32 (spacing 1 mm at 1e4 m, 12.5 cm at 1.2e6 m), so the
glTF copies Drake renders PLY files from would quantise a far-away scan (measured: a room at
1.2e6 m renders 15 mm off; OBJ files render exactly, Drake reads them in double), and the NeRF
map computes in float32. A scene whose coordinates reach beyond FLOAT32_SAFE_COORDINATE is
therefore recentred: its world frame is the file's frame moved by `Scene.offset` (world = file -
offset, after the up rotation), and poses (a `--start`, the logs) are in that recentred frame.
A scene too large to fit the safe range even when centred is refused, and so is a glTF far from
its origin (its float32 positions are already quantised in the file).

Every problem with a scene the user names (missing file, unknown format, corrupt or empty file,
a model file whose mesh is missing, a bad `up`) raises `SceneError` (a UserError, so a
ValueError) with one line naming the file and the problem. Conversions are cached in the cache
directory (`nerfcbf_drake.cache`: `$NERFCBF_CACHE_DIR`, default `~/.cache/nerfcbf_drake`),
keyed by the input's content hash, so a second load is fast.
"""

import hashlib
import json
import logging
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List, Optional, Union
from xml.etree import ElementTree

import numpy as np
from pydrake.geometry import (
    Box,
    Capsule,
    Convex,
    Cylinder,
    Ellipsoid,
    GeometryInstance,
    IllustrationProperties,
    LightParameter,
    Mesh,
    PerceptionProperties,
    RenderEngineVtkParams,
    SceneGraph,
    Shape,
    SourceId,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix

from nerfcbf_drake.assets import room1_dir, shipped_scene_dir
from nerfcbf_drake.cache import cache_dir
from nerfcbf_drake.errors import one_line
from nerfcbf_drake.scenes.io import (
    GLTF_COPY_SUFFIXES,
    MESH_SUFFIXES,
    R_ZUP_FROM_YUP,
    SceneError,
    check_soup,
    glb_render_copy,
    mesh_gltf_copy,
    obj_faces_lack_normals,
    obj_has_materials,
    obj_render_copy,
    obj_textures_need_png,
    read_mesh,
)

LOGGER = logging.getLogger(__name__)

DEFAULT_SCENE_PATH = room1_dir() / "room1.obj"  # Package data, found installed or not.
SCENE_SIDECAR = "scene.json"  # Optional file next to a mesh: start pose and metadata.
CONVERTER_VERSION = "3"  # Bump to invalidate cached conversions (3: PNG textures).
SUPPORTED_SUFFIXES = MESH_SUFFIXES + (".sdf", ".urdf")
VALID_ROLES = ("perception", "illustration")
UP_AXES = ("z", "y")  # The file's up axis; "y" is rotated into Drake's z-up world.
# meters; float32 spacing is 2**-10 m (~1 mm) here. Coordinates beyond are recentred.
FLOAT32_SAFE_COORDINATE = 1.0e4

START_HEIGHT = 1.0  # meters above the floor for a default start pose.
START_WALL_DISTANCE = 2.5  # meters from the wall a default start pose faces.
START_CLEARANCE = 0.3  # meters of free space wanted around a default start pose's corridor.
FLAT_SCENE_HEIGHT = 0.01  # meters; a scene less tall than this is a ground plane.
PRIMITIVE_SEGMENTS = 32  # Tessellation of round primitives (SDF spheres, cylinders, ...).


@dataclass
class SceneGeometry:
    """One anchored geometry of a scene.

    Attributes:
        name: the visual's name.
        shape: the Drake shape registered (a Mesh names the file Drake renders).
        X_WG: pose in the world frame.
        perception, illustration: role properties, or None for a role the geometry lacks.
        vertices, triangles: the shape's triangle soup in its own frame (G), or empty for a
            shape without one (a half space).
    """

    name: str
    shape: Shape
    X_WG: RigidTransform
    perception: Optional[PerceptionProperties]
    illustration: Optional[IllustrationProperties]
    vertices: np.ndarray
    triangles: np.ndarray


@dataclass
class Scene:
    """A static room in the world frame.

    Attributes:
        name: short name (the file's stem).
        path: the file the scene was loaded from.
        vertices: (V, 3) float64 vertex positions, meters, world frame.
        triangles: (F, 3) int64 vertex indices.
        render_path: the file Drake renders (a cached conversion of `path`, or `path`).
        extra: format-specific details ("format", "colors", "objects", "scene_json", ...).
        start_pose: default (x, y, z, yaw) for experiments, or None (see `default_start_pose`).
        geometries: what `add_scene_geometry` registers.
        up: the file's up axis ("z" or "y").
        offset: (3,) meters; world = file frame (after the up rotation) - offset. Zero unless
            the scene was recentred for float32 (see FLOAT32_SAFE_COORDINATE).
    """

    name: str
    path: Path
    vertices: np.ndarray
    triangles: np.ndarray
    render_path: Optional[Path] = None
    extra: dict = field(default_factory=dict)
    start_pose: Optional[np.ndarray] = None
    geometries: List[SceneGeometry] = field(default_factory=list)
    up: str = "z"
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min xyz, max xyz) of the vertices, meters."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


# ============================================================================================
# Helpers.


def _file_digest(path, *salt):
    h = hashlib.sha256(CONVERTER_VERSION.encode())
    for s in salt:
        h.update(repr(s).encode())
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:20]


def _fan_triangulate(polygons):
    """List of index sequences -> (F, 3) triangles (fans; polygons are assumed convex)."""
    tris = [(p[0], p[k], p[k + 1]) for p in polygons for k in range(1, len(p) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _float32_shift(vertices, what):
    """The whole-meter shift that brings `vertices` into the float32-safe range (None if they
    are in it); raises SceneError if even a centred copy would not fit."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    if np.abs(np.concatenate([lo, hi])).max() <= FLOAT32_SAFE_COORDINATE:
        return None
    if 0.5 * (hi - lo).max() > FLOAT32_SAFE_COORDINATE - 1.0:
        raise SceneError(
            f"{what} spans {(hi - lo).max():.4g} m, more than float32 rendering "
            f"resolves to 1 mm (2 x {FLOAT32_SAFE_COORDINATE:.0e} m)"
        )
    return np.round(0.5 * (lo + hi))


# ============================================================================================
# Mesh files and their render copies.


def _mesh_geometry(filename, scale, X_WG, name, perception, illustration):
    """A SceneGeometry for a mesh file: its soup (trimesh) and the file Drake should render.

    A mesh whose own coordinates leave the float32-safe range is rendered from a shifted copy,
    with the shift folded into the pose.
    """
    filename = Path(filename)
    suffix = filename.suffix.lower()
    mesh = read_mesh(filename)
    scale = np.array(np.broadcast_to(np.asarray(scale, np.float64), (3,)))
    vertices = mesh.vertices * scale
    shift = _float32_shift(vertices, f"mesh file {filename}")
    if shift is not None:
        if suffix in (".gltf", ".glb"):
            raise SceneError(
                f"glTF file {filename} lies {np.abs(shift).max():.3g} m from its "
                f"origin, beyond the float32-safe {FLOAT32_SAFE_COORDINATE:.0e} m;"
                " move it near the origin (OBJ, PLY and STL files are recentred)"
            )
        vertices = vertices - shift
        X_WG = X_WG.multiply(RigidTransform(shift))
        shift = shift / scale  # In the file's units; Drake scales after.
    salt = () if shift is None else (shift.tolist(),)
    stem = f"{filename.stem}-{_file_digest(filename, *salt)}"
    render = filename
    if suffix == ".obj" and (
        shift is not None or obj_faces_lack_normals(filename) or obj_textures_need_png(filename)
    ):
        render = cache_dir() / f"{stem}.obj"
        if not render.is_file():
            obj_render_copy(filename, render, shift)
    elif suffix in GLTF_COPY_SUFFIXES:
        render = cache_dir() / f"{stem}.gltf"
        if not render.is_file():
            mesh_gltf_copy(mesh, render, shift)
    elif suffix == ".glb":
        render = cache_dir() / f"{stem}.gltf"
        if not render.is_file():
            glb_render_copy(filename, render)
    extra = {"colors": mesh.colors is not None, "render_copy": render != filename}
    if Path(render).suffix.lower() == ".obj" and obj_has_materials(render):
        # Drake renders an OBJ's own materials and ignores a model file's colour for it,
        # warning once per render engine that loads it (hundreds of lines in a campaign).
        for props in (perception, illustration):
            if props is not None and props.HasProperty("phong", "diffuse"):
                props.RemoveProperty("phong", "diffuse")
    geometry = SceneGeometry(
        name, Mesh(str(render), scale), X_WG, perception, illustration, vertices, mesh.triangles
    )
    return geometry, extra


# ============================================================================================
# SDF / URDF.


def _uv_sphere(radii, segments):
    lon = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    lat = np.linspace(-0.5 * np.pi, 0.5 * np.pi, segments // 2 + 1)[1:-1]
    ring = np.stack(
        [
            np.cos(lat)[:, None] * np.cos(lon),
            np.cos(lat)[:, None] * np.sin(lon),
            np.sin(lat)[:, None] * np.ones_like(lon),
        ],
        axis=-1,
    ).reshape(-1, 3)
    vertices = np.vstack([[0, 0, -1], ring, [0, 0, 1]]) * radii
    n, m = segments, len(lat)
    tris = [[0, 1 + (i + 1) % n, 1 + i] for i in range(n)]
    for j in range(m - 1):
        for i in range(n):
            a, b = 1 + j * n + i, 1 + j * n + (i + 1) % n
            tris += [[a, b, b + n], [a, b + n, a + n]]
    top = 1 + m * n
    tris += [[top, 1 + (m - 1) * n + i, 1 + (m - 1) * n + (i + 1) % n] for i in range(n)]
    return vertices, np.asarray(tris)


def _cylinder(radius, length, segments):
    angle = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    bottom = np.hstack([ring, np.full((segments, 1), -0.5 * length)])
    top = np.hstack([ring, np.full((segments, 1), 0.5 * length)])
    vertices = np.vstack([bottom, top, [[0, 0, -0.5 * length], [0, 0, 0.5 * length]]])
    n, tris = segments, []
    for i in range(n):
        j = (i + 1) % n
        tris += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return vertices, np.asarray(tris)


def _box(size):
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    tris = [
        [0, 1, 3],
        [0, 3, 2],
        [4, 6, 7],
        [4, 7, 5],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ]
    return corners * np.asarray(size), np.asarray(tris)


def shape_triangles(shape: Shape) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Tessellates a Drake primitive in its own frame; returns (vertices, triangles) or None."""
    n = PRIMITIVE_SEGMENTS
    if isinstance(shape, Box):
        return _box([shape.width(), shape.depth(), shape.height()])
    if isinstance(shape, Sphere):
        return _uv_sphere(np.full(3, shape.radius()), n)
    if isinstance(shape, Ellipsoid):
        return _uv_sphere(np.array([shape.a(), shape.b(), shape.c()]), n)
    if isinstance(shape, Cylinder):
        return _cylinder(shape.radius(), shape.length(), n)
    if isinstance(shape, Capsule):
        v, t = _uv_sphere(np.full(3, shape.radius()), n)
        v = v.copy()
        v[:, 2] += np.where(v[:, 2] >= 0, 0.5, -0.5) * shape.length()
        return v, t
    if isinstance(shape, Convex):
        hull = shape.GetConvexHull()
        verts = np.array([hull.vertex(i) for i in range(hull.num_vertices())])
        polys = []
        for f in range(hull.num_elements()):
            element = hull.element(f)
            polys.append([element.vertex(k) for k in range(element.num_vertices())])
        return verts, _fan_triangulate(polys)
    return None  # HalfSpace and unknown shapes have no finite triangle soup.


VECTOR_ATTRIBUTES = ("xyz", "rpy", "scale", "size")  # Three numbers each.
MODEL_SEARCH_LEVELS = 3  # Folders above a model file searched for its meshes and packages.


def _search_dirs(path):
    folder = Path(path).resolve().parent
    return [folder, *list(folder.parents)[:MODEL_SEARCH_LEVELS]]


def _resolve_model_uri(uri, path):
    """A mesh reference of model file `path` as an absolute path where one exists: relative
    paths against the file's folder and then the folders above it (pybullet resolves them
    from its data root), package://NAME/REST in a folder NAME beside or above the file. Other
    URIs, and references found nowhere, come back unchanged."""
    uri = uri.strip()
    dirs = _search_dirs(path)
    if uri.startswith("package://"):
        name, _, rest = uri[len("package://") :].partition("/")
        candidates = [d / name / rest for d in dirs] + [d / rest for d in dirs if d.name == name]
    elif not uri or "://" in uri or Path(uri).is_absolute():
        return uri
    else:
        candidates = [d / uri for d in dirs]
    return next((str(c) for c in candidates if c.is_file()), uri)


def _vector_text(text):
    """ "0.07, 0, -0.69" or "1 1 1 1" as "0.07 0 -0.69" / "1 1 1" (the first three numbers);
    anything else (a xacro expression) unchanged."""
    parts = text.replace(",", " ").split()
    try:
        [float(v) for v in parts[:3]]
    except ValueError:
        return text
    return " ".join(parts[:3]) if len(parts) >= 3 else text


def _read_model_xml(path):
    """The model file's XML tree, or None where it is none (Drake then names the problem).
    An XML declaration after leading comments, which Drake's reader accepts, is dropped."""
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
        text = re.sub(r"<\?xml[^>]*\?>", "", text)
        return ElementTree.ElementTree(ElementTree.fromstring(text))
    except (ElementTree.ParseError, OSError):
        return None


def _drake_would_abort(tree) -> bool:
    """Joint limits with lower > upper (pybullet's way of saying "no limit") end Drake's
    process (a failed DRAKE_DEMAND, not an exception), so such a file goes straight to the
    lenient copy."""
    for limit in tree.iter("limit"):
        lower = limit.get("lower", limit.findtext("lower"))
        upper = limit.get("upper", limit.findtext("upper"))
        try:
            if lower is not None and upper is not None and float(lower) > float(upper):
                return True
        except ValueError:
            return True  # "-1.57." is no number either: leave it to the copy.
    return False


def _lenient_model_copy(tree, path, out_dir):
    """A copy of the SDF/URDF `tree` (parsed from `path`; edited in place) in `out_dir` that
    keeps only what a scene uses, drawn as a viewer draws the file at its zero configuration.

    Drake's parser is strict where simulators are not: a Gazebo-era attribute it does not
    know, two collision elements of one name (pybullet's kiva_shelf/model.sdf has both), a
    collision mesh it cannot hull, a URDF visual naming a material never defined, two models
    of one name in a world, "1, 0, 0" or four numbers where three belong, a joint type it
    does not model, or a mesh beside the file's folder rather than in it: each rejects the
    whole file. A scene uses only the
    visuals at the zero configuration, so the copy drops every <collision>, pybullet's
    <contact> in a link, and every undefined bare material, renames repeated visual and
    model names, makes every joint fixed (its zero position), keeps the first three numbers
    of vector attributes, and resolves mesh references to absolute paths
    (`_resolve_model_uri`; the copy lives elsewhere)."""
    defined = set()
    for parent in tree.iter():
        names = set()
        for child in list(parent):
            if child.tag == "collision" or (child.tag == "contact" and parent.tag == "link"):
                parent.remove(child)  # Collisions, and pybullet's contact parameters.
            elif child.tag in ("visual", "model") and child.get("name") is not None:
                name, k = child.get("name"), 1
                while name in names:
                    k += 1
                    name = f"{child.get('name')}_{k}"
                child.set("name", name)
                names.add(name)
            elif child.tag == "material":
                if len(child):
                    defined.add(child.get("name"))
                elif child.get("name") not in defined and parent.tag == "visual":
                    parent.remove(child)
            elif child.tag == "joint" and child.get("type") is not None:
                child.set("type", "fixed")
                for part in list(child):
                    if part.tag not in ("parent", "child", "origin", "pose"):
                        child.remove(part)
    for element in tree.iter():
        for key in VECTOR_ATTRIBUTES:
            if element.get(key) is not None:
                element.set(key, _vector_text(element.get(key)))
    for element in tree.iter("uri"):
        if element.text:
            element.text = _resolve_model_uri(element.text, path)
    for element in tree.iter("mesh"):
        if element.get("filename"):
            element.set("filename", _resolve_model_uri(element.get("filename"), path))
    out = Path(out_dir) / Path(path).name
    tree.write(out, encoding="unicode")
    return out


def _model_geometries(path):
    """Parses an SDF/URDF with Drake and collects its visual geometries at their world poses."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    def parse(model_path):
        scene_graph = SceneGraph()
        plant = MultibodyPlant(0.0)
        plant.RegisterAsSourceForSceneGraph(scene_graph)
        Parser(plant).AddModels(str(model_path))
        plant.Finalize()
        return scene_graph, plant

    tree = _read_model_xml(path)
    error = None
    if tree is not None and _drake_would_abort(tree):
        error = "a joint's lower limit lies above its upper limit"
    else:
        try:
            scene_graph, plant = parse(path)
        except (RuntimeError, ValueError) as e:
            error = one_line(e)
    if error is not None:
        if tree is None:
            raise SceneError(f"model file {path} could not be parsed: {error}") from None
        with tempfile.TemporaryDirectory(prefix="nerfcbf-model-") as tmp:
            try:
                scene_graph, plant = parse(_lenient_model_copy(tree, path, Path(tmp)))
            except (RuntimeError, ValueError):
                raise SceneError(f"model file {path} could not be parsed: {error}") from None
        LOGGER.warning(
            "Drake rejected model file %s (%s); loaded its visuals at the zero "
            "configuration from a lenient copy (nerfcbf_drake.scenes.scene."
            "_lenient_model_copy)",
            path,
            error,
        )
    context = plant.CreateDefaultContext()
    inspector = scene_graph.model_inspector()
    geometries, skipped, extra = [], [], {}
    for gid in inspector.GetAllGeometryIds():
        perception = inspector.GetPerceptionProperties(gid)
        illustration = inspector.GetIllustrationProperties(gid)
        if perception is None and illustration is None:
            continue  # Collision-only geometry: not part of what is seen.
        name = inspector.GetName(gid)
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        X_WG = plant.EvalBodyPoseInWorld(context, body).multiply(inspector.GetPoseInFrame(gid))
        shape = inspector.GetShape(gid).Clone()
        perception = None if perception is None else PerceptionProperties(perception)
        illustration = None if illustration is None else IllustrationProperties(illustration)
        if isinstance(shape, Mesh) and shape.source().is_path():
            try:
                geometry, mesh_extra = _mesh_geometry(
                    shape.source().path(), shape.scale3(), X_WG, name, perception, illustration
                )
            except SceneError as e:
                raise SceneError(f"model file {path}, visual '{name}': {e}") from None
            extra["colors"] = extra.get("colors", False) or mesh_extra["colors"]
        else:
            soup = shape_triangles(shape)
            if soup is None:
                skipped.append(f"{name} ({type(shape).__name__})")
                soup = (np.zeros((0, 3)), np.zeros((0, 3), np.int64))
            geometry = SceneGeometry(
                name,
                shape,
                X_WG,
                perception,
                illustration,
                np.asarray(soup[0], np.float64),
                np.asarray(soup[1], np.int64),
            )
        geometries.append(geometry)
    if not geometries:
        raise SceneError(f"model file {path} has no visual geometry")
    extra["skipped_shapes"] = skipped
    return geometries, extra


# ============================================================================================
# Public API.


def _read_sidecar(directory: Union[str, Path], mesh_name: Optional[str] = None) -> Optional[dict]:
    """Reads `scene.json` in `directory` if it describes `mesh_name` (or any mesh if None)."""
    sidecar = Path(directory) / SCENE_SIDECAR
    if not sidecar.is_file():
        return None
    try:
        doc = json.loads(sidecar.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SceneError(f"scene description {sidecar} is not valid JSON: {e}") from None
    if not isinstance(doc, dict):
        raise SceneError(f"scene description {sidecar} is not a JSON object")
    if mesh_name is not None and doc.get("mesh") != mesh_name:
        return None
    return doc


def _world_soup(geometries: Sequence[SceneGeometry]) -> tuple[np.ndarray, np.ndarray]:
    vertices, triangles, count = [], [], 0
    for g in geometries:
        R, p = g.X_WG.rotation().matrix(), g.X_WG.translation()
        vertices.append(g.vertices @ R.T + p)
        triangles.append(g.triangles + count)
        count += len(g.vertices)
    return np.vstack(vertices), np.vstack(triangles)


def load_scene(path: Union[str, Path, None] = None, up: str = "z") -> Scene:
    """Loads a room.

    Args:
        path: a scene file (.obj, .ply, .stl, .gltf, .glb, .sdf, .urdf), a directory holding a
            `scene.json` that names one, the name of a shipped scene (`assets.SHIPPED_SCENES`:
            room1, multiroom, corridor_poles, office; a file of that name wins), or None for
            the shipped Room1 stand-in.
        up: the file's up axis: "z" (Drake's convention) or "y" (rotated +90 degrees about x
            into z-up; for OBJ, PLY, STL, SDF and URDF; glTF is y-up by its specification and
            always converted).

    Returns:
        Scene.

    Raises:
        SceneError (a ValueError): a missing file (or the mesh a scene.json names),
            unsupported extension, empty or corrupt file, a file without triangles, a model
            file whose mesh is missing or unreadable, a bad `up`, a scene too large for float32.
    """
    path = _scene_file(path, up)
    suffix = path.suffix.lower()
    extra: dict[str, Any] = {"format": suffix[1:]}
    if suffix in MESH_SUFFIXES:
        geometry, mesh_extra = _mesh_geometry(
            path, 1.0, RigidTransform(), path.stem, PerceptionProperties(), IllustrationProperties()
        )
        geometries = [geometry]
        extra.update(mesh_extra)
        render_path = Path(geometry.shape.source().path())
    else:
        geometries, model_extra = _model_geometries(path)
        extra.update(model_extra)
        render_path = path
    if up == "y":
        R_up = RigidTransform(RotationMatrix(R_ZUP_FROM_YUP))
        for g in geometries:
            g.X_WG = R_up.multiply(g.X_WG)
    vertices, triangles = check_soup(*_world_soup(geometries), path)
    vertices, offset = _recentre(geometries, vertices, path)
    start_pose = _read_scene_description(path, offset, extra)
    return Scene(
        name=path.stem,
        path=path,
        vertices=vertices,
        triangles=triangles,
        render_path=render_path,
        extra=extra,
        start_pose=start_pose,
        geometries=geometries,
        up=up,
        offset=offset,
    )


def _scene_file(path: Union[str, Path, None], up: str) -> Path:
    """The scene file `load_scene` reads for `path` (a file, a directory whose `scene.json`
    names the mesh, a shipped scene's name, None: Room1), checked: it exists, is not empty,
    has a supported format and `up` applies to it."""
    if up not in UP_AXES:
        raise SceneError(
            f"scene_up must be one of {', '.join(UP_AXES)}, got {up!r} (scene "
            f"{path or DEFAULT_SCENE_PATH})"
        )
    if path is None:
        path = DEFAULT_SCENE_PATH
        if not path.is_file():
            raise SceneError(
                f"the shipped Room1 scene {path} is missing; rebuild it with "
                "`python -m diagrams.build_room1_scene`"
            )
    path = Path(path)
    shipped = None if path.exists() else shipped_scene_dir(str(path))
    if shipped is not None:
        path = shipped  # A shipped scene by name: "multiroom".
    if path.is_dir():
        doc = _read_sidecar(path)
        if doc is None or "mesh" not in doc:
            raise SceneError(f"scene directory {path} has no {SCENE_SIDECAR} naming a mesh")
        mesh: str = doc["mesh"]
        path = path / mesh
    if not path.is_file():
        raise SceneError(f"scene file not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise SceneError(
            f"unsupported scene format '{path.suffix}' for {path} "
            f"(supported: {', '.join(SUPPORTED_SUFFIXES)})"
        )
    if path.stat().st_size == 0:
        raise SceneError(f"scene file {path} is empty")
    if up == "y" and suffix in (".gltf", ".glb"):
        raise SceneError(
            f"scene_up 'y' does not apply to {path}: glTF is y-up by its "
            "specification and is always converted to z-up"
        )
    return path


def _recentre(
    geometries: Sequence[SceneGeometry], vertices: np.ndarray, path: Path
) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, offset): a scene too far from the origin for float32 rendering moved by
    -offset (its geometries' poses too, in place); offset zero for any other."""
    offset = _float32_shift(vertices, f"scene {path}")
    if offset is None:
        return vertices, np.zeros(3)
    for g in geometries:
        g.X_WG = RigidTransform(-offset).multiply(g.X_WG)
    LOGGER.warning(
        "scene %s lies %.3g m from the origin: recentred by %s m for float32 "
        "rendering; poses are in the recentred frame (file = world + offset)",
        path,
        np.abs(offset).max(),
        offset.tolist(),
    )
    return vertices - offset, offset


def _read_scene_description(
    path: Path, offset: np.ndarray, extra: dict[str, Any]
) -> Optional[np.ndarray]:
    """The start pose the `scene.json` beside `path` gives (recentred by `offset`; None if
    none); its objects and the description itself go into `extra`."""
    doc = _read_sidecar(path.parent, path.name)
    if doc is None:
        return None
    start_pose = None
    if doc.get("start_pose") is not None:
        start_pose = np.asarray(doc["start_pose"], dtype=np.float64)
        if start_pose.shape != (4,) or not np.all(np.isfinite(start_pose)):
            raise SceneError(
                f"{path.parent / SCENE_SIDECAR}: start_pose must be [x, y, z, yaw] (finite numbers)"
            )
        start_pose[:3] -= offset
    extra["objects"] = doc.get("objects", {})
    extra["scene_json"] = doc
    return start_pose


def add_scene_geometry(
    scene_graph: SceneGraph,
    scene: Scene,
    builder: object = None,
    roles: Sequence[str] = ("perception", "illustration"),
) -> SourceId:
    """Registers the room as anchored geometry.

    Args:
        scene_graph: the SceneGraph to register with.
        scene: a Scene from `load_scene`.
        builder: unused (kept for callers that pass their DiagramBuilder); scenes are static,
            so their visuals are registered directly as anchored geometry.
        roles: any of "perception" (rendered by cameras) and "illustration" (shown in Meshcat).

    Returns:
        The SceneGraph SourceId owning the room's geometry.
    """
    del builder  # Static scenes need no MultibodyPlant in the diagram.
    unknown = set(roles) - set(VALID_ROLES)
    if unknown:
        raise ValueError(f"unknown geometry roles {sorted(unknown)}; valid: {VALID_ROLES}")
    source_id = scene_graph.RegisterSource(f"scene_{scene.name}")
    for k, g in enumerate(scene.geometries):
        name = g.name if len(scene.geometries) == 1 else f"{scene.name}::{k}::{g.name}"
        instance = GeometryInstance(g.X_WG, g.shape, name)
        if "perception" in roles and g.perception is not None:
            instance.set_perception_properties(PerceptionProperties(g.perception))
        if "illustration" in roles and g.illustration is not None:
            instance.set_illustration_properties(IllustrationProperties(g.illustration))
        scene_graph.RegisterAnchoredGeometry(source_id, instance)
    return source_id


def scene_lights() -> list[LightParameter]:
    """Lights for RenderEngineVtk that light a room evenly for a level camera.

    Drake's default light is a directional headlight along the optical axis, so a level camera
    sees floor and ceiling (normals perpendicular to the axis) pitch black. A point light at
    the camera without falloff (a robot's own lamp) lights every surface the camera sees.
    """
    return [
        LightParameter(
            type="point",
            frame="camera",
            position=[0.0, 0.0, 0.0],
            intensity=1.0,
            attenuation_values=[1.0, 0.0, 0.0],
        )
    ]


def scene_render_engine_params() -> RenderEngineVtkParams:
    """RenderEngineVtkParams with `scene_lights()`; pass to MakeRenderEngineVtk."""
    return RenderEngineVtkParams(lights=scene_lights())


def default_start_pose(scene: Scene) -> np.ndarray:
    """A default (x, y, z, yaw) for experiments in `scene`.

    Returns `scene.start_pose` when the scene file provides one. Otherwise searches poses
    START_HEIGHT above the floor (the lowest vertex), START_WALL_DISTANCE from one of the
    bounding box's walls and facing it, and keeps the one whose straight corridor to the wall
    has the most clearance (ground truth from MeshDistance).
    """
    if scene.start_pose is not None:
        return np.array(scene.start_pose, dtype=np.float64)
    if "default_start_pose" in scene.extra:
        return scene.extra["default_start_pose"].copy()
    from nerfcbf_drake.scenes.mesh_distance import MeshDistance

    lo, hi = scene.bounds
    # A low space keeps its start below the ceiling (three quarters up); a flat scene (a
    # ground plane: pybullet's stadium.sdf) has nothing above its floor, and the start is
    # START_HEIGHT above it, not in it.
    flat = hi[2] - lo[2] < FLAT_SCENE_HEIGHT
    z = (
        lo[2] + START_HEIGHT
        if flat
        else min(lo[2] + START_HEIGHT, 0.5 * (lo[2] + hi[2]) + 0.25 * (hi[2] - lo[2]))
    )
    distance = MeshDistance(scene.vertices, scene.triangles)
    best: Optional[np.ndarray] = None
    best_score = -np.inf
    for axis in (0, 1):
        for sign in (1.0, -1.0):
            wall = hi[axis] if sign > 0 else lo[axis]
            extent = hi[axis] - lo[axis]
            reach = min(START_WALL_DISTANCE, 0.8 * extent)
            other = 1 - axis
            for frac in np.linspace(0.3, 0.7, 9):
                pose = np.zeros(4)
                pose[axis] = wall - sign * reach
                pose[other] = lo[other] + frac * (hi[other] - lo[other])
                pose[2] = z
                pose[3] = (0.0 if sign > 0 else np.pi) if axis == 0 else sign * 0.5 * np.pi
                # Corridor samples from the start to 0.3 m short of the wall.
                steps = np.linspace(0.0, reach - START_CLEARANCE, 12)
                points = np.repeat(pose[None, :3], len(steps), axis=0)
                points[:, axis] += sign * steps
                clearance = distance.distance(points)
                free = np.minimum(clearance, START_CLEARANCE + 0.5)
                score = free.min() + 0.1 * free.mean() - 0.2 * abs(frac - 0.5) + 0.05 * reach
                if score > best_score:
                    best, best_score = pose, score
    assert best is not None  # Clearances are finite: some pose scores above -inf.
    scene.extra["default_start_pose"] = best
    return best.copy()
