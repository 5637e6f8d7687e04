"""Deterministic procedural stand-in for Replica's room1 (a furnished living room).

Tooling, not runtime: `python -m diagrams.build_room1_scene` runs it to write the copy the
package ships (models/room1/); the library only loads that copy (`scene.load_scene()`).

The real Replica mesh cannot be downloaded here, so this module builds a room with the same
extents, (-5.403, -3.039, -1.408) to (1.244, 2.689, 1.345) m, z up, floor at z = -1.408, and
the same kind of content: sofa, two armchairs, coffee and side tables, a shelving unit full of
books, a standing lamp with a thin pole, a dining table and chairs with thin legs, plants,
pictures, a door and a window wall with curtains.

Output (`build_room1(out_dir)`): `room1.obj` (one material, per-vertex normals, CCW winding
seen from the visible side), `room1.mtl`, `room1_atlas.png` (one procedurally painted texture
atlas) and `scene.json` (the default start pose and object boxes). Everything comes from
seeded numpy code, so two builds write byte-identical files.

The start pose faces the north wall (y = 2.689) from 2.5 m away, 1.0 m above the floor, with
nothing but that wall (and the floor below it, which a 59 degree vertical field of view at
1.0 m height cannot avoid) in the camera's view cone.
"""

import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOM_MIN = np.array([-5.403, -3.039, -1.408])  # meters; Replica room1's bounding box.
ROOM_MAX = np.array([1.244, 2.689, 1.345])  # meters.
FLOOR_Z = float(ROOM_MIN[2])  # meters.
CEILING_Z = float(ROOM_MAX[2])  # meters.

CAMERA_HEIGHT = 1.0  # meters above the floor.
START_WALL_DISTANCE = 2.5  # meters from the camera to the north wall.
START_POSE = np.array(
    [
        0.5 * (ROOM_MIN[0] + ROOM_MAX[0]),  # Centred on the north wall.
        ROOM_MAX[1] - START_WALL_DISTANCE,
        FLOOR_Z + CAMERA_HEIGHT,
        0.5 * np.pi,  # Facing +y, perpendicular to the north wall.
    ]
)
VIEW_HALF_ANGLE_H = np.deg2rad(45.0)  # radians; half the camera's horizontal field of view.
VIEW_CONE_MARGIN = 0.15  # meters of extra clearance kept around the start view cone.
# Objects allowed in the start view: the north wall and what lies flat on it or the floor.
START_VIEW_ALLOWED = (
    "floor",
    "ceiling",
    "wall_north",
    "wall_east",
    "wall_west",
    "wall_south",
    "baseboards",
    "socket",
    "picture_0",
    "picture_1",
)

LAMP_POLE_RADIUS = 0.0125  # meters; a 2.5 cm pole, thinner than a CBF-camera pixel at 3 m.
LAMP_POSITION = (0.85, -2.6)  # meters; x, y of the standing lamp's pole axis.
THIN_LEG = 0.03  # meters; side of the dining table's and chairs' square legs.

ATLAS_SIZE = 2048  # pixels; the texture atlas is square.
ROOM_TEXEL_DENSITY = 120.0  # texels per meter on walls and floor.
SEED = 1  # Base seed of every random choice in the build.
PNG_COMPRESSION = 6  # zlib level for the atlas; 9 saves ~5 % but takes seconds longer.

OBJ_NAME = "room1.obj"
MTL_NAME = "room1.mtl"
ATLAS_NAME = "room1_atlas.png"
SCENE_JSON = "scene.json"
MATERIAL_NAME = "room1"
FORMAT_VERSION = 1


# ============================================================================================
# Texture atlas.


def _smoothstep(t):
    return t * t * (3.0 - 2.0 * t)


def _value_noise(rng, height, width, cells_y, cells_x):
    """Smooth noise in [0, 1]: a random lattice interpolated with smoothstep weights."""
    lattice = rng.random((cells_y + 1, cells_x + 1))
    y = np.linspace(0.0, cells_y, height, endpoint=False)
    x = np.linspace(0.0, cells_x, width, endpoint=False)
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    fy, fx = _smoothstep(y - y0)[:, None], _smoothstep(x - x0)[None, :]
    top = lattice[y0][:, x0] * (1 - fx) + lattice[y0][:, x0 + 1] * fx
    bottom = lattice[y0 + 1][:, x0] * (1 - fx) + lattice[y0 + 1][:, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _fbm(rng, height, width, base_cells=4, octaves=4, gain=0.5):
    """Fractal noise in about [0, 1]: octaves of value noise, each twice as fine."""
    total, weight, norm = np.zeros((height, width)), 1.0, 0.0
    aspect = width / height
    for octave in range(octaves):
        cy = base_cells * 2**octave
        cx = max(1, int(round(cy * aspect)))
        total += weight * _value_noise(rng, height, width, cy, cx)
        norm += weight
        weight *= gain
    return total / norm


def _tint(gray, color):
    """A gray image (h, w) in [0, 1] times an RGB colour in [0, 1] -> (h, w, 3)."""
    return gray[:, :, None] * np.asarray(color, dtype=np.float64)[None, None, :]


def _paint_wall(rng, h, w, base, accent, cell_px=40):
    """Wallpaper: soft stripes, a jittered dot motif and large-scale mottling.

    The motif's dots are jittered in position, size and tone so that no two stretches of wall
    look alike: a strictly periodic pattern would make image alignment ambiguous.
    """
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    mottle = _fbm(rng, h, w, base_cells=3, octaves=5)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * xx / 24.0)
    cy, cx = (yy // cell_px).astype(int), (xx // cell_px).astype(int)
    shape = (int(cy.max()) + 1, int(cx.max()) + 1)
    centre_y = (np.arange(shape[0])[:, None] + 0.2 + 0.6 * rng.random(shape)) * cell_px
    centre_x = (np.arange(shape[1])[None, :] + 0.2 + 0.6 * rng.random(shape)) * cell_px
    radius = (0.08 + 0.14 * rng.random(shape)) * cell_px
    tone = 0.4 + 0.6 * rng.random(shape)
    r2 = (yy - centre_y[cy, cx]) ** 2 + (xx - centre_x[cy, cx]) ** 2
    motif = np.clip(1.5 - np.sqrt(r2) / radius[cy, cx], 0.0, 1.0) * tone[cy, cx]
    mix = 0.2 * stripes + 0.7 * motif
    img = _tint(1.0 - mix, base) + _tint(mix, accent)
    return img * (0.7 + 0.5 * mottle)[:, :, None]


def _paint_planks(rng, h, w, base, plank_px=18, grain_px=3.0):
    """Wooden planks along x: per-plank tone, wavy grain, dark seams."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    row = (yy // plank_px).astype(int)
    n_rows = int(row.max()) + 1
    tone = 0.75 + 0.35 * rng.random(n_rows)
    shift = rng.integers(0, w, n_rows)
    length = rng.integers(w // 5, w // 2, n_rows)
    warp = _fbm(rng, h, w, base_cells=2, octaves=3) * 20.0
    grain = 0.5 + 0.5 * np.sin((yy + warp) * 2 * np.pi / grain_px / 2.0 + xx * 0.01)
    knots = _fbm(rng, h, w, base_cells=8, octaves=2)
    shade = tone[row] * (0.85 + 0.15 * grain) * (0.8 + 0.3 * knots)
    seam = ((yy % plank_px) < 1.0) | (((xx + shift[row]) % length[row]) < 1.5)
    shade = np.where(seam, 0.35, shade)
    return _tint(shade, base)


def _paint_fabric(rng, h, w, base, weave_px=2):
    """Woven fabric: a fine checker weave over cloudy colour variation."""
    yy, xx = np.mgrid[0:h, 0:w]
    weave = (((yy // weave_px) + (xx // weave_px)) % 2).astype(np.float64)
    cloud = _fbm(rng, h, w, base_cells=3, octaves=4)
    return _tint((0.75 + 0.12 * weave) * (0.7 + 0.5 * cloud), base)


def _paint_painting(rng, h, w):
    """Abstract art: a colour gradient overlaid by bold discs and rectangles."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    c0, c1 = rng.random(3), rng.random(3)
    t = (yy / h)[:, :, None]
    img = c0 * (1 - t) + c1 * t
    for _ in range(14):
        color = rng.random(3)
        if rng.random() < 0.5:
            cy, cx, r = rng.random() * h, rng.random() * w, (0.05 + 0.2 * rng.random()) * h
            mask = (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
        else:
            y0, x0 = rng.random() * h, rng.random() * w
            mask = (
                (yy > y0)
                & (yy < y0 + rng.random() * h * 0.4)
                & (xx > x0)
                & (xx < x0 + rng.random() * w * 0.4)
            )
        img[mask] = color
    return img * (0.85 + 0.15 * _fbm(rng, h, w, 6, 3))[:, :, None]


def _paint_books(rng, h, w):
    """Book spines: vertical strips of distinct hues with title bands."""
    img = np.zeros((h, w, 3))
    x = 0
    while x < w:
        width = int(rng.integers(6, 20))
        color = 0.2 + 0.75 * rng.random(3)
        img[:, x : x + width] = color
        for _ in range(int(rng.integers(1, 4))):
            y0 = int(rng.integers(0, h - 8))
            img[y0 : y0 + int(rng.integers(3, 8)), x + 1 : x + width - 1] = rng.random(3)
        img[:, x : x + 1] *= 0.4  # Dark gap between books.
        x += width
    return img * (0.85 + 0.2 * _fbm(rng, h, w, 8, 2))[:, :, None]


def _paint_sky(rng, h, w):
    """The view through the window: sky with clouds over a band of trees."""
    yy = np.mgrid[0:h, 0:w][0].astype(np.float64) / h
    sky = (
        np.array([0.45, 0.65, 0.95]) * (1 - yy[:, :, None])
        + np.array([0.8, 0.9, 1.0]) * (yy[:, :, None])
    )
    clouds = np.clip((_fbm(rng, h, w, 3, 5) - 0.5) * 3.0, 0.0, 1.0)[:, :, None]
    img = sky * (1 - clouds) + clouds
    canopy = 0.62 + 0.12 * _fbm(rng, 1, w, 1, 5)[0]  # Tree line height, per column.
    trees = yy > canopy[None, :]
    leaves = _tint(0.3 + 0.5 * _fbm(rng, h, w, 12, 3), [0.2, 0.5, 0.15])
    img[trees] = leaves[trees]
    return img


def _paint_leaf(rng, h, w):
    """Foliage: mottled greens with a vein pattern."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    veins = np.abs(np.sin(xx * 0.35 + 3.0 * np.sin(yy * 0.05)))
    cloud = _fbm(rng, h, w, 4, 4)
    return _tint(0.45 + 0.4 * cloud + 0.15 * veins, [0.25, 0.6, 0.2])


def _paint_rug(rng, h, w):
    """A patterned rug: border bands, a diamond lattice and a worn look."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = xx / w, yy / h
    edge = np.minimum(np.minimum(u, 1 - u), np.minimum(v, 1 - v))
    diamond = (np.abs(((xx + yy) % 64) - 32) + np.abs(((xx - yy) % 64) - 32)) < 24
    img = np.where(diamond[:, :, None], [0.75, 0.55, 0.2], [0.55, 0.12, 0.12])
    img = np.where((edge < 0.06)[:, :, None], [0.15, 0.2, 0.45], img)
    img = np.where(((edge > 0.08) & (edge < 0.1))[:, :, None], [0.9, 0.85, 0.7], img)
    return img * (0.75 + 0.35 * _fbm(rng, h, w, 6, 4))[:, :, None]


def _paint_plain(rng, h, w, base, amount=0.2):
    """A plain colour with a little mottling."""
    return _tint(1.0 + amount * (_fbm(rng, h, w, 4, 4) - 0.5), base)


def _paint_brushed(rng, h, w, base):
    """Brushed metal: horizontal streaks."""
    streak = _fbm(rng, h, 1, 16, 4)[:, 0]
    return _tint(np.broadcast_to(0.7 + 0.4 * streak[:, None], (h, w)), base)


def _room_px(meters):
    return int(round(meters * ROOM_TEXEL_DENSITY))


_SIZE = ROOM_MAX - ROOM_MIN  # meters.

# Atlas regions: (name, width px, height px, painter, physical tile size (w, h) in meters).
# The tile size sets how many meters one region spans on a face (see `TextureAtlas.uv`).
_REGIONS = [
    (
        "wall_north",
        _room_px(_SIZE[0]),
        _room_px(_SIZE[2]),
        lambda r, h, w: _paint_wall(r, h, w, [0.85, 0.8, 0.68], [0.55, 0.42, 0.3]),
        (_SIZE[0], _SIZE[2]),
    ),
    (
        "wall_south",
        _room_px(_SIZE[0]),
        _room_px(_SIZE[2]),
        lambda r, h, w: _paint_wall(r, h, w, [0.72, 0.8, 0.85], [0.3, 0.42, 0.55]),
        (_SIZE[0], _SIZE[2]),
    ),
    (
        "floor",
        _room_px(_SIZE[0]),
        _room_px(_SIZE[1]),
        lambda r, h, w: _paint_planks(r, h, w, [0.62, 0.42, 0.25]),
        (_SIZE[0], _SIZE[1]),
    ),
    (
        "wall_east",
        _room_px(_SIZE[1]),
        _room_px(_SIZE[2]),
        lambda r, h, w: _paint_wall(r, h, w, [0.8, 0.85, 0.72], [0.4, 0.52, 0.3]),
        (_SIZE[1], _SIZE[2]),
    ),
    (
        "wall_west",
        _room_px(_SIZE[1]),
        _room_px(_SIZE[2]),
        lambda r, h, w: _paint_wall(r, h, w, [0.88, 0.78, 0.78], [0.55, 0.3, 0.35]),
        (_SIZE[1], _SIZE[2]),
    ),
    (
        "ceiling",
        _room_px(_SIZE[0]) // 2,
        _room_px(_SIZE[1]) // 2,
        lambda r, h, w: _paint_plain(r, h, w, [0.95, 0.94, 0.9], 0.08),
        (_SIZE[0], _SIZE[1]),
    ),
    ("rug", 384, 256, _paint_rug, (3.0, 2.0)),
    (
        "sofa_fabric",
        256,
        256,
        lambda r, h, w: _paint_fabric(r, h, w, [0.25, 0.35, 0.6]),
        (1.0, 1.0),
    ),
    (
        "armchair_fabric",
        256,
        256,
        lambda r, h, w: _paint_fabric(r, h, w, [0.7, 0.35, 0.2]),
        (1.0, 1.0),
    ),
    (
        "pillow_fabric",
        128,
        128,
        lambda r, h, w: _paint_fabric(r, h, w, [0.9, 0.75, 0.2], 3),
        (0.5, 0.5),
    ),
    (
        "oak",
        256,
        256,
        lambda r, h, w: _paint_planks(r, h, w, [0.75, 0.55, 0.33], 64, 2.0),
        (1.0, 1.0),
    ),
    (
        "walnut",
        256,
        256,
        lambda r, h, w: _paint_planks(r, h, w, [0.45, 0.28, 0.17], 64, 2.0),
        (1.0, 1.0),
    ),
    (
        "white_paint",
        128,
        128,
        lambda r, h, w: _paint_plain(r, h, w, [0.92, 0.92, 0.9], 0.06),
        (1.0, 1.0),
    ),
    (
        "black_metal",
        64,
        128,
        lambda r, h, w: _paint_brushed(r, h, w, [0.18, 0.18, 0.2]),
        (0.2, 1.0),
    ),
    ("brass", 64, 128, lambda r, h, w: _paint_brushed(r, h, w, [0.8, 0.65, 0.3]), (0.2, 1.0)),
    (
        "lampshade",
        256,
        128,
        lambda r, h, w: _paint_fabric(r, h, w, [0.95, 0.88, 0.7], 2),
        (1.5, 0.4),
    ),
    ("books", 512, 128, _paint_books, (1.6, 0.32)),
    ("leaf", 128, 128, _paint_leaf, (0.5, 0.5)),
    (
        "terracotta",
        128,
        128,
        lambda r, h, w: _paint_plain(r, h, w, [0.72, 0.38, 0.25], 0.25),
        (1.2, 0.5),
    ),
    (
        "ceramic_blue",
        128,
        64,
        lambda r, h, w: _paint_plain(r, h, w, [0.2, 0.35, 0.7], 0.2),
        (0.6, 0.3),
    ),
    ("soil", 64, 64, lambda r, h, w: _paint_plain(r, h, w, [0.25, 0.17, 0.1], 0.5), (0.5, 0.5)),
    ("sky", 320, 224, _paint_sky, (1.8, 1.4)),
    (
        "door",
        128,
        256,
        lambda r, h, w: _paint_planks(r, h, w, [0.85, 0.82, 0.75], 256, 3.0),
        (0.85, 2.05),
    ),
    ("curtain", 128, 256, lambda r, h, w: _paint_fabric(r, h, w, [0.55, 0.2, 0.3], 2), (0.5, 2.5)),
] + [(f"painting_{i}", 256, 192, _paint_painting, (1.0, 0.75)) for i in range(6)]


class TextureAtlas:
    """Packs painted regions into one square image (row by row, tallest first).

    Args:
        regions: (name, width px, height px, painter(rng, h, w) -> (h, w, 3), tile size m).
        size: side of the square atlas in pixels.
        seed: base seed of the painters and of the UV sub-windows.
    """

    def __init__(self, regions=None, size=ATLAS_SIZE, seed=SEED):
        regions = _REGIONS if regions is None else regions
        self.size, self.seed = size, seed
        self.image = np.zeros((size, size, 3), dtype=np.float64)
        self.rects = {}  # name -> (x0, y0, w, h) in pixels, y down.
        self.tiles = {}  # name -> physical tile size in meters.
        order = sorted(range(len(regions)), key=lambda i: (-regions[i][2], i))
        x, y, row_h = 0, 0, 0
        for index in order:
            name, w, h, painter, tile = regions[index]
            if x + w > size:
                x, y, row_h = 0, y + row_h, 0
            if y + h > size:
                raise RuntimeError(f"texture atlas overflow at region {name}")
            rng = np.random.default_rng([seed, index])
            self.image[y : y + h, x : x + w] = painter(rng, h, w)
            self.rects[name] = (x, y, w, h)
            self.tiles[name] = tile
            x, row_h = x + w, max(row_h, h)

    def uv(self, name, s, t, face_w, face_h, key=0):
        """Atlas UVs for face coordinates (s, t) in meters on a face of size face_w x face_h.

        The face covers the part of the region that matches its physical size (so texture
        scale is consistent across objects); a face larger than the tile is squeezed into it.
        `key` picks a different sub-window for different faces of the same material.
        """
        x0, y0, w, h = self.rects[name]
        tile_w, tile_h = self.tiles[name]
        span_u = min(1.0, face_w / tile_w)
        span_v = min(1.0, face_h / tile_h)
        rng = np.random.default_rng([self.seed, 7919, key])
        off_u, off_v = rng.random() * (1.0 - span_u), rng.random() * (1.0 - span_v)
        # Half a texel inset keeps bilinear filtering inside the region.
        inset_u, inset_v = 0.5 / w, 0.5 / h
        fu = inset_u + (off_u + span_u * np.asarray(s) / max(face_w, 1e-9)) * (1 - 2 * inset_u)
        fv = inset_v + (off_v + span_v * np.asarray(t) / max(face_h, 1e-9)) * (1 - 2 * inset_v)
        u = (x0 + fu * w) / self.size
        v = 1.0 - (y0 + (1.0 - fv) * h) / self.size  # OBJ's v runs up; image rows run down.
        return np.stack([u, v], axis=-1)

    def as_uint8_bgr(self):
        rgb = np.clip(np.round(self.image * 255.0), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(rgb[:, :, ::-1])


# ============================================================================================
# Geometry.


def _rot_z(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _unit(v):
    return v / np.linalg.norm(v)


class _MeshBuilder:
    """Accumulates textured triangles; each vertex carries its own position, UV and normal."""

    def __init__(self, atlas):
        self.atlas = atlas
        self.positions, self.uvs, self.normals, self.faces = [], [], [], []
        self.count = 0
        self.objects = {}  # name -> [min xyz, max xyz] of its vertices.
        self._key = 0

    def _next_key(self):
        self._key += 1
        return self._key

    def add(self, positions, uvs, normals, faces, obj):
        positions = np.asarray(positions, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        # Drop zero-area triangles (sphere poles): they add nothing and confuse normals.
        p = positions[faces]
        area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        faces = faces[area2 > 1e-12]
        self.positions.append(positions)
        self.uvs.append(np.asarray(uvs, dtype=np.float64))
        self.normals.append(np.asarray(normals, dtype=np.float64))
        self.faces.append(faces + self.count)
        self.count += len(positions)
        lo, hi = positions.min(axis=0), positions.max(axis=0)
        if obj in self.objects:
            lo = np.minimum(lo, self.objects[obj][0])
            hi = np.maximum(hi, self.objects[obj][1])
        self.objects[obj] = [lo, hi]

    def quad(self, p0, u, v, material, obj, key=None):
        """Rectangle p0, p0+u, p0+u+v, p0+v; visible side is along u x v (CCW from there)."""
        p0, u, v = (np.asarray(a, dtype=np.float64) for a in (p0, u, v))
        corners = np.array([p0, p0 + u, p0 + u + v, p0 + v])
        w, h = np.linalg.norm(u), np.linalg.norm(v)
        key = self._next_key() if key is None else key
        uvs = self.atlas.uv(material, [0, w, w, 0], [0, 0, h, h], w, h, key)
        normal = _unit(np.cross(u, v))
        self.add(corners, uvs, np.tile(normal, (4, 1)), [[0, 1, 2], [0, 2, 3]], obj)

    def box(self, lo, hi, material, obj, yaw=0.0, pivot=None, skip=()):
        """An axis-aligned box [lo, hi] (optionally yawed about `pivot`), normals outward.

        `skip` names faces never seen (e.g. "-z" on the floor) to save triangles.
        """
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        pivot = 0.5 * (lo + hi) if pivot is None else np.asarray(pivot, dtype=np.float64)
        R = _rot_z(yaw)
        size = hi - lo
        ex, ey, ez = np.eye(3)
        # (name, corner, u, v): u x v is the outward normal; v points up on vertical faces.
        faces = [
            ("+x", [hi[0], lo[1], lo[2]], ey * size[1], ez * size[2]),
            ("-x", [lo[0], hi[1], lo[2]], -ey * size[1], ez * size[2]),
            ("+y", [hi[0], hi[1], lo[2]], -ex * size[0], ez * size[2]),
            ("-y", [lo[0], lo[1], lo[2]], ex * size[0], ez * size[2]),
            ("+z", [lo[0], lo[1], hi[2]], ex * size[0], ey * size[1]),
            ("-z", [lo[0], hi[1], lo[2]], ex * size[0], -ey * size[1]),
        ]
        for name, corner, u, v in faces:
            if name in skip:
                continue
            p0 = pivot + R @ (np.asarray(corner) - pivot)
            self.quad(p0, R @ u, R @ v, material, obj)

    def cylinder(
        self,
        base,
        axis,
        radius,
        length,
        material,
        obj,
        radius_top=None,
        segments=16,
        caps=(True, True),
    ):
        """A (possibly tapered) cylinder from `base` along unit `axis`; smooth side normals."""
        base = np.asarray(base, dtype=np.float64)
        axis = _unit(np.asarray(axis, dtype=np.float64))
        radius_top = radius if radius_top is None else radius_top
        helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = _unit(np.cross(helper, axis))
        e2 = np.cross(axis, e1)  # e1 x e2 = axis: increasing angle is CCW seen from the tip.
        theta = np.linspace(0.0, 2 * np.pi, segments + 1)
        radial = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
        slope = (radius - radius_top) / length
        side_normals = np.array([_unit(r + slope * axis) for r in radial])
        bottom = base + radius * radial
        top = base + length * axis + radius_top * radial
        circumference = 2 * np.pi * max(radius, radius_top)
        key = self._next_key()
        s = theta / (2 * np.pi) * circumference
        uv_bottom = self.atlas.uv(material, s, np.zeros_like(s), circumference, length, key)
        uv_top = self.atlas.uv(material, s, np.full_like(s, length), circumference, length, key)
        n = segments + 1
        faces = []
        for i in range(segments):
            faces += [[i, i + 1, n + i + 1], [i, n + i + 1, n + i]]
        self.add(
            np.vstack([bottom, top]),
            np.vstack([uv_bottom, uv_top]),
            np.vstack([side_normals, side_normals]),
            faces,
            obj,
        )
        for is_top, (enabled, ring, r) in enumerate(
            zip(caps, (bottom[:-1], top[:-1]), (radius, radius_top))
        ):
            if not enabled or r <= 0:
                continue
            centre = base + (length * axis if is_top else 0.0)
            normal = axis if is_top else -axis
            points = np.vstack([centre, ring])
            local = np.stack([(points - centre) @ e1, (points - centre) @ e2], axis=1) + r
            uvs = self.atlas.uv(material, local[:, 0], local[:, 1], 2 * r, 2 * r, self._next_key())
            fan = [[0, 1 + i, 1 + (i + 1) % segments] for i in range(segments)]
            if not is_top:
                fan = [[a, c, b] for a, b, c in fan]
            self.add(points, uvs, np.tile(normal, (len(points), 1)), fan, obj)

    def ellipsoid(self, centre, radii, material, obj, yaw=0.0, pitch=0.0, n_lon=12, n_lat=8):
        """An ellipsoid with semi-axes `radii`, rotated by pitch (about y) then yaw (about z)."""
        centre, radii = np.asarray(centre, dtype=np.float64), np.asarray(radii, dtype=np.float64)
        cp, sp = np.cos(pitch), np.sin(pitch)
        R = _rot_z(yaw) @ np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        lon = np.linspace(0.0, 2 * np.pi, n_lon + 1)
        lat = np.linspace(-0.5 * np.pi, 0.5 * np.pi, n_lat + 1)
        LON, LAT = np.meshgrid(lon, lat)  # (n_lat+1, n_lon+1)
        unit = np.stack([np.cos(LAT) * np.cos(LON), np.cos(LAT) * np.sin(LON), np.sin(LAT)], -1)
        local = unit * radii
        normals = unit / radii  # Gradient of the implicit ellipsoid, before rotation.
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        positions = (local.reshape(-1, 3) @ R.T) + centre
        normals = normals.reshape(-1, 3) @ R.T
        width = 2 * np.pi * radii[:2].max()
        height = np.pi * radii[2]
        uvs = self.atlas.uv(
            material,
            (LON / (2 * np.pi) * width).ravel(),
            ((LAT / np.pi + 0.5) * height).ravel(),
            width,
            height,
            self._next_key(),
        )
        row = n_lon + 1
        faces = []
        for j in range(n_lat):
            for i in range(n_lon):
                a, b = j * row + i, j * row + i + 1
                c, d = (j + 1) * row + i + 1, (j + 1) * row + i
                faces += [[a, b, c], [a, c, d]]  # East x north = outward.
        self.add(positions, uvs, normals, faces, obj)


# ============================================================================================
# The room and its furniture.

X0, Y0, Z0 = ROOM_MIN
X1, Y1, Z1 = ROOM_MAX
GAP = 0.002  # meters kept between furniture and walls, so no faces coincide.


def _shell(m):
    """Floor, ceiling and four walls, all seen from inside."""
    sx, sy, sz = ROOM_MAX - ROOM_MIN
    ex, ey, ez = np.eye(3)
    m.quad([X0, Y0, Z0], ex * sx, ey * sy, "floor", "floor")
    m.quad([X0, Y1, Z1], ex * sx, -ey * sy, "ceiling", "ceiling")
    m.quad([X0, Y1, Z0], ex * sx, ez * sz, "wall_north", "wall_north")  # Normal -y.
    m.quad([X1, Y0, Z0], -ex * sx, ez * sz, "wall_south", "wall_south")  # Normal +y.
    m.quad([X1, Y1, Z0], -ey * sy, ez * sz, "wall_east", "wall_east")  # Normal -x.
    m.quad([X0, Y0, Z0], ey * sy, ez * sz, "wall_west", "wall_west")  # Normal +x.


def _baseboards(m):
    """Skirting boards, 8 cm tall and 1.5 cm deep, along every wall."""
    h, d = 0.08, 0.015  # meters.
    m.box(
        [X0 + GAP, Y1 - d, Z0],
        [X1 - GAP, Y1 - GAP, Z0 + h],
        "white_paint",
        "baseboards",
        skip=("-z",),
    )
    m.box(
        [X0 + GAP, Y0 + GAP, Z0],
        [X1 - GAP, Y0 + d, Z0 + h],
        "white_paint",
        "baseboards",
        skip=("-z",),
    )
    m.box(
        [X1 - d, Y0 + d, Z0], [X1 - GAP, Y1 - d, Z0 + h], "white_paint", "baseboards", skip=("-z",)
    )
    m.box(
        [X0 + GAP, Y0 + d, Z0], [X0 + d, Y1 - d, Z0 + h], "white_paint", "baseboards", skip=("-z",)
    )


def _window(m):
    """The west wall's window: a view of sky and trees, a frame with mullions, sill, curtains."""
    y_lo, y_hi = -1.0, 1.0  # meters.
    z_lo, z_hi = Z0 + 0.85, Z0 + 2.25  # meters.
    glass_x = X0 + 0.01
    m.quad([glass_x, y_lo, z_lo], [0, y_hi - y_lo, 0], [0, 0, z_hi - z_lo], "sky", "window")
    f, d = 0.06, 0.07  # Frame width and depth, meters.
    xs = (X0 + GAP, X0 + d)
    m.box([xs[0], y_lo - f, z_hi], [xs[1], y_hi + f, z_hi + f], "white_paint", "window")
    m.box([xs[0], y_lo - f, z_lo - f], [xs[1], y_hi + f, z_lo], "white_paint", "window")
    m.box([xs[0], y_lo - f, z_lo], [xs[1], y_lo, z_hi], "white_paint", "window")
    m.box([xs[0], y_hi, z_lo], [xs[1], y_hi + f, z_hi], "white_paint", "window")
    yc, zc = 0.5 * (y_lo + y_hi), 0.5 * (z_lo + z_hi)
    m.box([xs[0], yc - 0.02, z_lo], [X0 + 0.05, yc + 0.02, z_hi], "white_paint", "window")
    m.box([xs[0], y_lo, zc - 0.02], [X0 + 0.05, y_hi, zc + 0.02], "white_paint", "window")
    m.box(
        [X0 + GAP, y_lo - 0.1, z_lo - f - 0.04],
        [X0 + 0.2, y_hi + 0.1, z_lo - f],
        "white_paint",
        "window",
    )
    # Curtains: a row of touching vertical cylinders looks like folded cloth.
    for side, y_start in ((-1, y_lo - 0.08), (1, y_hi + 0.08)):
        for k in range(6):
            y = y_start + side * k * 0.07
            m.cylinder(
                [X0 + 0.14, y, Z0 + 0.02],
                [0, 0, 1],
                0.045,
                Z1 - Z0 - 0.12,
                "curtain",
                "curtains",
                segments=10,
            )
    m.cylinder(
        [X0 + 0.14, y_lo - 0.6, Z1 - 0.08],
        [0, 1, 0],
        0.015,
        (y_hi - y_lo) + 1.2,
        "brass",
        "curtains",
        segments=8,
    )


def _door(m):
    """A door in the south wall, west of the sofa, with frame and handle."""
    x_lo, x_hi, h = -5.05, -4.2, 2.05  # meters.
    m.box([x_lo, Y0 + GAP, Z0], [x_hi, Y0 + 0.025, Z0 + h], "door", "door", skip=("-z",))
    f = 0.06  # Frame width, meters.
    m.box(
        [x_lo - f, Y0 + GAP, Z0],
        [x_lo, Y0 + 0.035, Z0 + h + f],
        "white_paint",
        "door",
        skip=("-z",),
    )
    m.box(
        [x_hi, Y0 + GAP, Z0],
        [x_hi + f, Y0 + 0.035, Z0 + h + f],
        "white_paint",
        "door",
        skip=("-z",),
    )
    m.box([x_lo, Y0 + GAP, Z0 + h], [x_hi, Y0 + 0.035, Z0 + h + f], "white_paint", "door")
    m.cylinder(
        [x_hi - 0.08, Y0 + 0.025, Z0 + 1.0], [0, 1, 0], 0.03, 0.05, "brass", "door", segments=10
    )


def _sofa(m):
    """A three-seat sofa against the south wall, facing north."""
    x_lo, x_hi = -3.2, -1.0  # meters.
    y_lo, y_hi = Y0 + 0.05, Y0 + 0.95  # meters.
    fab = "sofa_fabric"
    for x in (x_lo + 0.05, x_hi - 0.09):
        for y in (y_lo + 0.05, y_hi - 0.09):
            m.box([x, y, Z0], [x + 0.04, y + 0.04, Z0 + 0.1], "walnut", "sofa", skip=("-z",))
    m.box([x_lo, y_lo, Z0 + 0.1], [x_hi, y_hi, Z0 + 0.42], fab, "sofa")
    m.box([x_lo, y_lo, Z0 + 0.42], [x_hi, y_lo + 0.22, Z0 + 0.88], fab, "sofa")
    m.box([x_lo, y_lo + 0.22, Z0 + 0.42], [x_lo + 0.2, y_hi, Z0 + 0.65], fab, "sofa")
    m.box([x_hi - 0.2, y_lo + 0.22, Z0 + 0.42], [x_hi, y_hi, Z0 + 0.65], fab, "sofa")
    seat_w = (x_hi - x_lo - 0.4) / 3
    for k in range(3):
        xa = x_lo + 0.2 + k * seat_w + 0.005
        xb = xa + seat_w - 0.01
        m.box([xa, y_lo + 0.42, Z0 + 0.42], [xb, y_hi - 0.01, Z0 + 0.55], fab, "sofa")
        m.box([xa, y_lo + 0.22, Z0 + 0.42], [xb, y_lo + 0.42, Z0 + 0.84], fab, "sofa")
    m.box(
        [x_lo + 0.25, y_lo + 0.42, Z0 + 0.55],
        [x_lo + 0.65, y_lo + 0.56, Z0 + 0.9],
        "pillow_fabric",
        "sofa",
        yaw=0.25,
    )
    m.box(
        [x_hi - 0.65, y_lo + 0.42, Z0 + 0.55],
        [x_hi - 0.25, y_lo + 0.56, Z0 + 0.9],
        "pillow_fabric",
        "sofa",
        yaw=-0.3,
    )


def _armchair(m, centre, yaw, obj):
    """An armchair on thin wooden legs; `yaw` is the direction it faces."""
    R = _rot_z(yaw)
    cx, cy = centre

    def part(lo, hi, material):
        # Parts are laid out facing +x around the chair centre, then yawed into place.
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        m.box(lo + [cx, cy, 0], hi + [cx, cy, 0], material, obj, yaw=yaw, pivot=[cx, cy, 0.0])

    half = 0.42  # meters.
    fab = "armchair_fabric"
    for x in (-half + 0.04, half - 0.04):
        for y in (-half + 0.04, half - 0.04):
            base = np.array([cx, cy, Z0]) + R @ np.array([x, y, 0.0])
            m.cylinder(base, [0, 0, 1], 0.018, 0.16, "oak", obj, segments=10, caps=(False, True))
    part([-half, -half, Z0 + 0.16], [half, half, Z0 + 0.4], fab)
    part([-half + 0.1, -half + 0.14, Z0 + 0.4], [half, half - 0.14, Z0 + 0.5], fab)
    part([-half, -half, Z0 + 0.4], [-half + 0.18, half, Z0 + 0.92], fab)
    part([-half + 0.18, -half, Z0 + 0.4], [half, -half + 0.14, Z0 + 0.64], fab)
    part([-half + 0.18, half - 0.14, Z0 + 0.4], [half, half, Z0 + 0.64], fab)


def _coffee_table(m):
    """A low oak table with a lower shelf, books, a bowl and a mug on top."""
    x_lo, x_hi, y_lo, y_hi = -2.65, -1.55, -1.65, -1.05  # meters.
    top = Z0 + 0.42
    m.box([x_lo, y_lo, top - 0.04], [x_hi, y_hi, top], "oak", "coffee_table")
    m.box(
        [x_lo + 0.04, y_lo + 0.04, Z0 + 0.1],
        [x_hi - 0.04, y_hi - 0.04, Z0 + 0.12],
        "oak",
        "coffee_table",
    )
    for x in (x_lo + 0.02, x_hi - 0.06):
        for y in (y_lo + 0.02, y_hi - 0.06):
            m.box(
                [x, y, Z0], [x + 0.04, y + 0.04, top - 0.04], "walnut", "coffee_table", skip=("-z",)
            )
    m.box(
        [x_lo + 0.1, y_lo + 0.1, top],
        [x_lo + 0.4, y_lo + 0.32, top + 0.03],
        "books",
        "coffee_table",
        yaw=0.2,
    )
    m.box(
        [x_lo + 0.12, y_lo + 0.12, top + 0.03],
        [x_lo + 0.36, y_lo + 0.3, top + 0.055],
        "painting_5",
        "coffee_table",
        yaw=0.1,
    )
    m.cylinder(
        [x_hi - 0.3, y_lo + 0.3, top],
        [0, 0, 1],
        0.07,
        0.08,
        "ceramic_blue",
        "coffee_table",
        radius_top=0.13,
        segments=16,
    )
    m.cylinder(
        [x_hi - 0.12, y_hi - 0.15, top],
        [0, 0, 1],
        0.04,
        0.09,
        "white_paint",
        "coffee_table",
        segments=12,
    )


def _potted_plant(m, base, height, spread, obj, n_leaves, rng, reach):
    """A pot with soil, a few stems and a crown of flattened-ellipsoid leaves.

    `reach` (meters) bounds how far any leaf gets from the pot's axis, which keeps plants in
    corners inside the room and out of the start view.
    """
    pot_r = 0.12 + 0.1 * spread
    pot_h = 0.15 + 0.25 * spread
    m.cylinder(
        base,
        [0, 0, 1],
        pot_r * 0.8,
        pot_h,
        "terracotta",
        obj,
        radius_top=pot_r,
        segments=16,
        caps=(False, False),
    )
    m.cylinder(
        np.asarray(base) + [0, 0, pot_h - 0.03],
        [0, 0, 1],
        pot_r * 0.97,
        0.01,
        "soil",
        obj,
        segments=16,
        caps=(False, True),
    )
    crown = np.asarray(base) + [0, 0, pot_h]
    for k in range(n_leaves):
        yaw = 2 * np.pi * k / n_leaves + 0.3 * rng.random()
        up = 0.35 + 0.9 * rng.random()  # Elevation of the leaf, radians.
        length = (0.25 + 0.15 * rng.random()) * (0.6 + spread)
        length = min(length, 0.95 * reach / np.cos(up))  # The tip sits length*cos(up) out.
        rise = (0.2 + 0.8 * rng.random()) * (height - pot_h)
        direction = np.array([np.cos(yaw) * np.cos(up), np.sin(yaw) * np.cos(up), np.sin(up)])
        stem_top = crown + [0, 0, rise * 0.6]
        m.cylinder(
            crown,
            stem_top - crown,
            0.006,
            float(np.linalg.norm(stem_top - crown)),
            "leaf",
            obj,
            segments=5,
            caps=(False, False),
        )
        centre = stem_top + 0.5 * length * direction
        m.ellipsoid(
            centre,
            [0.5 * length, 0.09 * length + 0.03, 0.012],
            "leaf",
            obj,
            yaw=yaw,
            pitch=-up,
            n_lon=10,
            n_lat=5,
        )


def _shelving(m, rng):
    """A tall oak shelving unit against the east wall, full of books and a few ornaments."""
    x_lo, x_hi = X1 - 0.38, X1 - GAP  # meters.
    y_lo, y_hi = -0.3, 1.3  # meters.
    height, board = 1.9, 0.02  # meters.
    obj = "shelving"
    m.box([x_hi - 0.01, y_lo, Z0], [x_hi, y_hi, Z0 + height], "walnut", obj, skip=("-z",))
    for y in (y_lo, y_hi - board):
        m.box([x_lo, y, Z0], [x_hi - 0.01, y + board, Z0 + height], "oak", obj, skip=("-z",))
    levels = np.linspace(Z0 + 0.06, Z0 + height - board, 5)
    for z in levels:
        m.box([x_lo, y_lo + board, z], [x_hi - 0.01, y_hi - board, z + board], "oak", obj)
    m.box(
        [x_lo, y_lo + board, Z0], [x_lo + 0.02, y_hi - board, Z0 + 0.06], "oak", obj, skip=("-z",)
    )
    for z in levels[:-1]:
        y = y_lo + board + 0.01
        while y < y_hi - board - 0.05:
            if rng.random() < 0.1:  # A gap with a small vase now and then.
                m.cylinder(
                    [x_lo + 0.18, y + 0.07, z + board],
                    [0, 0, 1],
                    0.05,
                    0.18,
                    "ceramic_blue",
                    obj,
                    radius_top=0.035,
                    segments=12,
                )
                y += 0.16
                continue
            width = 0.02 + 0.035 * rng.random()
            if y + width > y_hi - board - 0.005:
                break
            tall = 0.18 + 0.14 * rng.random()
            deep = 0.16 + 0.1 * rng.random()
            front = x_lo + 0.03 + 0.02 * rng.random()  # Spines face the room (-x).
            m.box([front, y, z + board], [front + deep, y + width, z + board + tall], "books", obj)
            y += width + 0.002


def _standing_lamp(m):
    """A floor lamp in the south-east corner: disc base, 2.5 cm pole, tapered shade."""
    x, y = LAMP_POSITION
    obj = "standing_lamp"
    m.cylinder(
        [x, y, Z0], [0, 0, 1], 0.16, 0.03, "black_metal", obj, segments=20, caps=(False, True)
    )
    m.cylinder(
        [x, y, Z0 + 0.03],
        [0, 0, 1],
        LAMP_POLE_RADIUS,
        1.45,
        "black_metal",
        obj,
        segments=12,
        caps=(False, False),
    )
    m.cylinder(
        [x, y, Z0 + 1.45], [0, 0, 1], 0.23, 0.32, "lampshade", obj, radius_top=0.15, segments=24
    )


def _dining(m):
    """A small dining table by the window with two chairs, all on 3 cm legs."""
    x_lo, x_hi, y_lo, y_hi = -5.0, -4.15, 0.15, 0.95  # meters.
    top = Z0 + 0.75
    obj = "dining_table"
    m.box([x_lo, y_lo, top - 0.03], [x_hi, y_hi, top], "walnut", obj)
    for x in (x_lo + 0.04, x_hi - 0.04 - THIN_LEG):
        for y in (y_lo + 0.04, y_hi - 0.04 - THIN_LEG):
            m.box(
                [x, y, Z0],
                [x + THIN_LEG, y + THIN_LEG, top - 0.03],
                "black_metal",
                obj,
                skip=("-z", "+z"),
            )
    m.cylinder(
        [-4.5, 0.6, top], [0, 0, 1], 0.05, 0.2, "ceramic_blue", obj, radius_top=0.03, segments=12
    )
    for k, (cy, yaw) in enumerate(((y_lo - 0.2, 0.5 * np.pi), (y_hi + 0.2, -0.5 * np.pi))):
        _chair(m, (-4.575, cy), yaw, f"chair_{k}")


def _chair(m, centre, yaw, obj):
    """A dining chair with 3 cm square legs; `yaw` is the direction it faces."""
    cx, cy = centre
    R = _rot_z(yaw)
    half = 0.21  # meters.
    seat = Z0 + 0.45
    for x in (-half, half - THIN_LEG):
        for y in (-half, half - THIN_LEG):
            corner = np.array([cx, cy, 0.0]) + R @ np.array(
                [x + THIN_LEG / 2, y + THIN_LEG / 2, 0.0]
            )
            top = seat + (0.45 if x < 0 else 0.0)  # Back legs rise into the backrest.
            lo = corner - [THIN_LEG / 2, THIN_LEG / 2, 0.0]
            m.box(
                [lo[0], lo[1], Z0],
                [lo[0] + THIN_LEG, lo[1] + THIN_LEG, top],
                "oak",
                obj,
                yaw=yaw,
                skip=("-z",),
            )
    pivot = [cx, cy, 0.0]
    m.box(
        [cx - half, cy - half, seat - 0.03],
        [cx + half, cy + half, seat],
        "oak",
        obj,
        yaw=yaw,
        pivot=pivot,
    )
    m.box(
        [cx - half, cy - half + THIN_LEG, seat + 0.25],
        [cx - half + 0.02, cy + half - THIN_LEG, seat + 0.43],
        "oak",
        obj,
        yaw=yaw,
        pivot=pivot,
    )


def _side_table(m, rng):
    """A round side table beside the sofa, with a small plant on it."""
    x, y = -3.6, -2.62  # meters.
    obj = "side_table"
    m.cylinder([x, y, Z0], [0, 0, 1], 0.16, 0.02, "walnut", obj, segments=20, caps=(False, True))
    m.cylinder(
        [x, y, Z0 + 0.02], [0, 0, 1], 0.025, 0.51, "brass", obj, segments=10, caps=(False, False)
    )
    m.cylinder([x, y, Z0 + 0.53], [0, 0, 1], 0.25, 0.025, "walnut", obj, segments=24)
    _potted_plant(m, [x + 0.05, y, Z0 + 0.555], 0.35, 0.1, "plant_small", 7, rng, 0.25)


def _pictures(m):
    """Framed pictures: one on the north wall (in the start view), more on the others."""
    # (wall, centre along wall, centre height above floor, width, height, painting)
    frames = [
        ("north", START_POSE[0] + 0.35, 1.15, 1.1, 0.75, "painting_0"),
        ("north", START_POSE[0] - 1.35, 1.3, 0.45, 0.6, "painting_1"),
        ("south", -2.6, 1.55, 0.7, 0.5, "painting_2"),
        ("south", -1.6, 1.55, 0.7, 0.5, "painting_3"),
        ("east", -1.8, 1.5, 0.8, 0.6, "painting_4"),
    ]
    depth, f = 0.02, 0.03  # Picture depth and frame width, meters.
    for k, (wall, along, up, w, h, art) in enumerate(frames):
        obj = f"picture_{k}"
        z0 = Z0 + up - h / 2
        if wall == "north":
            x0 = along - w / 2
            m.box([x0, Y1 - depth, z0], [x0 + w, Y1 - GAP, z0 + h], "black_metal", obj)
            m.quad(
                [x0 + f, Y1 - depth - 0.001, z0 + f], [w - 2 * f, 0, 0], [0, 0, h - 2 * f], art, obj
            )
        elif wall == "south":
            x0 = along - w / 2
            m.box([x0, Y0 + GAP, z0], [x0 + w, Y0 + depth, z0 + h], "oak", obj)
            m.quad(
                [x0 + w - f, Y0 + depth + 0.001, z0 + f],
                [-(w - 2 * f), 0, 0],
                [0, 0, h - 2 * f],
                art,
                obj,
            )
        else:
            y0 = along - w / 2
            m.box([X1 - depth, y0, z0], [X1 - GAP, y0 + w, z0 + h], "walnut", obj)
            m.quad(
                [X1 - depth - 0.001, y0 + w - f, z0 + f],
                [0, -(w - 2 * f), 0],
                [0, 0, h - 2 * f],
                art,
                obj,
            )


def _rug_and_ceiling_light(m):
    m.box([-3.7, -2.3, Z0], [-0.6, -0.5, Z0 + 0.008], "rug", "rug", skip=("-z",))
    m.cylinder(
        [-2.1, -1.0, Z1 - 0.06],
        [0, 0, 1],
        0.22,
        0.06,
        "white_paint",
        "ceiling_light",
        radius_top=0.25,
        segments=24,
        caps=(True, False),
    )
    m.box(
        [START_POSE[0] - 1.9, Y1 - 0.012, Z0 + 0.3],
        [START_POSE[0] - 1.8, Y1 - GAP, Z0 + 0.37],
        "white_paint",
        "socket",
    )


def _build_mesh():
    atlas = TextureAtlas()
    m = _MeshBuilder(atlas)
    rng = np.random.default_rng([SEED, 99])
    _shell(m)
    _baseboards(m)
    _window(m)
    _door(m)
    _sofa(m)
    _armchair(m, (-4.0, -1.35), 0.0, "armchair_0")
    _armchair(m, (-0.2, -1.35), np.pi, "armchair_1")
    _coffee_table(m)
    _side_table(m, rng)
    _shelving(m, rng)
    _standing_lamp(m)
    _dining(m)
    _potted_plant(m, [0.78, 2.25, Z0], 1.4, 0.6, "plant_north_east", 16, rng, 0.4)
    _potted_plant(m, [-4.95, 2.25, Z0], 1.1, 0.5, "plant_north_west", 12, rng, 0.4)
    _potted_plant(m, [0.75, -1.9, Z0], 0.8, 0.3, "plant_south_east", 9, rng, 0.35)
    _pictures(m)
    _rug_and_ceiling_light(m)
    _check_layout(m)
    return m, atlas


def _check_layout(m):
    """Fails the build if an object leaves the room or intrudes on the start view.

    The start view is checked in plan: the camera's horizontal view cone toward the north
    wall, widened by VIEW_CONE_MARGIN, must hold none of the objects' bounding boxes.
    """
    x, y, _, yaw = START_POSE
    forward = np.array([np.cos(yaw), np.sin(yaw)])
    left = np.array([-forward[1], forward[0]])
    for name, (lo, hi) in m.objects.items():
        if np.any(lo < ROOM_MIN - 1e-9) or np.any(hi > ROOM_MAX + 1e-9):
            raise AssertionError(f"Room1 object {name} pokes out of the room: {lo}, {hi}")
        if name in START_VIEW_ALLOWED:
            continue
        # Sample the box outline densely, so a long box crossing the cone is caught too.
        s = np.linspace(0.0, 1.0, 21)
        xs, ys = lo[0] + s * (hi[0] - lo[0]), lo[1] + s * (hi[1] - lo[1])
        outline = np.vstack(
            [np.stack([xs, np.full_like(xs, v)], 1) for v in (lo[1], hi[1])]
            + [np.stack([np.full_like(ys, u), ys], 1) for u in (lo[0], hi[0])]
        )
        rel = outline - [x, y]
        ahead, side = rel @ forward, np.abs(rel @ left)
        reach = np.tan(VIEW_HALF_ANGLE_H) * np.maximum(ahead, 0.0) + VIEW_CONE_MARGIN
        if np.any((ahead > -VIEW_CONE_MARGIN) & (side < reach)):
            raise AssertionError(f"Room1 object {name} intrudes on the start view cone")


# ============================================================================================
# Output.


def _fmt_rows(fmt, rows):
    rows = np.round(np.asarray(rows, dtype=np.float64), 6) + 0.0  # +0.0 turns -0.0 into 0.0.
    return "\n".join(fmt % tuple(r) for r in rows)


def _obj_text(m):
    positions = np.vstack(m.positions)
    uvs = np.vstack(m.uvs)
    normals = np.vstack(m.normals)
    faces = np.vstack(m.faces) + 1
    lines = [
        # The module's old name stays in the header: the shipped map is keyed to this file's
        # SHA-256 (nerf.map.scene_info), so changing a byte would orphan it.
        "# Room1 stand-in generated by nerfcbf_drake.room1 (deterministic; do not edit).",
        f"# {len(positions)} vertices, {len(faces)} triangles.",
        f"mtllib {MTL_NAME}",
        "o room1",
        _fmt_rows("v %.5f %.5f %.5f", positions),
        _fmt_rows("vt %.5f %.5f", uvs),
        _fmt_rows("vn %.4f %.4f %.4f", normals),
        f"usemtl {MATERIAL_NAME}",
        "s off",
        "\n".join(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in faces),
    ]
    return "\n".join(lines) + "\n"


def _mtl_text():
    return (
        "# Room1 stand-in material (generated).\n"
        f"newmtl {MATERIAL_NAME}\n"
        "Ka 0.000 0.000 0.000\n"
        "Kd 1.000 1.000 1.000\n"
        "Ks 0.000 0.000 0.000\n"
        "d 1.0\n"
        "illum 1\n"
        f"map_Kd {ATLAS_NAME}\n"
    )


def _scene_json(m):
    objects = {
        name: {"min": [round(float(v), 5) for v in lo], "max": [round(float(v), 5) for v in hi]}
        for name, (lo, hi) in sorted(m.objects.items())
    }
    doc = {
        "format_version": FORMAT_VERSION,
        "name": "room1",
        "mesh": OBJ_NAME,
        "description": "Procedural stand-in for Replica room1 (diagrams.room1_generator).",
        "bounds": {"min": ROOM_MIN.tolist(), "max": ROOM_MAX.tolist()},
        "start_pose": [round(float(v), 6) for v in START_POSE],
        "start_pose_note": (
            "x, y, z (m), yaw (rad): 1.0 m above the floor, 2.5 m from the "
            "north wall and facing it; the view cone holds only that wall and "
            "the floor."
        ),
        "lamp_pole": {"x": LAMP_POSITION[0], "y": LAMP_POSITION[1], "radius": LAMP_POLE_RADIUS},
        "objects": objects,
    }
    return json.dumps(doc, indent=1, sort_keys=True) + "\n"


def room1_files(out_dir):
    """Paths of the files `build_room1` writes into `out_dir`."""
    out_dir = Path(out_dir)
    return {name: out_dir / name for name in (OBJ_NAME, MTL_NAME, ATLAS_NAME, SCENE_JSON)}


def build_room1(out_dir):
    """Builds the Room1 stand-in into `out_dir` (created if needed).

    Args:
        out_dir: directory that receives room1.obj, room1.mtl, room1_atlas.png, scene.json.

    Returns:
        Path to room1.obj.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    m, atlas = _build_mesh()
    ok, png = cv2.imencode(
        ".png", atlas.as_uint8_bgr(), [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    )
    if not ok:
        raise RuntimeError("could not encode the Room1 texture atlas as PNG")
    contents = {
        ATLAS_NAME: png.tobytes(),
        MTL_NAME: _mtl_text().encode(),
        SCENE_JSON: _scene_json(m).encode(),
        OBJ_NAME: _obj_text(m).encode(),  # Last: its presence marks a complete build.
    }
    for name, data in contents.items():
        # Write then rename, so a concurrent reader never sees a half-written file.
        fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f".{name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out_dir / name)
    return out_dir / OBJ_NAME
