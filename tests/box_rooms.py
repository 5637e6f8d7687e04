"""Small analytic box rooms written as OBJ files, for the tests of the map and the scenes.

A room is an inward-facing box (floor, walls, ceiling) plus axis-aligned boxes for furniture
and optional thin posts. Each part gets its own flat colour through an MTL file, so colour
tracking has something to lock on to. Faces carry `vn` normals and are wound counter-clockwise
as seen from the visible side (Drake's VTK renderer draws them black otherwise).
"""

from pathlib import Path

import numpy as np

# Box faces as (axis, side): the outward normal of the face is side * e_axis.
_FACES = [(0, -1), (0, 1), (1, -1), (1, 1), (2, -1), (2, 1)]


def _box_quads(lo, hi, inward):
    """The six faces of an axis-aligned box as (4 corners CCW from the visible side, normal)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    quads = []
    for axis, side in _FACES:
        u, v = [a for a in range(3) if a != axis]
        value = hi[axis] if side > 0 else lo[axis]
        corners = []
        for cu, cv in [(0, 0), (1, 0), (1, 1), (0, 1)]:
            p = np.empty(3)
            p[axis] = value
            p[u] = hi[u] if cu else lo[u]
            p[v] = hi[v] if cv else lo[v]
            corners.append(p)
        normal = np.zeros(3)
        normal[axis] = -side if inward else side
        # Order the corners so that their winding matches the visible normal.
        c = np.array(corners)
        if np.dot(np.cross(c[1] - c[0], c[2] - c[0]), normal) < 0:
            c = c[::-1]
        quads.append((c, normal))
    return quads


def write_box_room_obj(
    directory, room_lo=(-2.0, -1.5, 0.0), room_hi=(2.0, 1.5, 2.5), boxes=None, name="box_room"
):
    """Writes a box room with furniture boxes to `directory/name.obj` (+ .mtl).

    Args:
        directory: output folder (created if missing).
        room_lo, room_hi: room corners in meters.
        boxes: list of (lo, hi, rgb) furniture boxes; rgb in [0, 1]. Default: a table-sized
            block, a tall shelf and a thin 4 cm post.
        name: file stem.

    Returns:
        Path of the OBJ file.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if boxes is None:
        boxes = [
            ((0.8, -0.6, 0.0), (1.4, 0.2, 0.75), (0.8, 0.3, 0.2)),
            ((-1.9, 0.6, 0.0), (-1.4, 1.4, 1.8), (0.2, 0.5, 0.8)),
            ((0.0, 0.9, 0.0), (0.04, 0.94, 1.6), (0.9, 0.9, 0.1)),
        ]
    # The room shell: one colour per face so that each wall is distinguishable.
    face_colors = [
        (0.85, 0.4, 0.4),
        (0.4, 0.85, 0.4),
        (0.4, 0.4, 0.85),
        (0.85, 0.85, 0.4),
        (0.55, 0.45, 0.35),
        (0.9, 0.9, 0.9),
    ]
    parts = [(q, face_colors[i]) for i, q in enumerate(_box_quads(room_lo, room_hi, True))]
    for lo, hi, rgb in boxes:
        parts += [(q, rgb) for q in _box_quads(lo, hi, False)]

    mtl_lines, obj_lines = [], [f"mtllib {name}.mtl"]
    vertex_count = 0
    for index, ((corners, normal), rgb) in enumerate(parts):
        mtl_lines += [
            f"newmtl m{index}",
            "Ka 0 0 0",
            f"Kd {rgb[0]} {rgb[1]} {rgb[2]}",
            "Ks 0 0 0",
            "d 1",
            "",
        ]
        obj_lines.append(f"usemtl m{index}")
        for p in corners:
            obj_lines.append(f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}")
        obj_lines.append(f"vn {normal[0]:.1f} {normal[1]:.1f} {normal[2]:.1f}")
        a = vertex_count + 1
        n = index + 1
        obj_lines.append(f"f {a}//{n} {a + 1}//{n} {a + 2}//{n}")
        obj_lines.append(f"f {a}//{n} {a + 2}//{n} {a + 3}//{n}")
        vertex_count += 4
    (directory / f"{name}.mtl").write_text("\n".join(mtl_lines))
    path = directory / f"{name}.obj"
    path.write_text("\n".join(obj_lines) + "\n")
    return path


_SMALL_MAP_CACHE = {}


def small_box_scene():
    """The default box room written to a private temp folder, loaded as a Scene (cached)."""
    if "scene" not in _SMALL_MAP_CACHE:
        import tempfile

        from nerfcbf_drake.scenes.scene import load_scene

        directory = tempfile.mkdtemp(prefix="nerfcbf_box_room_")
        _SMALL_MAP_CACHE["scene"] = load_scene(write_box_room_obj(directory))
    return _SMALL_MAP_CACHE["scene"]


def small_box_map(iterations=40, storage="dense"):
    """A quickly trained map of `small_box_scene()` (a few seconds; cached per process), on a
    dense grid or on sparse blocks (`storage`, `BuildConfig.storage`).

    Scanned at the CBF resolution on a coarse grid of viewpoints: good enough for tests of
    the renderers, tracking and I/O, not a measure of the shipped map's accuracy.
    """
    key = ("map", iterations, storage)
    if key not in _SMALL_MAP_CACHE:
        from nerfcbf_drake.nerf.build import BuildConfig, build_map
        from nerfcbf_drake.nerf.scan import ScanConfig

        config = BuildConfig(
            minutes=2.0,
            max_iterations=iterations,
            eval_every=10**6,
            n_heldout=4,
            scan=ScanConfig(spacing=0.6, n_yaws=6, width=120, height=68, fx=60.0),
            # 100 views: the marginal rank (the largest score); the
            # calibration-conditional one needs more views than that at
            # delta = 1 % and would certify nothing (an infinite margin).
            calibration_views=100,
            coverage_views=0,
            margin_confidence=0.0,
            storage=storage,
        )
        _SMALL_MAP_CACHE[key] = build_map(small_box_scene(), config, progress=False)
    return _SMALL_MAP_CACHE[key]
