"""The lazy flood fill of the reachable free plane, and the scan planner that explores with it:
their cost grows with the area explored (the radius), not with the scene's bounding box."""

import time

import numpy as np
import pytest
from box_rooms import write_box_room_obj

from nerfcbf_drake.nerf.scan import (
    DEFAULT_MAX_SCAN_RADIUS,
    ScanConfig,
    default_scan_radius,
    plan_scan_poses,
    plan_viewpoints,
    scan_radius,
)
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.scenes.free_space import FreeSpace
from nerfcbf_drake.scenes.mesh_distance import MeshDistance
from nerfcbf_drake.scenes.scene import load_scene


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """A 60 m long, 3 m wide, empty corridor: the explored area grows linearly with the
    radius until the radius reaches the far end."""
    path = write_box_room_obj(
        tmp_path_factory.mktemp("corridor"),
        (-30.0, -1.5, 0.0),
        (30.0, 1.5, 2.5),
        boxes=[],
        name="corridor",
    )
    return load_scene(path)


@pytest.fixture(scope="module")
def hall(tmp_path_factory):
    """A 200 x 200 m hall with one 1 x 1 m pillar: a bounding box of 4 million 10 cm cells."""
    path = write_box_room_obj(
        tmp_path_factory.mktemp("hall"),
        (-100.0, -100.0, 0.0),
        (100.0, 100.0, 3.0),
        boxes=[((1.0, -0.5, 0.0), (2.0, 0.5, 3.0), (0.5, 0.5, 0.5))],
        name="hall",
    )
    return load_scene(path)


def test_fill_measures_only_what_it_reaches(hall):
    mesh = MeshDistance(hall.vertices, hall.triangles)
    start = [0.0, 0.0, 1.0, 0.0]
    fills = {r: FreeSpace(hall, mesh, start, 0.1, spacing=0.1, radius=r) for r in (2.0, 4.0)}
    for r, fill in fills.items():
        disc = np.pi * (r / 0.1) ** 2
        # The pillar (1 m^2 plus the margin's ring) is missing from the disc; the fill's
        # border (a ring of cells) is measured too.
        assert 0.85 * disc < len(fill.cells) < disc
        assert fill.n_measured < disc + 2 * np.pi * r / 0.1 + 50
        d = np.hypot(*(fill.points()[:, :2] - [0.0, 0.0]).T)
        assert d.max() <= r + 1e-9
        # Every reached cell is free by its exact clearance; the pillar's cells are not reached.
        np.testing.assert_array_less(0.1 - 1e-9, mesh.distance(fill.points()) - BODY_RADIUS)
        assert not fill.contains([[1.5, 0.0]])[0] and fill.contains([[-1.0, 0.0]])[0]
    # Four times the area, about four times the work.
    ratio = fills[4.0].n_measured / fills[2.0].n_measured
    assert 3.4 < ratio < 4.4, ratio


def test_volume_fill_reaches_every_height_and_only_the_connected_free_volume(tmp_path):
    """The same fill in 3-D (a robot that climbs): a 4 x 3 x 2.5 m room with a table (a
    1 x 1 m slab 0.7-0.8 m high on no legs) and a closed cupboard: the free volume is the
    room's free lattice cells, every height, above the table but not under it (no room for
    the body there), and never the closed cupboard's inside, which it does not measure."""
    path = write_box_room_obj(
        tmp_path,
        (0.0, 0.0, 0.0),
        (4.0, 3.0, 2.5),
        boxes=[
            ((1.0, 1.0, 0.7), (2.0, 2.0, 0.8), (0.5, 0.5, 0.5)),  # The table top.
            ((3.0, 0.0, 0.0), (4.0, 1.0, 2.5), (0.5, 0.5, 0.5)),  # A cupboard to the ceiling.
        ],
        name="table_room",
    )
    room = load_scene(path)
    mesh = MeshDistance(room.vertices, room.triangles)
    body, margin, spacing = 0.25, 0.1, 0.1
    fill = FreeSpace(
        room, mesh, [0.5, 2.5, 1.5, 0.0], margin, spacing=spacing, body_radius=body, volume=True
    )
    assert fill.reachable.ndim == 3 and fill.cells.shape[1] == 3
    np.testing.assert_allclose(fill.zs[[0, -1]], [0.05, 2.45])
    points = fill.points()
    np.testing.assert_array_less(margin - 1e-9, mesh.distance(points) - body)
    keep = body + margin  # 0.35 m from every surface.
    # The lowest and highest layers are the first of the lattice at 0.35 m or more from the
    # floor and the ceiling.
    assert keep - 1e-9 <= points[:, 2].min() <= keep + spacing + 1e-9
    assert 2.5 - keep - spacing - 1e-9 <= points[:, 2].max() <= 2.5 - keep + 1e-9
    # Under the table (0.35 m from the floor and 0.35 m below the slab: no room at 0.7 m) and
    # above it: the body fits above, not below (0.7 m < 2 x 0.35 m + a cell).
    assert fill.contains([[1.5, 1.5, 1.3]])[0] and not fill.contains([[1.5, 1.5, 0.35]])[0]
    # The cupboard's inside (a closed box) is never reached nor measured.
    inside = np.array([[3.5, 0.5, 1.25]])
    assert not fill.contains(inside)[0]
    i, j, k = (np.argmin(np.abs(a - v)) for a, v in zip(fill.axes, inside[0]))
    assert np.isnan(fill.clearance_grid[i, j, k])
    # Exactly the lattice's free cells (by the clearance of every one) outside the cupboard:
    # the fill misses none it can reach.
    grid = np.stack(np.meshgrid(*fill.axes, indexing="ij"), axis=-1).reshape(-1, 3)
    free = mesh.distance(grid) - body >= margin
    in_cupboard = (grid[:, 0] > 3.0) & (grid[:, 1] < 1.0)
    np.testing.assert_array_equal(fill.reachable.ravel(), free & ~in_cupboard)
    assert (free & in_cupboard).any()  # Free by distance, but closed off.
    # The plane fill is the same fill at one height.
    plane = FreeSpace(room, mesh, [0.5, 2.5, 1.45, 0.0], margin, spacing=spacing, body_radius=body)
    layer = fill.cells[fill.cells[:, 2] == np.argmin(np.abs(fill.zs - 1.45))][:, :2]
    np.testing.assert_array_equal(plane.cells, layer)


def test_no_free_space_or_a_start_outside_is_a_one_line_user_error(tmp_path):
    """A box 0.3 m wide has no cell with 0.1 m clearance for the body; a start beyond the
    radius' reach of the bounds leaves the fill no grid. Both are the user's start (or scene)
    and say so in one line, not as a traceback."""
    from nerfcbf_drake.errors import UserError

    closet = load_scene(
        write_box_room_obj(tmp_path, (0.0, 0.0, 0.0), (0.3, 0.3, 2.0), boxes=[], name="closet")
    )
    mesh = MeshDistance(closet.vertices, closet.triangles)
    with pytest.raises(UserError, match=r"closet: no free space .*--start") as error:
        FreeSpace(closet, mesh, [0.15, 0.15, 1.0, 0.0], 0.1, spacing=0.05)
    assert "\n" not in str(error.value)
    with pytest.raises(UserError, match=r"closet: the free-space fill's grid is empty"):
        FreeSpace(closet, mesh, [9.0, 9.0, 1.0, 0.0], 0.1, spacing=0.05, radius=1.0)


def test_fill_starts_from_the_nearest_free_cell_when_the_start_is_too_close(hall):
    mesh = MeshDistance(hall.vertices, hall.triangles)
    # 5 cm from the pillar's face: closer than body radius + margin.
    fill = FreeSpace(hall, mesh, [0.95, 0.0, 1.0, 0.0], 0.1, spacing=0.1, radius=1.5)
    assert len(fill.cells) > 100 and not fill.contains([[0.95, 0.0]])[0]
    with pytest.raises(ValueError, match="no free space"):
        FreeSpace(hall, mesh, [0.0, 0.0, 1.0, 0.0], 2.0, spacing=0.1, radius=1.0)


def test_scan_frames_and_work_scale_with_the_radius(corridor):
    start = [-28.0, 0.0, 1.0, 0.0]
    frames, times = {}, {}
    for r in (5.0, 10.0, 20.0):
        config = ScanConfig(scan_radius=r, spacing=0.6, n_yaws=4)
        t = time.perf_counter()
        poses = plan_scan_poses(corridor, config, start=start)
        times[r] = time.perf_counter() - t
        frames[r] = len(poses)
        x = poses[:, 0, 3]
        assert x.max() <= start[0] + r + 1e-9  # Nothing beyond the radius.
        assert x.max() > start[0] + r - 1.0  # ... and the radius is explored.
    # The corridor's explored area grows linearly with the radius, and so do the frames.
    np.testing.assert_allclose(frames[10.0] / frames[5.0], 2.0, rtol=0.2)
    np.testing.assert_allclose(frames[20.0] / frames[10.0], 2.0, rtol=0.15)
    print("scan planning time by radius (s):", {r: round(t, 2) for r, t in times.items()})


def test_default_radius_and_bad_radius(corridor, hall):
    assert default_scan_radius(corridor) == DEFAULT_MAX_SCAN_RADIUS  # 60 m diagonal, capped.
    room = load_scene(None)
    lo, hi = room.bounds
    np.testing.assert_allclose(scan_radius(room), np.linalg.norm(hi - lo))
    assert scan_radius(room, ScanConfig(scan_radius=2.0)) == 2.0
    with pytest.raises(ValueError, match="scan_radius"):
        scan_radius(room, ScanConfig(scan_radius=-1.0))
    # A 200 m hall plans only its neighbourhood: a small radius gives few viewpoints.
    points = plan_viewpoints(hall, ScanConfig(scan_radius=3.0), start=[-5.0, 0.0, 1.0, 0.0])
    assert 0 < len(points) and np.hypot(*(points[:, :2] - [-5.0, 0.0]).T).max() <= 3.0


@pytest.mark.slow
def test_monastery_scan_plans_its_neighbourhood_not_its_bounding_box():
    """pybullet's samurai.urdf (125 x 121 x 30 m): planning over the bounding box took ~8 min
    for 2.37 M frames; from the start out to the default 15 m it plans in seconds."""
    from pathlib import Path

    from nerfcbf_drake.nerf.build import robot_heights
    from nerfcbf_drake.scenes.scene import default_start_pose

    pybullet_data = pytest.importorskip("pybullet_data")
    scene = load_scene(Path(pybullet_data.getDataPath()) / "samurai.urdf")
    assert scan_radius(scene) == DEFAULT_MAX_SCAN_RADIUS
    t = time.perf_counter()
    poses = plan_scan_poses(scene, ScanConfig(), extra_heights=robot_heights(scene))
    elapsed = time.perf_counter() - t
    start = default_start_pose(scene)
    assert np.hypot(*(poses[:, :2, 3] - start[:2]).T).max() <= DEFAULT_MAX_SCAN_RADIUS + 1e-9
    assert 1_000 < len(poses) < 200_000, len(poses)  # Measured: 67,064.
    assert elapsed < 120.0, elapsed  # Measured: 2.7 s at load ~3, 12.9 s at ~12.
