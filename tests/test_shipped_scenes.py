"""The shipped test scenes beyond Room1 (diagrams.scene_generators): they load by name, are
small, start in free space, are what the generator writes, and the multiroom's flood fill
reaches every room from its start."""

import json

import numpy as np
import pytest

from diagrams.scene_generators import SCENE_NAMES, build_scene
from nerfcbf_drake.assets import SHIPPED_SCENES, models_dir, shipped_scene_dir
from nerfcbf_drake.evaluation.collision import scene_distance
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.scenes.free_space import FreeSpace
from nerfcbf_drake.scenes.scene import default_start_pose, load_scene

MAX_SCENE_BYTES = 1_000_000
MAX_MAP_BYTES = 20_000_000


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_loads_by_name_and_starts_in_free_space(name):
    assert name in SHIPPED_SCENES
    scene = load_scene(name)
    assert scene.path == shipped_scene_dir(name) / f"{name}.obj"
    assert load_scene(str(shipped_scene_dir(name))).path == scene.path  # By folder, too.
    files = list(scene.path.parent.iterdir())
    size = sum(p.stat().st_size for p in files if p.name != f"{name}_map.pt")
    assert size < MAX_SCENE_BYTES, size  # The scene itself: mesh, atlas, sidecar.
    start = default_start_pose(scene)
    doc = json.loads((scene.path.parent / "scene.json").read_text())
    np.testing.assert_allclose(start, doc["start_pose"])
    assert doc["description"]
    clearance = scene_distance(scene).distance(start[None, :3])[0] - BODY_RADIUS
    assert clearance >= 0.3, clearance  # The campaign's default start margin.
    lo, hi = scene.bounds
    assert np.all(start[:3] > lo) and np.all(start[:3] < hi)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_each_scene_ships_its_map(name):
    """Each test scene ships a NeRF map beside it (so a campaign on a fresh machine builds
    none), compressed, for the scene as shipped."""
    from nerfcbf_drake.nerf.checkpoint import load_map
    from nerfcbf_drake.nerf.map import scene_info
    from nerfcbf_drake.sim.diagram import nerf_map_source

    scene = load_scene(name)
    path = nerf_map_source(scene)
    assert path == scene.path.with_name(f"{name}_map.pt") and path.is_file()
    assert path.read_bytes()[:2] == b"\x1f\x8b" and path.stat().st_size < MAX_MAP_BYTES
    nerf_map = load_map(path, scene=scene)
    assert nerf_map.scene["sha256"] == scene_info(scene)["sha256"]  # This scene's file.
    assert nerf_map.observed is not None and nerf_map.calibrated_margin >= 0.0


def test_room1_ships_its_map_compressed():
    """Room1's map too is a compressed checkpoint, and it is the one the docs measured: the
    checksum changes only when the map is rebuilt or recalibrated on purpose (last: its
    margin tables, `python -m diagrams.build_room1_map --calibrate-only`)."""
    from nerfcbf_drake.assets import room1_map_path
    from nerfcbf_drake.nerf.checkpoint import read_payload

    path = room1_map_path()
    assert path.read_bytes()[:2] == b"\x1f\x8b" and path.stat().st_size < 8_000_000
    assert (
        read_payload(path)["checksum"]
        == "2f4e0d19142b58d7297320646aceb4c4e9c01e5e98383054f6dcfe9ea62ed24c"
    )


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_shipped_files_are_what_the_generator_writes(name, tmp_path):
    build_scene(name, tmp_path)
    for path in (tmp_path / name).iterdir():
        shipped = models_dir() / name / path.name
        assert shipped.read_bytes() == path.read_bytes(), f"{shipped} is stale: rebuild it"


def test_multiroom_flood_fill_reaches_every_room_from_the_start():
    scene = load_scene("multiroom")
    rooms = scene.extra["scene_json"]["rooms"]
    distance = scene_distance(scene)
    free = FreeSpace(scene, distance, default_start_pose(scene), 0.3, spacing=0.05)
    assert set(rooms) == {"corridor", "room_nw", "room_ne", "room_sw", "room_se"}
    for name, xy in rooms.items():
        assert free.contains([xy])[0], name
    # The rooms are joined only through the 0.9 m doorways: with a margin wider than a
    # doorway's half-width less the body (0.45 - 0.05 m), the corridor is all it reaches.
    narrow = FreeSpace(scene, distance, default_start_pose(scene), 0.42, spacing=0.05)
    assert narrow.contains([rooms["corridor"]])[0]
    assert not any(narrow.contains([rooms[r]])[0] for r in rooms if r != "corridor")


def test_corridor_poles_are_thin_and_where_the_sidecar_says():
    scene = load_scene("corridor_poles")
    poles = scene.extra["scene_json"]["poles"]
    assert len(poles) >= 10
    distance = scene_distance(scene)
    for pole in poles:
        assert 0.02 <= 2 * pole["radius"] <= 0.04
        # The axis lies r cos 15 deg from the 12-sided prism's faces (the OBJ rounds to 10 um).
        d = distance.distance(np.array([[pole["x"], pole["y"], 1.0]]))[0]
        assert pole["radius"] * np.cos(np.pi / 12) - 2e-5 <= d <= pole["radius"] + 2e-5
