"""Scene files: reading meshes (through trimesh) and writing the copies Drake renders.

`read_mesh` reads OBJ, PLY, STL, glTF and GLB with trimesh and returns the triangles in the
frame Drake renders the file in: as stored for OBJ, PLY and STL, and rotated from glTF's y-up
to z-up for glTF/GLB (what Drake does when it renders one).

The writers make the files Drake's RenderEngineVtk needs where it cannot render the original:
  * `obj_render_copy`: an OBJ whose every face references a normal (Drake refuses an OBJ with
    no normals, or with normals on only some faces). The file's own lines are kept (materials,
    texture coordinates, authored normals); faces without normals get their polygon's normal.
    Its material library is copied with absolute texture paths, and a texture that is not a
    PNG (Drake's VTK engine reads textures as PNG: a JPEG one logs VTK errors on every render
    and shows no texture, e.g. pybullet's stadium) is converted to one
    (`obj_textures_need_png`).
  * `mesh_gltf_copy`: a glTF of a PLY or STL (Drake renders neither), with a PLY's vertex
    colours as `COLOR_0` and an unlit material, so a scan (e.g. Replica) renders in its own
    colours.
  * `glb_render_copy`: a `.gltf` + `.bin` of a `.glb` (Drake does not render GLB), copied
    chunk for chunk (no re-encoding of materials or textures).
The first two can shift the vertices by a constant (`shift`), so that a scene far from the
origin is rendered from small, float32-exact coordinates (see `scene.FLOAT32_SAFE_COORDINATE`).

Nothing here imports Drake; `nerfcbf_drake.scenes.scene` assembles scenes and registers them.
"""

import hashlib
import json
import os
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.errors import UserError, one_line, signals_deferred

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".gltf", ".glb")
_KIND = {".obj": "OBJ", ".ply": "PLY", ".stl": "STL", ".gltf": "glTF", ".glb": "GLB"}
# Formats Drake does not render, shown through a glTF copy (`mesh_gltf_copy`).
GLTF_COPY_SUFFIXES = (".ply", ".stl")

# glTF is y-up, Drake is z-up: Drake renders a glTF point (x, y, z) at (x, -z, y). The same
# rotation turns any y-up file upright (`load_scene(..., up="y")`).
R_ZUP_FROM_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class SceneError(UserError):
    """A scene the user asked for cannot be used: one line naming the file and the problem."""


@dataclass
class MeshData:
    """Triangles of one mesh file, in the frame Drake renders the file in.

    Attributes:
        vertices: (V, 3) float64, meters.
        triangles: (F, 3) int64 vertex indices.
        normals: (V, 3) float64 unit vertex normals (the file's, else area-weighted), for PLY
            and STL files only (their glTF copy needs them; Drake reads the others' itself),
            else None.
        colors: (V, 3) uint8 vertex colours, or None.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    normals: Optional[np.ndarray] = None
    colors: Optional[np.ndarray] = None


def _import_trimesh():
    """trimesh, imported with Ctrl-C and SIGTERM held (its imports catch BaseException and
    would swallow them)."""
    with signals_deferred():
        import trimesh
    return trimesh


def write_atomic(path: str | Path, data: bytes) -> None:
    """Writes bytes via a temporary file and a rename, so readers never see a partial file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


# ============================================================================================
# Reading.


def check_soup(
    vertices: npt.ArrayLike, triangles: npt.ArrayLike, path: str | Path
) -> tuple[np.ndarray, np.ndarray]:
    """Validates a triangle soup; raises SceneError naming the file and the problem."""
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise SceneError(f"scene file {path} holds no vertices")
    if len(triangles) == 0:
        raise SceneError(f"scene file {path} holds no triangles")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise SceneError(f"scene file {path} has face indices outside its {len(vertices)} vertices")
    if not np.all(np.isfinite(vertices)):
        raise SceneError(f"scene file {path} has NaN or infinite vertex coordinates")
    return np.ascontiguousarray(vertices), np.ascontiguousarray(triangles)


def _load_trimesh(path, kind):
    """trimesh's object for a file, its errors (of many types) turned into one SceneError."""
    trimesh = _import_trimesh()

    if path.suffix.lower() == ".gltf":
        try:  # trimesh reports bad JSON as a missing file; say what it is.
            json.loads(path.read_bytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise SceneError(f"glTF file {path} is corrupt: not valid JSON ({e})") from None
    # Textures are not needed for the triangle soup (Drake reads them from the file itself).
    options = {"skip_materials": True} if path.suffix.lower() == ".obj" else {}
    try:
        return trimesh.load(str(path), process=False, **options)
    except Exception as e:  # noqa: BLE001 - any failure to parse is the file's fault here.
        if path.suffix.lower() == ".ply" and "unexpected length" in str(e):
            return _read_binary_ply_mixed(path)
        raise SceneError(
            f"{kind} file {path} is corrupt or unsupported: {type(e).__name__}: {one_line(e)}"
        ) from None


# The one PLY layout trimesh (5.2) rejects: binary with face lists of different lengths (e.g.
# quads and triangles, as Blender writes). Its reader takes every list's length from the first
# row, then finds the file "unexpected length".
_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def _read_binary_ply_mixed(path):
    """A binary PLY with mixed-length face lists, as a trimesh.Trimesh (vertex colours kept)."""
    trimesh = _import_trimesh()

    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise SceneError(f"PLY file {path} has no valid header")
    offset = data.index(b"\n", end) + 1
    order, elements = "<", []
    try:
        for line in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
            t = line.split()
            if t and t[0] == "format":
                order = {"binary_little_endian": "<", "binary_big_endian": ">"}[t[1]]
            elif t and t[0] == "element":
                elements.append((t[1], int(t[2]), []))
            elif t and t[0] == "property":
                types = [_PLY_TYPES[x] for x in (t[2:4] if t[1] == "list" else t[1:2])]
                elements[-1][2].append((t[-1], [np.dtype(order + x) for x in types]))
    except (IndexError, KeyError, ValueError):
        raise SceneError(f"PLY file {path} has an unsupported header line: {line!r}") from None
    values = {}
    try:
        for name, count, props in elements:
            if all(len(types) == 1 for _, types in props):  # Fixed-size rows: one read.
                dtype = np.dtype([(p, types[0]) for p, types in props])
                rows = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
                values[name] = {p: rows[p] for p, _ in props}
                offset += count * dtype.itemsize
                continue
            columns = {p: [] for p, _ in props}
            for _ in range(count):  # Variable-size rows: walk them.
                for p, types in props:
                    n = np.frombuffer(data, types[0], count=1, offset=offset)[0]
                    offset += types[0].itemsize
                    if len(types) == 2:
                        columns[p].append(np.frombuffer(data, types[1], int(n), offset))
                        offset += int(n) * types[1].itemsize
            values[name] = columns
    except ValueError:
        raise SceneError(f"PLY file {path} is truncated") from None
    vertex = values.get("vertex", {})
    face = values.get("face", {})
    lists = face.get("vertex_indices", face.get("vertex_index"))
    if not all(k in vertex for k in "xyz") or lists is None:
        raise SceneError(f"PLY file {path} has no vertex x, y, z or no face vertex indices")
    faces = [(f[0], f[k], f[k + 1]) for f in lists for k in range(1, len(f) - 1)]
    colors = None
    if all(k in vertex for k in ("red", "green", "blue")):
        colors = np.stack([vertex[k] for k in ("red", "green", "blue")], axis=1)
    return trimesh.Trimesh(
        np.stack([vertex[k] for k in "xyz"], axis=1).astype(np.float64),
        np.asarray(faces, np.int64).reshape(-1, 3),
        vertex_colors=colors,
        process=False,
    )


def read_mesh(path: str | Path) -> MeshData:
    """Reads the triangles of an OBJ, PLY, STL, glTF or GLB file with trimesh.

    Polygons are triangulated; a glTF's node transforms are applied and its y-up frame is
    rotated to Drake's z-up; PLY vertex colours are kept.

    Raises:
        SceneError: missing, empty, corrupt or unsupported file, or one without triangles.
    """
    trimesh = _import_trimesh()
    from trimesh.visual import ColorVisuals

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise SceneError(
            f"mesh file {path} has unsupported extension '{path.suffix}' "
            f"(supported: {', '.join(MESH_SUFFIXES)})"
        )
    if not path.is_file():
        raise SceneError(f"mesh file not found: {path}")
    if path.stat().st_size == 0:
        raise SceneError(f"scene file {path} is empty")
    kind = _KIND[suffix]
    loaded = _load_trimesh(path, kind)
    if isinstance(loaded, trimesh.Scene):
        parts = []
        for node in loaded.graph.nodes_geometry:
            transform, name = loaded.graph[node]
            geometry = loaded.geometry[name]
            if isinstance(geometry, trimesh.Trimesh) and len(geometry.faces):
                parts.append((geometry, transform))
    elif isinstance(loaded, trimesh.Trimesh):
        parts = [(loaded, np.eye(4))]
    else:  # A PointCloud or a Path: no surface.
        raise SceneError(f"{kind} file {path} has no faces (a point cloud or lines is not a scene)")
    if not parts:
        raise SceneError(f"scene file {path} holds no triangles")
    vertex_parts, triangle_parts, count = [], [], 0
    for mesh, transform in parts:
        v = np.asarray(mesh.vertices, np.float64)
        if not np.array_equal(transform, np.eye(4)):
            v = v @ transform[:3, :3].T + transform[:3, 3]
        vertex_parts.append(v)
        triangle_parts.append(np.asarray(mesh.faces, np.int64) + count)
        count += len(v)
    join = (lambda arrays: arrays[0]) if len(parts) == 1 else np.concatenate
    vertices, triangles = check_soup(join(vertex_parts), join(triangle_parts), path)
    normals = None
    if suffix in GLTF_COPY_SUFFIXES:  # One part: a PLY or STL holds one mesh.
        normals = np.asarray(parts[0][0].vertex_normals, np.float64)
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    colors = None
    visual = parts[0][0].visual
    if len(parts) == 1 and isinstance(visual, ColorVisuals) and visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors, np.uint8)[:, :3].copy()
    if suffix in (".gltf", ".glb"):
        vertices = vertices @ R_ZUP_FROM_YUP.T
    return MeshData(vertices, triangles, normals, colors)


# ============================================================================================
# Render copies.


def _corner_has_normal(corner):
    parts = corner.split("/")
    return len(parts) == 3 and parts[2] != ""


def obj_has_materials(path: str | Path) -> bool:
    """Whether an OBJ file names a material library (`mtllib`) that exists beside it (or at
    the absolute path it gives): then Drake renders its materials."""
    return bool(_obj_mtls(path))


def obj_faces_lack_normals(path: str | Path) -> bool:
    """Whether some face of an OBJ has a corner without a normal (Drake refuses such a file)."""
    with open(path, encoding="utf-8", errors="replace") as f:
        return any(
            line.startswith("f ") and not all(map(_corner_has_normal, line.split()[1:]))
            for line in f
        )


def _polygon_normal(points):
    """Newell's normal of a (possibly non-planar) polygon; +z for a degenerate one."""
    n = np.cross(points, np.roll(points, -1, axis=0)).sum(axis=0)
    length = np.linalg.norm(n)
    return n / length if length > 0 else np.array([0.0, 0.0, 1.0])


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _is_png(path) -> bool:
    with open(path, "rb") as f:
        return f.read(len(PNG_SIGNATURE)) == PNG_SIGNATURE


def _map_texture(mtl_path, tokens):
    """The texture path (resolved against the MTL's folder) a `map_*` line's tokens name;
    None for any other line."""
    if len(tokens) > 1 and tokens[0].lower().startswith("map_"):
        return (mtl_path.parent / tokens[-1]).resolve()
    return None


def _mtl_textures(mtl_path):
    """The texture files (resolved, existing) an MTL's `map_*` lines name."""
    textures = (
        _map_texture(mtl_path, line.split())
        for line in mtl_path.read_text(encoding="utf-8", errors="replace").splitlines()
    )
    return [t for t in textures if t is not None and t.is_file()]


def _obj_mtls(path):
    """The material libraries (existing files) an OBJ's `mtllib` lines name."""
    path = Path(path)
    out = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("mtllib "):
                mtl = Path(line.split(None, 1)[1].strip())
                mtl = mtl if mtl.is_absolute() else path.parent / mtl
                if mtl.is_file():
                    out.append(mtl)
    return out


def obj_textures_need_png(path: str | Path) -> bool:
    """Whether an OBJ's materials use a texture that is not a PNG file (by its signature, not
    its name), which Drake cannot render: its render copy converts it (`obj_render_copy`)."""
    return any(not _is_png(t) for mtl in _obj_mtls(path) for t in _mtl_textures(mtl))


def _png_texture(texture, out_dir):
    """`texture` itself if it is a PNG, else a PNG copy of it in `out_dir` (named by its
    content); an image OpenCV cannot read stays as it is (Drake then shows the diffuse
    colour, with its own warning)."""
    if _is_png(texture):
        return texture
    import cv2

    data = Path(texture).read_bytes()
    out = Path(out_dir) / f"{Path(texture).stem}-{hashlib.sha256(data).hexdigest()[:16]}.png"
    if out.is_file():
        return out
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        return texture
    if image.dtype != np.uint8:  # 16-bit or float: Drake reads 8-bit channels.
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        return texture
    write_atomic(out, encoded.tobytes())
    return out


def _absolute_mtl(mtl_path, out_dir, digest):
    """Copies an MTL into `out_dir` with texture paths made absolute (and every texture a
    PNG, `_png_texture`); returns the copy's name."""
    if not mtl_path.is_file():
        return str(mtl_path)
    lines = []
    for line in mtl_path.read_text(encoding="utf-8", errors="replace").splitlines():
        tokens = line.split()
        texture = _map_texture(mtl_path, tokens)
        if texture is not None:
            if texture.is_file():
                texture = _png_texture(texture, out_dir)
            tokens[-1] = str(texture)
            line = " ".join(tokens)
        lines.append(line)
    out = Path(out_dir) / f"{mtl_path.stem}-{digest}.mtl"
    write_atomic(out, ("\n".join(lines) + "\n").encode())
    return out.name


def obj_render_copy(path: str | Path, out: str | Path, shift: npt.ArrayLike | None = None) -> Path:
    """Writes `out`: the OBJ at `path` with a normal on every face and `shift` subtracted from
    its vertices.

    Faces that reference normals keep them; the others get their polygon's (flat) normal. The
    new normals come first in the file, since Drake's loader wants a normal defined before the
    face that uses it; the file's own positive normal indices move past them.
    """
    path, out = Path(path), Path(out)
    shift = np.zeros(3) if shift is None else np.asarray(shift, np.float64)
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    positions, new_normals = [], []
    body: list[str | tuple[str, list[str]]] = []  # Lines; faces as (kind, corners).
    try:
        for line_no, line in enumerate(lines, 1):  # noqa: B007 (read by the except)
            tokens = line.split()
            entry: str | tuple[str, list[str]] = line
            if line.startswith("v "):
                p = np.array([float(t) for t in tokens[1:4]])
                positions.append(p)
                if shift.any():
                    q = p - shift
                    entry = " ".join(
                        ["v", f"{q[0]:.6f}", f"{q[1]:.6f}", f"{q[2]:.6f}"] + tokens[4:]
                    )
            elif line.startswith("mtllib "):
                # Point at the original material file; its textures resolve next to it.
                entry = "mtllib " + _absolute_mtl(
                    path.parent / line.split(None, 1)[1].strip(), out.parent, out.stem
                )
            elif line.startswith("f "):
                corners = tokens[1:]
                if all(map(_corner_has_normal, corners)):
                    entry = ("f", corners)  # Renumbered below.
                else:
                    idx = [int(c.split("/")[0]) for c in corners]
                    idx = [i - 1 if i > 0 else len(positions) + i for i in idx]
                    new_normals.append(_polygon_normal(np.array([positions[i] for i in idx])))
                    vt = [(c.split("/") + [""])[1] for c in corners]
                    entry = (
                        "new",
                        [
                            f"{v}/{t}/{len(new_normals)}"
                            for v, t in zip((c.split("/")[0] for c in corners), vt)
                        ],
                    )
            body.append(entry)
    except (ValueError, IndexError) as e:
        raise SceneError(f"OBJ file {path} is corrupt at line {line_no}: {one_line(e)}") from None
    offset = len(new_normals)

    def renumber(corner):
        v, t, n = corner.split("/")
        n = int(n)
        return f"{v}/{t}/{n + offset if n > 0 else n}"

    text = [
        f"# {path.name} for Drake: normals on every face, vertices shifted by {shift.tolist()}."
    ]
    text += [f"vn {n[0]:.6f} {n[1]:.6f} {n[2]:.6f}" for n in new_normals]
    for entry in body:
        if isinstance(entry, tuple):
            kind, corners = entry
            entry = "f " + " ".join(corners if kind == "new" else map(renumber, corners))
        text.append(entry)
    write_atomic(out, ("\n".join(text) + "\n").encode())
    return out


def mesh_gltf_copy(mesh: MeshData, out: str | Path, shift: npt.ArrayLike | None = None) -> Path:
    """Writes `out` (.gltf + .bin): a z-up mesh (read from a PLY or STL) as glTF (y-up), so
    that Drake renders it where it is, with its vertex colours (unlit: scans bake their
    lighting into the colours)."""
    trimesh = _import_trimesh()

    out = Path(out)
    shift = np.zeros(3) if shift is None else np.asarray(shift, np.float64)
    to_yup = R_ZUP_FROM_YUP.T
    tm = trimesh.Trimesh(
        vertices=(mesh.vertices - shift) @ to_yup.T,
        faces=mesh.triangles,
        vertex_normals=mesh.normals @ to_yup.T,
        process=False,
        vertex_colors=mesh.colors,
    )

    def finish(tree):
        material = {
            "pbrMetallicRoughness": {
                "baseColorFactor": [1.0, 1.0, 1.0, 1.0]
                if mesh.colors is not None
                else [0.7, 0.7, 0.7, 1.0],
                "metallicFactor": 0.0,
                "roughnessFactor": 1.0,
            }
        }
        if mesh.colors is not None:
            material["extensions"] = {"KHR_materials_unlit": {}}
            tree["extensionsUsed"] = ["KHR_materials_unlit"]
        tree["materials"] = [material]
        for m in tree["meshes"]:
            for primitive in m["primitives"]:
                primitive["material"] = 0

    files = trimesh.exchange.gltf.export_gltf(
        trimesh.Scene(tm), include_normals=True, merge_buffers=True, tree_postprocessor=finish
    )
    doc = json.loads(files["model.gltf"])
    (buffer,) = doc["buffers"]
    data = files[buffer["uri"]]
    buffer["uri"] = out.with_suffix(".bin").name  # Named after the copy, not trimesh's default.
    write_atomic(out.with_suffix(".bin"), data)
    write_atomic(out, json.dumps(doc).encode())
    return out


def _split_glb(data, path):
    """Returns (json dict, BIN chunk bytes or None) of a GLB container."""
    if len(data) < 20 or data[:4] != b"glTF":
        raise SceneError(f"GLB file {path} lacks the 'glTF' magic")
    _, _, length = struct.unpack_from("<III", data, 0)
    offset, doc, binary = 12, None, None
    while offset + 8 <= min(length, len(data)):
        chunk_len, chunk_type = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8 : offset + 8 + chunk_len]
        if chunk_type == 0x4E4F534A:  # "JSON"
            doc = json.loads(chunk.decode("utf-8"))
        elif chunk_type == 0x004E4942:  # "BIN\0"
            binary = chunk
        offset += 8 + chunk_len
    if doc is None:
        raise SceneError(f"GLB file {path} has no JSON chunk")
    return doc, binary


def glb_render_copy(path: str | Path, out: str | Path) -> Path:
    """Writes `out` (.gltf, plus one .bin per embedded buffer): the GLB at `path` as glTF, with
    relative buffer and image paths made absolute."""
    path, out = Path(path), Path(out)
    try:
        doc, binary = _split_glb(path.read_bytes(), path)
    except (UnicodeDecodeError, json.JSONDecodeError, struct.error) as e:
        raise SceneError(f"GLB file {path} is corrupt: {one_line(e)}") from None
    for k, buf in enumerate(doc.get("buffers", [])):
        if buf.get("uri") is None:
            name = f"{out.stem}-{k}.bin"
            write_atomic(out.parent / name, binary or b"")
            buf["uri"] = name
        elif not buf["uri"].startswith("data:"):
            buf["uri"] = str((path.parent / buf["uri"]).resolve())
    for image in doc.get("images", []):
        if "uri" in image and not image["uri"].startswith("data:"):
            image["uri"] = str((path.parent / image["uri"]).resolve())
    write_atomic(out, json.dumps(doc).encode())
    return out
