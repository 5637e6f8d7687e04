"""The map's window (nerfcbf_drake/nerf/window.py): beyond a grid face behind which the scene
goes on, renders stop as at a wall; the window moves with the robot over a block archive that
gives back what left it, and unknown space comes in unknown."""

import numpy as np
import pytest
import torch

from nerfcbf_drake.nerf.depth_renderer import FastRenderConfig, close_faces
from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField
from nerfcbf_drake.nerf.map import NerfMap
from nerfcbf_drake.nerf.window import (
    BLOCK,
    BlockArchive,
    MapWindow,
    closed_faces,
    move_step,
    shift_grid,
)
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.slam.core import MappingConfig, NerfSlamCore

T = 0.12
CONFIG = FieldConfig(voxel_size=0.1, color_voxel_size=0.2, padding=0.0, truncation=T, beta=0.01)
CAMERA = PinholeCameraConfig(
    width=32, height=24, fx=20.0, fy=20.0, cx=16.0, cy=12.0, depth_max=3.0, far_clip=3.5
)


def test_block_archive_gives_back_what_it_kept_at_any_offset():
    rng = np.random.default_rng(0)
    archive = BlockArchive(2, fill=T)
    values = rng.uniform(-T, T, (2, 13, 11, 19)).astype(np.float32)
    known = rng.random((13, 11, 19)) < 0.7
    start = (-5, 3, 17)  # Not block-aligned, negative indices included.
    archive.store(values, known, start)
    v, k = archive.load(known.shape, start)
    np.testing.assert_array_equal(k, known)
    np.testing.assert_array_equal(v, values)
    # Around it: nothing known, the fill value.
    v, k = archive.load((4, 4, 4), (100, 100, 100))
    assert not k.any() and np.all(v == np.float32(T))
    # A later store replaces the overlap and keeps the rest.
    archive.store(np.zeros((2, 2, 2, 2), np.float32), np.ones((2, 2, 2), bool), (0, 4, 20))
    v, k = archive.load(known.shape, start)
    assert np.all(v[:, 5:7, 1:3, 3:5] == 0) and k[5:7, 1:3, 3:5].all()
    rest = np.ones(known.shape, bool)
    rest[5:7, 1:3, 3:5] = False
    np.testing.assert_array_equal(v[:, rest], values[:, rest])


def test_block_archive_keeps_free_space_as_set_entries_and_unknown_as_nothing():
    archive = BlockArchive(1, fill=T)
    n = 2 * BLOCK
    values = np.full((1, n, n, n), T, np.float32)
    known = np.ones((n, n, n), bool)
    known[:BLOCK] = False  # The lower blocks in z: never observed.
    values[0, -1, -1, -1] = 0.0  # One vertex near a surface: its block is stored.
    archive.store(values, known, (0, 0, 0))
    assert len(archive.blocks) == 1 and len(archive.free) == 3
    v, k = archive.load((n, n, n), (0, 0, 0))
    np.testing.assert_array_equal(k, known)
    np.testing.assert_array_equal(v, values)
    assert archive.nbytes < values.nbytes
    # With a tolerance, free space a hair below the fill is free too, and comes back at it.
    tolerant = BlockArchive(1, fill=T, tolerance=1e-3)
    near_fill = values.copy()
    near_fill[0, BLOCK:, :BLOCK, :BLOCK] = T - 5e-4
    near_fill[0, BLOCK:, BLOCK:, :BLOCK] = T - 2e-3  # Beyond the tolerance: stored.
    tolerant.store(near_fill, known, (0, 0, 0))
    assert len(tolerant.blocks) == 2 and len(tolerant.free) == 2
    v, _ = tolerant.load((n, n, n), (0, 0, 0))
    assert np.all(v[0, BLOCK:, :BLOCK, :BLOCK] == np.float32(T))
    np.testing.assert_array_equal(
        v[0, BLOCK:, BLOCK:, :BLOCK], near_fill[0, BLOCK:, BLOCK:, :BLOCK]
    )


@pytest.mark.parametrize("offset", [(8, 0, 0), (-16, 8, 0), (0, 0, -8), (40, 0, 0)])
def test_shift_grid_moves_entries_with_the_window(offset):
    grid = torch.arange(4 * 20 * 30, dtype=torch.float32).reshape(4, 20, 30)  # (z, y, x)
    out = shift_grid(grid, offset, -1.0)
    ox, oy, oz = offset
    for z, y, x in [(0, 0, 0), (3, 19, 29), (1, 10, 5), (2, 3, 20)]:
        src = (z + oz, y + oy, x + ox)
        inside = all(0 <= s < n for s, n in zip(src, grid.shape))
        assert out[z, y, x] == (grid[src] if inside else -1.0)


def test_closed_faces_are_those_the_scene_goes_on_behind():
    # A room's map spans its bounds plus padding: no face closed.
    assert not closed_faces([-0.1] * 3, [5.1, 4.1, 3.1], [0, 0, 0], [5, 4, 3]).any()
    closed = closed_faces([10, -0.1, -0.1], [30, 4.1, 3.1], [0, 0, 0], [100, 4, 3])
    np.testing.assert_array_equal(closed, [[True, True], [False, False], [False, False]])


def _open_map(scene_hi_x):
    """An observed, empty 4 x 3 x 2 m map at the origin; the scene reaches x = scene_hi_x."""
    field = SdfGridField([0, 0, 0], [4.0, 3.0, 2.0], CONFIG)
    observed = torch.ones(field.sdf.shape[2:], dtype=torch.bool)
    scene = {"name": "open", "bounds_lo": [0.0, 0.0, 0.0], "bounds_hi": [scene_hi_x, 3.0, 2.0]}
    return NerfMap(field, scene=scene, observed=observed)


def _looking_along_x(x):
    X = np.eye(4)
    X[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # Camera z along world x.
    X[:3, 3] = [x, 1.5, 1.0]
    return X


@pytest.mark.parametrize("backend", ["c", "torch"])
def test_a_closed_face_renders_as_a_wall_and_an_open_one_as_nothing(backend):
    X = _looking_along_x(2.0)
    for scene_hi, expect in ((4.0, np.inf), (20.0, 2.0)):
        nerf_map = _open_map(scene_hi)
        nerf_map.render_config = FastRenderConfig(backend=backend)
        depth = nerf_map.render_depth(X[None], CAMERA)[0]
        centre = depth[CAMERA.height // 2, CAMERA.width // 2]
        if np.isinf(expect):
            assert np.isinf(depth).all()
        else:
            # The wall is the last vertex layer (x = 4.0 m), reached within a voxel.
            assert 1.9 < centre < 2.0 + 1e-3
            assert nerf_map.render_min_depth(X[None], CAMERA)[0] <= centre + 1e-5


def test_close_faces_leaves_a_map_without_closed_faces_alone():
    sdf = torch.full((1, 1, 3, 4, 5), T)
    assert close_faces(sdf, np.zeros((3, 2), bool), T) is sdf
    out = close_faces(sdf, [[False, True], [False, False], [True, False]], T)
    assert torch.all(out[0, 0, :, :, -1] == -T) and torch.all(out[0, 0, 0] == -T)
    assert torch.all(out[0, 0, 1:, :, :-1] == T)


def test_move_step_keeps_the_colour_grid_on_its_lattice():
    assert move_step(CONFIG) == BLOCK  # 8 SDF voxels are 4 colour voxels.
    assert move_step(FieldConfig(voxel_size=0.04, color_voxel_size=0.12)) == 3 * BLOCK


def test_the_window_moves_away_and_back_losing_nothing():
    nerf_map = _open_map(40.0)
    field = nerf_map.field
    rng = np.random.default_rng(1)
    with torch.no_grad():
        field.sdf.uniform_(-T, T)
        field.color_grid.normal_()
    observed = torch.from_numpy(rng.random(field.sdf.shape[2:]) < 0.8)
    nerf_map.observed = observed.clone()
    before = (field.sdf.detach().clone(), field.color_grid.detach().clone(), field.origin.clone())
    probe = torch.tensor([[3.33, 1.2, 0.7], [2.05, 0.4, 1.9]])
    sdf_before = nerf_map.sdf(probe)
    window = MapWindow(nerf_map)
    entered = window.move(np.array([16, 0, 0])).entered
    np.testing.assert_allclose(field.origin.numpy(), [1.6, 0.0, 0.0], atol=1e-6)
    # What stayed in the window reads the same at the same world points.
    np.testing.assert_allclose(nerf_map.sdf(probe), sdf_before, atol=1e-6)
    nx = field.grid_shape[0]
    assert entered[:, :, nx - 16 :].all() and not entered[:, :, : nx - 16].any()
    # What entered was never observed: unknown.
    assert not nerf_map.observed[entered].any()
    assert torch.equal(nerf_map.observed[:, :, : nx - 16], observed[:, :, 16:])
    window.move(np.array([-16, 0, 0]))
    assert torch.equal(field.sdf.detach(), before[0])
    assert torch.equal(field.color_grid.detach(), before[1])
    assert torch.equal(field.origin, before[2])
    assert torch.equal(nerf_map.observed, observed)
    with pytest.raises(ValueError, match="multiple of 8"):
        window.move(np.array([3, 0, 0]))


def _cover(nerf_map, position, depth_max):
    """`NerfMap.cover` of the box a camera at `position` needs (`NerfSlamCore.cover`)."""
    reach = depth_max + nerf_map.field.config.truncation
    p = np.asarray(position, np.float64)
    return nerf_map.cover(p - reach, p + reach)


def test_the_window_follows_a_robot_to_a_closed_face_only():
    room = _open_map(4.0)
    assert _cover(room, [3.9, 1.5, 1.0], depth_max=3.0) is None and room.growths == 0
    nerf_map = _open_map(40.0)
    assert _cover(nerf_map, [0.5, 1.5, 1.0], depth_max=0.5) is None  # Far from the x face.
    moved = _cover(nerf_map, [3.5, 1.5, 1.0], depth_max=3.0)
    offset, entered = moved.offset, moved.entered
    # Re-centred on the robot in x, by whole steps; y and z span the scene: unmoved.
    assert offset[1] == offset[2] == 0 and offset[0] % BLOCK == 0 and offset[0] > 0
    lo, hi = nerf_map.field.bounds()
    assert abs(0.5 * (lo[0] + hi[0]) - 3.5) <= 0.5 * BLOCK * CONFIG.voxel_size
    assert entered.any()
    # Committed, the renderer sees the new window, its far face still closed.
    nerf_map.commit()
    assert torch.equal(nerf_map.renderer.origin, nerf_map.field.origin)
    assert nerf_map.closed_faces[0].tolist() == [True, True]


def test_slam_core_moves_the_window_and_carries_its_fusion_weights():
    nerf_map = _open_map(40.0)
    core = NerfSlamCore(nerf_map, CAMERA, mapping=MappingConfig(iterations_per_call=1))
    depth = np.full((CAMERA.height, CAMERA.width), np.inf, np.float32)
    color = np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8)
    X = _looking_along_x(1.0)
    core.add_keyframe(color, depth, X)
    core.map_step()
    assert core._trainer is not None
    weights = core.fusion.weights.clone()
    with torch.no_grad():  # Moments to follow: distinct values everywhere.
        core._trainer.grid_optimizers[0].state[0][0].uniform_(-1.0, 1.0)
    moments = core._trainer.grid_optimizers[0].state[0][0].clone()
    steps = core._trainer.grid_optimizers[0].steps
    assert not core.cover(X)  # 3 m from the closed face at x = 4 m; reach is 3.12 m.
    X2 = _looking_along_x(3.0)
    assert core.cover(X2)
    offset = nerf_map.grower.start
    assert offset[0] > 0
    # Weights move with their vertices; those that entered were never observed: weight 0.
    assert torch.equal(core.fusion.weights, shift_grid(weights, offset, 0.0))
    # So do the optimiser's moments (a fresh Adam would jump every vertex it touched by lr).
    m_after = core._trainer.grid_optimizers[0].state[0][0]
    assert torch.equal(m_after[0, 0], shift_grid(moments[0, 0], offset, 0.0))
    assert core._trainer.grid_optimizers[0].steps == steps
    # The committed renderer is the moved window's.
    assert torch.equal(nerf_map.renderer.origin, nerf_map.field.origin)
    assert core.map_step() is not None  # Training goes on, with a fresh optimiser.


def test_a_random_drive_of_window_moves_keeps_every_known_vertex_where_it_is():
    """Whatever path the window takes, each vertex it holds reads the world's value at its
    lattice position where the start window knew it, and unknown everywhere else."""
    nerf_map = _open_map(400.0)
    field = nerf_map.field
    rng = np.random.default_rng(2)
    nx, ny, nz = field.grid_shape
    with torch.no_grad():
        field.sdf.uniform_(-T, T)
    truth = field.sdf.detach()[0, 0].clone()
    observed = torch.from_numpy(rng.random((nz, ny, nx)) < 0.6)
    nerf_map.observed = observed.clone()
    window = MapWindow(nerf_map)
    for _ in range(12):
        offset = rng.integers(-3, 4, 3) * window.step
        offset[2] = 0
        window.move(offset)
        i0, j0, _ = window.start
        # Lattice index of each window vertex relative to the start window.
        xs, ys = torch.arange(nx) + int(i0), torch.arange(ny) + int(j0)
        inside_x, inside_y = (xs >= 0) & (xs < nx), (ys >= 0) & (ys < ny)
        expect_known = torch.zeros((nz, ny, nx), dtype=torch.bool)
        sub = observed[:, ys[inside_y]][:, :, xs[inside_x]]
        expect_known[:, inside_y.nonzero()[:, 0][:, None], inside_x.nonzero()[:, 0]] = sub
        assert torch.equal(nerf_map.observed, expect_known)
        values = field.sdf.detach()[0, 0]
        world = truth[:, ys[inside_y]][:, :, xs[inside_x]]
        here = values[:, inside_y.nonzero()[:, 0][:, None], inside_x.nonzero()[:, 0]]
        assert torch.equal(here[sub], world[sub])


def test_the_archive_keeps_colour_at_surfaces_only():
    """Colour features away from any surface (the empty map's) are not archived: they come
    back as zeros, while the SDF (free space, observed) comes back as it left."""
    nerf_map = _open_map(40.0)
    field = nerf_map.field
    with torch.no_grad():
        field.color_grid.normal_()
        field.sdf[0, 0, :, :, 5] = 0.0  # A wall at x = 0.5 m.
    before = field.color_grid.detach().clone()
    window = MapWindow(nerf_map)
    window.move(np.array([24, 0, 0]))  # The wall leaves the window...
    window.move(np.array([-24, 0, 0]))  # ...and comes back.
    colour = field.color_grid.detach()[0]
    # Colour vertices within a colour voxel of the wall (x = 0.4 .. 0.6 m: indices 1..3).
    np.testing.assert_array_equal(colour[:, :, :, 1:4].numpy(), before[0, :, :, :, 1:4].numpy())
    # x = 1.6 .. 2.2 m left the window too, in a colour block (8 colour vertices: indices
    # 8..15) without a surface: dropped. (Indices 4..7 share the wall's block: kept with it.)
    assert torch.all(colour[:, :, :, 8:12] == 0)
    np.testing.assert_array_equal(colour[:, :, :, 4:8].numpy(), before[0, :, :, :, 4:8].numpy())
    assert torch.all(field.sdf.detach()[0, 0, :, :, 5] == 0.0)


def test_the_long_hall_is_longer_than_a_build_explores(tmp_path):
    """The on-demand `long_hall` scene (diagrams.scene_generators): its map's grid, planned
    from the default start with the default 15 m radius, ends inside the hall, so that face
    is closed and the window has to follow a robot that drives down it."""
    from diagrams.scene_generators import build_scene
    from nerfcbf_drake.nerf.build import explored_bounds, robot_heights
    from nerfcbf_drake.nerf.scan import ScanConfig, plan_scan_poses
    from nerfcbf_drake.scenes.scene import load_scene

    scene = load_scene(build_scene("long_hall", tmp_path))
    lo, hi = scene.bounds
    np.testing.assert_allclose(hi - lo, [60.0, 3.0, 2.6], atol=1e-6)
    poses = plan_scan_poses(scene, ScanConfig(), 0, robot_heights(scene))
    box_lo, box_hi = explored_bounds(scene, poses, sensor_range=10.0, heights=robot_heights(scene))
    # 15 m of scan radius plus 10 m of range from x = 1 m: the box ends near x = 26 m.
    assert 20.0 < box_hi[0] < 27.0
    closed = closed_faces(box_lo, box_hi, lo, hi)
    assert closed[0].tolist() == [False, True] and not closed[1:].any()


@pytest.mark.slow
def test_closed_loop_the_robot_drives_on_past_the_build_and_stays_clear(tmp_path):
    """End to end, ground truth judging: a quick map of the long hall's first metres (scan
    radius 3 m: its grid ends near x = 14 m), the robot driving down the hall with NeRF
    foresight and live tracking. The window moves ahead of it, the robot gets past the end
    of the build's grid, and its swept body never touches the hall (true clearance > 0).
    From a start beyond that grid it drives too (the map starts from its first frame)."""
    from diagrams.scene_generators import build_scene
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.nerf.build import BuildConfig, build_map
    from nerfcbf_drake.nerf.checkpoint import save_map
    from nerfcbf_drake.nerf.scan import ScanConfig
    from nerfcbf_drake.scenes.scene import load_scene
    from nerfcbf_drake.sim.episode import run_episode

    obj = build_scene("long_hall", tmp_path)
    scene = load_scene(obj)
    nerf_map = build_map(
        scene,
        BuildConfig(
            scan=ScanConfig(scan_radius=3.0, max_frames=600),
            minutes=1.5,
            max_iterations=100,
            calibration_views=400,
            coverage_views=0,
        ),
        progress=False,
    )
    box_hi = nerf_map.field.bounds()[1][0]
    assert nerf_map.closed_faces[0].tolist() == [False, True] and box_hi < 16.0
    path = save_map(nerf_map, tmp_path / "hall_map.pt")
    config = TeleopConfig(
        scene=str(obj),
        map=str(path),
        predictor="nerf",
        policy="forward",
        duration=16.0,  # Past the grid's end (x 13.4 m) at 12.5 s, from x = 1 m.
        headless=True,
        mapping="inline",
    )
    metrics, systems = run_episode(config.validate())
    table = systems.logger.table()
    assert not metrics["collided"] and metrics["min_true_clearance_m"] > 0.0
    assert np.nanmax(table["slam_window_moves"]) >= 1
    assert np.max(table["x"]) > box_hi  # Past the grid the build made.
    # A start beyond the grid (a cached map is reused whatever start built it): the map
    # starts from the first frame there and the robot drives on, clear of the hall.
    start_x = box_hi + 6.0
    config = TeleopConfig(
        scene=str(obj),
        map=str(path),
        predictor="nerf",
        policy="forward",
        duration=8.0,
        headless=True,
        mapping="inline",
        start=[start_x, 0.0, 1.0, 0.0],
    )
    metrics, systems = run_episode(config.validate())
    table = systems.logger.table()
    assert systems.slam.bootstrapped
    assert not metrics["collided"] and metrics["min_true_clearance_m"] > 0.0
    assert np.max(table["x"]) > start_x + 3.0
    assert np.mean(table["slam_tracking_ok"]) > 0.8


@pytest.mark.parametrize("free_no_return", [True, False])
def test_no_return_pixels_open_unknown_space_only_where_the_build_counted_them(free_no_return):
    """Down a long hall the centre pixels return nothing (+inf): where the map's build counted
    such pixels as free (a grid cut out of a larger scene), a keyframe's no-return rays open
    the unobserved space they cross, and never touch what the map holds."""
    nerf_map = _open_map(40.0)
    nerf_map.metadata["free_no_return"] = free_no_return
    field = nerf_map.field
    with torch.no_grad():
        field.sdf.fill_(-T)
        field.sdf[0, 0, :, :, :20] = 0.05  # Mapped: near a surface, x < 2 m.
    observed = torch.zeros(field.sdf.shape[2:], dtype=torch.bool)
    observed[:, :, :20] = True
    nerf_map.observed = observed.clone()
    core = NerfSlamCore(nerf_map, CAMERA)
    assert core.free_depth == (pytest.approx(3.0 - T) if free_no_return else 0.0)
    before = field.sdf.detach().clone()
    depth = np.full((CAMERA.height, CAMERA.width), np.inf, np.float32)
    core.add_keyframe(
        np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8), depth, _looking_along_x(0.5)
    )
    after = field.sdf.detach()[0, 0]
    assert torch.equal(after[:, :, :20], before[0, 0, :, :, :20])  # What it held: untouched.
    assert torch.equal(nerf_map.observed[:, :, :20], observed[:, :, :20])
    opened = nerf_map.observed[:, :, 20:] & ~observed[:, :, 20:]
    if free_no_return:
        # Ahead within depth_max - truncation: opened as free space.
        assert opened.any() and torch.all(after[:, :, 20:][opened] == T)
        i = int(round((0.5 + 2.0 - 0.0) / CONFIG.voxel_size))  # 2 m ahead, on the axis.
        assert nerf_map.observed[10, 15, i]
    else:
        assert not opened.any()
