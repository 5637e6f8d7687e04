"""Procedural test scenes beyond Room1: `multiroom`, `corridor_poles` and `office`.

Tooling, not runtime, like `diagrams.room1_generator` (whose mesh builder and painters this
reuses): `python -m diagrams.scene_generators [--out DIR] [--only NAME ...]` writes each scene
into DIR/<name>/ (default: models/, the copies the package ships and `--scene NAME` loads):
`<name>.obj` (one textured material, per-vertex normals), `<name>.mtl`, a 512 px texture atlas
`<name>_atlas.png` and `scene.json` (default start pose, description, object boxes, and for
`multiroom` the room centres). Seeded numpy code: two builds write byte-identical files.

* `multiroom`: 12 x 9.6 x 2.5 m; four 6 x 4 m rooms either side of a 1.6 m corridor, joined
  to it by 0.9 m doorways (and the two north rooms to each other); cabinets, a lamp pole and
  a sofa block per room. Start in the corridor, 1.0 m up, looking along it.
* `corridor_poles`: a 20 x 2.4 x 2.6 m corridor closed by an end wall, with 14 floor-to-ceiling
  poles of 2-4 cm diameter. Start 1 m from the open end, 1.0 m up, looking down the corridor.
* `long_hall` (built on demand, not shipped: `--only long_hall`): a 60 x 3 x 2.6 m hall
  closed at both ends, pilasters along both walls every 2 m, cabinets against the walls and
  poles off the centre line. Start 1 m from the west end, looking along it. Longer than a
  map's scan reaches, it is where the map's window has to follow the robot (`nerf.window`).
* `office`: 8 x 6 x 2.7 m; four desks on 3 cm legs, four tall drafting chairs on 2 cm legs,
  two bookshelves, cardboard boxes (some stacked), a bin. The robot is low (camera 0.5 m above
  the floor, under the desk tops and the chair seats), so desk and chair legs, boxes and
  shelves are its obstacles.

Floors are at z = 0, walls are 10 cm thick boxes (seen from both sides).
"""

import json
import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from diagrams.room1_generator import (
    TextureAtlas,
    _fmt_rows,
    _MeshBuilder,
    _paint_books,
    _paint_brushed,
    _paint_fabric,
    _paint_plain,
    _paint_planks,
    _paint_wall,
)
from nerfcbf_drake.errors import ArgumentParser, cli_main

ATLAS_SIZE = 512  # pixels; one small atlas per scene keeps each scene well under 1 MB.
SEED = 7  # Base seed of every random choice.
GAP = 0.002  # meters between touching parts, so no faces coincide.
WALL = 0.1  # meters; interior wall thickness.
DOOR_WIDTH = 0.9  # meters.
DOOR_HEIGHT = 2.1  # meters.
FORMAT_VERSION = 1
SCENE_NAMES = ("multiroom", "corridor_poles", "office")  # Shipped in models/.
ON_DEMAND_SCENES = ("long_hall",)  # Built where asked for (`--only`), not shipped.
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"

# (name, width px, height px, painter, physical tile size (w, h) in meters).
_REGIONS = [
    ("floor", 256, 256, lambda r, h, w: _paint_planks(r, h, w, [0.6, 0.45, 0.3]), (4.0, 4.0)),
    (
        "wall_a",
        256,
        128,
        lambda r, h, w: _paint_wall(r, h, w, [0.85, 0.8, 0.68], [0.55, 0.42, 0.3], 24),
        (4.0, 2.5),
    ),
    (
        "wall_b",
        256,
        128,
        lambda r, h, w: _paint_wall(r, h, w, [0.72, 0.8, 0.85], [0.3, 0.42, 0.55], 24),
        (4.0, 2.5),
    ),
    (
        "ceiling",
        128,
        128,
        lambda r, h, w: _paint_plain(r, h, w, [0.95, 0.94, 0.9], 0.1),
        (4.0, 4.0),
    ),
    (
        "wood",
        128,
        128,
        lambda r, h, w: _paint_planks(r, h, w, [0.75, 0.55, 0.33], 32, 2.0),
        (1.0, 1.0),
    ),
    ("metal", 64, 128, lambda r, h, w: _paint_brushed(r, h, w, [0.35, 0.35, 0.4]), (0.2, 1.0)),
    ("fabric", 128, 128, lambda r, h, w: _paint_fabric(r, h, w, [0.25, 0.35, 0.6]), (1.0, 1.0)),
    (
        "cardboard",
        128,
        128,
        lambda r, h, w: _paint_plain(r, h, w, [0.7, 0.52, 0.3], 0.35),
        (0.6, 0.6),
    ),
    ("books", 192, 64, _paint_books, (1.0, 0.3)),
]


def _atlas_png(atlas):
    """The atlas image as PNG bytes."""
    ok, data = cv2.imencode(".png", atlas.as_uint8_bgr(), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise RuntimeError("could not encode a texture atlas as PNG")
    return data.tobytes()


# ============================================================================================
# Building blocks.


def _shell(m, lo, hi, walls=("wall_a", "wall_b", "wall_a", "wall_b")):
    """Floor, ceiling and the four outer walls of the box [lo, hi], seen from inside."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    sx, sy, sz = np.subtract(hi, lo)
    ex, ey, ez = np.eye(3)
    m.quad([x0, y0, z0], ex * sx, ey * sy, "floor", "floor")
    m.quad([x0, y1, z1], ex * sx, -ey * sy, "ceiling", "ceiling")
    m.quad([x0, y1, z0], ex * sx, ez * sz, walls[0], "wall_north")
    m.quad([x1, y0, z0], -ex * sx, ez * sz, walls[1], "wall_south")
    m.quad([x1, y1, z0], -ey * sy, ez * sz, walls[2], "wall_east")
    m.quad([x0, y0, z0], ey * sy, ez * sz, walls[3], "wall_west")


def _wall(m, axis, at, start, end, height, doors=(), material="wall_a", obj="walls"):
    """An interior wall along `axis` (0: along x at y = at; 1: along y at x = at) from `start`
    to `end`, with doorways (centres along the wall) DOOR_WIDTH wide and DOOR_HEIGHT tall."""
    cuts = sorted(doors)
    pieces, s = [], start
    for c in cuts:
        pieces.append((s, c - 0.5 * DOOR_WIDTH, 0.0, height))
        pieces.append((c - 0.5 * DOOR_WIDTH, c + 0.5 * DOOR_WIDTH, DOOR_HEIGHT, height))
        s = c + 0.5 * DOOR_WIDTH
    pieces.append((s, end, 0.0, height))
    for a, b, z0, z1 in pieces:
        if b - a <= 1e-6:
            continue
        if axis == 0:
            lo, hi = [a, at - 0.5 * WALL, z0 + GAP], [b, at + 0.5 * WALL, z1 - GAP]
        else:
            lo, hi = [at - 0.5 * WALL, a, z0 + GAP], [at + 0.5 * WALL, b, z1 - GAP]
        m.box(lo, hi, material, obj, skip=("-z",) if z0 == 0.0 else ())


def _pole(m, x, y, radius, z0, z1, obj, material="metal"):
    m.cylinder([x, y, z0], [0, 0, 1], radius, z1 - z0, material, obj, segments=12)


def _cabinet(m, lo, hi, obj):
    m.box(lo, hi, "wood", obj, skip=("-z",))


def _desk(m, x, y, obj, size=(1.4, 0.7), top=0.75, leg=0.03):
    """A desk on four square legs `leg` wide; (x, y) is its min corner."""
    w, d = size
    m.box([x, y, top - 0.03], [x + w, y + d, top], "wood", obj)
    for lx in (x + 0.03, x + w - 0.03 - leg):
        for ly in (y + 0.03, y + d - 0.03 - leg):
            m.box([lx, ly, 0.0], [lx + leg, ly + leg, top - 0.03], "metal", obj, skip=("-z", "+z"))


def _chair(m, cx, cy, yaw, obj, leg=0.02, half=0.22, seat=0.68):
    """A drafting chair: a high seat on four `leg` thick legs and a backrest; faces `yaw`."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    for px in (-half + 0.02, half - 0.02 - leg):
        for py in (-half + 0.02, half - 0.02 - leg):
            p = np.array([cx, cy]) + R @ np.array([px + 0.5 * leg, py + 0.5 * leg])
            m.cylinder(
                [p[0], p[1], 0.0],
                [0, 0, 1],
                0.5 * leg,
                seat - 0.03,
                "metal",
                obj,
                segments=8,
                caps=(False, False),
            )
    pivot = [cx, cy, 0.0]
    m.box(
        [cx - half, cy - half, seat - 0.03],
        [cx + half, cy + half, seat],
        "fabric",
        obj,
        yaw=yaw,
        pivot=pivot,
    )
    m.box(
        [cx - half, cy - half, seat],
        [cx - half + 0.03, cy + half, seat + 0.45],
        "fabric",
        obj,
        yaw=yaw,
        pivot=pivot,
    )


def _shelf(m, lo, hi, obj, boards=5):
    """A bookshelf (open along +y or -y is irrelevant here: all faces are drawn)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    t = 0.02
    m.box([x0, y0, z0], [x0 + t, y1, z1], "wood", obj, skip=("-z",))
    m.box([x1 - t, y0, z0], [x1, y1, z1], "wood", obj, skip=("-z",))
    for k in range(boards):
        z = z0 + k * (z1 - z0 - t) / (boards - 1)
        m.box([x0 + t, y0, z], [x1 - t, y1, z + t], "wood", obj)
        if k < boards - 1:  # A row of books on every board but the top one.
            m.box(
                [x0 + t + GAP, y0 + 0.03, z + t],
                [x1 - t - GAP, y1 - 0.03, z + t + 0.25],
                "books",
                obj,
            )


# ============================================================================================
# The scenes. Each returns (bounds lo, hi, start pose, description, extra sidecar keys).


def _multiroom(m, rng):
    lo, hi = np.array([0.0, -4.0, 0.0]), np.array([12.0, 5.6, 2.5])
    _shell(m, lo, hi)
    z1 = hi[2]
    _wall(m, 0, 1.6, 0.0 + GAP, 12.0 - GAP, z1, doors=(3.0, 9.0), material="wall_b")
    _wall(m, 0, 0.0, 0.0 + GAP, 12.0 - GAP, z1, doors=(3.0, 9.0), material="wall_b")
    _wall(m, 1, 6.0, 1.65, 5.6 - GAP, z1, doors=(3.6,))
    _wall(m, 1, 6.0, -4.0 + GAP, -0.05, z1)
    rooms = {
        "corridor": [1.0, 0.8],
        "room_nw": [3.0, 3.6],
        "room_ne": [9.0, 3.6],
        "room_sw": [3.0, -2.0],
        "room_se": [9.0, -2.0],
    }
    for name, (x0, y0) in (
        ("room_nw", (0.0, 1.65)),
        ("room_ne", (6.05, 1.65)),
        ("room_sw", (0.0, -4.0)),
        ("room_se", (6.05, -4.0)),
    ):
        north = y0 > 0
        # A tall cabinet against the outer wall, a sofa block, a lamp pole in a corner.
        cx = x0 + 0.6 + rng.uniform(0.0, 1.5)
        cy0, cy1 = (5.6 - 0.45, 5.6 - GAP) if north else (-4.0 + GAP, -4.0 + 0.45)
        _cabinet(m, [cx, cy0, 0.0], [cx + 1.0, cy1, 1.9], f"{name}_cabinet")
        sx = x0 + 3.5 + rng.uniform(0.0, 1.0)
        sy = y0 + 1.2 + rng.uniform(0.0, 0.8)
        m.box([sx, sy, 0.0], [sx + 1.2, sy + 0.8, 1.1], "fabric", f"{name}_sofa", skip=("-z",))
        px = x0 + 5.6 if x0 > 1 else x0 + 0.4
        py = y0 + 3.6 if north else y0 + 0.4
        _pole(m, px, py, 0.0125, 0.0, 1.7, f"{name}_lamp")
        m.cylinder(
            [px, py, 1.7],
            [0, 0, 1],
            0.18,
            0.25,
            "fabric",
            f"{name}_lamp",
            radius_top=0.12,
            segments=12,
        )
    start = [1.0, 0.8, 1.0, 0.0]
    description = (
        "Four 6 x 4 m rooms either side of a 12 m corridor, joined by 0.9 m "
        "doorways (diagrams.scene_generators)."
    )
    return lo, hi, start, description, {"rooms": rooms}


def _corridor_poles(m, rng):
    lo, hi = np.array([0.0, -1.2, 0.0]), np.array([20.0, 1.2, 2.6])
    _shell(m, lo, hi, walls=("wall_a", "wall_a", "wall_b", "wall_b"))
    poles, tries = [], 0
    while len(poles) < 14 and tries < 10_000:
        tries += 1
        x, y = rng.uniform(3.0, 18.5), rng.uniform(-0.9, 0.9)
        if all(np.hypot(x - p[0], y - p[1]) > 0.6 for p in poles):
            poles.append([x, y, rng.uniform(0.01, 0.02)])
    poles.sort()
    for k, (x, y, r) in enumerate(poles):
        _pole(m, x, y, r, GAP, hi[2] - GAP, f"pole_{k:02d}")
    start = [1.0, 0.0, 1.0, 0.0]
    description = (
        "A 20 m corridor, 2.4 m wide, closed by an end wall at x = 20 m, with 14 "
        "floor-to-ceiling poles of 2-4 cm diameter (diagrams.scene_generators)."
    )
    extra = {
        "poles": [{"x": round(x, 6), "y": round(y, 6), "radius": round(r, 6)} for x, y, r in poles]
    }
    return lo, hi, start, description, extra


def _long_hall(m, rng):
    lo, hi = np.array([0.0, -1.5, 0.0]), np.array([60.0, 1.5, 2.6])
    _shell(m, lo, hi, walls=("wall_a", "wall_b", "wall_a", "wall_b"))
    # Pilasters (0.3 m wide, 0.2 m deep) along both walls, alternating, every 2 m: structure
    # that pins the pose along the hall, where its flat walls alone would not.
    for k, x in enumerate(np.arange(2.0, 59.0, 2.0)):
        y0, y1 = (lo[1] + GAP, lo[1] + 0.2) if k % 2 else (hi[1] - 0.2, hi[1] - GAP)
        _cabinet(m, [x - 0.15, y0, GAP], [x + 0.15, y1, hi[2] - GAP], f"pilaster_{k:02d}")
    for k, x in enumerate(np.arange(5.0, 58.0, 7.0) + rng.uniform(-0.5, 0.5, 8)):
        side = 1 if k % 2 else -1
        y_in, y_wall = side * 0.9, side * (1.5 - 0.2 - GAP)
        _cabinet(
            m,
            [x, min(y_in, y_wall), GAP],
            [x + 0.8, max(y_in, y_wall), rng.uniform(0.8, 1.8)],
            f"cabinet_{k:02d}",
        )
    poles = []
    for k, x in enumerate(np.arange(9.0, 58.0, 6.0) + rng.uniform(-0.5, 0.5, 9)):
        y = (1 if k % 2 else -1) * rng.uniform(0.6, 0.9)
        _pole(m, x, y, 0.03, GAP, hi[2] - GAP, f"pole_{k:02d}")
        poles.append([x, y])
    start = [1.0, 0.0, 1.0, 0.0]
    description = (
        "A 60 m hall, 3 m wide and 2.6 m high, closed at both ends; pilasters "
        "every 2 m, cabinets against the walls, 6 cm poles off the centre line "
        "(diagrams.scene_generators, built on demand)."
    )
    return (
        lo,
        hi,
        start,
        description,
        {"poles": [{"x": round(float(x), 6), "y": round(float(y), 6)} for x, y in poles]},
    )


def _office(m, rng):
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([8.0, 6.0, 2.7])
    _shell(m, lo, hi)
    for k, (x, y) in enumerate(((2.5, 1.0), (4.6, 1.0), (2.5, 4.0), (4.6, 4.0))):
        _desk(m, x, y, f"desk_{k}")
        cy = y - 0.45 if y < 3 else y + 0.7 + 0.45
        _chair(
            m,
            x + 0.7 + rng.uniform(-0.2, 0.2),
            cy,
            np.pi / 2 if y < 3 else -np.pi / 2,
            f"chair_{k}",
        )
    _shelf(m, [7.6, 1.0, 0.0], [7.6 + 0.35, 2.0, 1.9], "shelf_0")
    _shelf(m, [3.0, 6.0 - 0.37, 0.0], [4.0, 6.0 - GAP, 1.9], "shelf_1")
    boxes = [
        ((6.3, 4.6), (0.5, 0.4, 0.6)),
        ((6.9, 4.7), (0.6, 0.5, 0.45)),
        ((6.4, 0.3), (0.4, 0.4, 0.3)),
        ((1.4, 5.2), (0.5, 0.5, 0.55)),
        ((0.3, 0.4), (0.45, 0.6, 0.7)),
    ]
    for k, ((x, y), (w, d, h)) in enumerate(boxes):
        m.box([x, y, 0.0], [x + w, y + d, h], "cardboard", f"box_{k}", skip=("-z",))
        if k in (1, 3):  # Stacked: a smaller box on top, turned a little.
            m.box(
                [x + 0.05, y + 0.05, h],
                [x + w - 0.1, y + d - 0.1, h + 0.3],
                "cardboard",
                f"box_{k}",
                yaw=rng.uniform(-0.3, 0.3),
            )
    m.cylinder(
        [7.5, 5.5, 0.0], [0, 0, 1], 0.15, 0.6, "metal", "bin", segments=16, caps=(False, False)
    )
    start = [1.0, 3.0, 0.5, 0.0]
    description = (
        "A cluttered 8 x 6 m office for a low robot (camera 0.5 m up, under the "
        "desk tops and chair seats): desks on 3 cm legs, drafting chairs on 2 cm "
        "legs, bookshelves, boxes, a bin "
        "(diagrams.scene_generators)."
    )
    return lo, hi, start, description, {}


_BUILDERS = {
    "multiroom": _multiroom,
    "corridor_poles": _corridor_poles,
    "office": _office,
    "long_hall": _long_hall,
}


def _obj_text(name, m):
    positions, uvs = np.vstack(m.positions), np.vstack(m.uvs)
    normals, faces = np.vstack(m.normals), np.vstack(m.faces) + 1
    return (
        "\n".join(
            [
                f"# {name}: generated by diagrams.scene_generators (deterministic; do not edit).",
                f"# {len(positions)} vertices, {len(faces)} triangles.",
                f"mtllib {name}.mtl",
                f"o {name}",
                _fmt_rows("v %.5f %.5f %.5f", positions),
                _fmt_rows("vt %.5f %.5f", uvs),
                _fmt_rows("vn %.4f %.4f %.4f", normals),
                f"usemtl {name}",
                "s off",
                "\n".join(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in faces),
            ]
        )
        + "\n"
    )


def _mtl_text(name):
    return (
        f"# {name} material (generated).\nnewmtl {name}\nKa 0.000 0.000 0.000\n"
        "Kd 1.000 1.000 1.000\nKs 0.000 0.000 0.000\nd 1.0\nillum 1\n"
        f"map_Kd {name}_atlas.png\n"
    )


def build_scene(name, out_dir=MODELS_DIR):
    """Writes scene `name` (one of SCENE_NAMES or ON_DEMAND_SCENES) into out_dir/name/;
    returns its OBJ path."""
    names = SCENE_NAMES + ON_DEMAND_SCENES
    if name not in _BUILDERS:
        raise ValueError(f"unknown scene '{name}' (choose from {', '.join(names)})")
    index = names.index(name)
    atlas = TextureAtlas(_REGIONS, ATLAS_SIZE, SEED + index)
    m = _MeshBuilder(atlas)
    lo, hi, start, description, extra = _BUILDERS[name](m, np.random.default_rng([SEED, index]))
    objects = {
        k: {"min": [round(float(v), 5) for v in a], "max": [round(float(v), 5) for v in b]}
        for k, (a, b) in sorted(m.objects.items())
    }
    doc = {
        "format_version": FORMAT_VERSION,
        "name": name,
        "mesh": f"{name}.obj",
        "description": description,
        "bounds": {"min": lo.tolist(), "max": hi.tolist()},
        "start_pose": [float(v) for v in start],
        "start_pose_note": "x, y, z (m), yaw (rad); z is the robot camera's height.",
        "objects": objects,
        **extra,
    }
    directory = Path(out_dir) / name
    directory.mkdir(parents=True, exist_ok=True)
    contents = {
        f"{name}_atlas.png": _atlas_png(atlas),
        f"{name}.mtl": _mtl_text(name).encode(),
        "scene.json": (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode(),
        f"{name}.obj": _obj_text(name, m).encode(),
    }  # Last: marks a complete build.
    for filename, data in contents.items():
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{filename}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, directory / filename)
    return directory / f"{name}.obj"


@cli_main
def main(argv=None):
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=MODELS_DIR,
        help="parent directory of the scene folders (default: %(default)s)",
    )
    parser.add_argument(
        "--only",
        action="append",
        choices=SCENE_NAMES + ON_DEMAND_SCENES,
        help="build only this scene (repeatable; the on-demand "
        f"{', '.join(ON_DEMAND_SCENES)} only so)",
    )
    args = parser.parse_args(argv)
    from nerfcbf_drake.scenes.scene import load_scene

    for name in args.only or SCENE_NAMES:
        obj = build_scene(name, args.out)
        scene = load_scene(obj)
        size = sum(p.stat().st_size for p in obj.parent.iterdir()) / 1e6
        lo, hi = scene.bounds
        print(
            f"{name}: {len(scene.triangles)} triangles, {size:.2f} MB, bounds "
            f"{lo.round(3).tolist()} .. {hi.round(3).tolist()} m -> {obj.parent}"
        )


if __name__ == "__main__":
    sys.exit(main())
