"""A map sized to what the robot explores: its grid covers the scan's viewpoints
plus the sensor range, up to what the robot's cameras can see, not the scene's bounding box;
the scan's frames and the grid's voxels fit the build's memory budget; a room-sized scene
builds as before."""

import numpy as np
import pytest
from box_rooms import write_box_room_obj

from nerfcbf_drake.nerf.build import (
    BASE_BYTES,
    BYTES_PER_VERTEX,
    MIN_FRAMES,
    VIEW_HALF_ANGLE,
    BuildConfig,
    build_field_config,
    explored_bounds,
    explored_field_config,
    grid_vertices,
    plan_build,
    robot_heights,
)
from nerfcbf_drake.nerf.field import SdfGridField
from nerfcbf_drake.nerf.map import NerfMap
from nerfcbf_drake.nerf.scan import ScanConfig, plan_scan_poses, render_frames
from nerfcbf_drake.scenes.scene import load_scene


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """A 60 m long, 3 m wide, 20 m tall empty corridor, explored from its middle."""
    path = write_box_room_obj(
        tmp_path_factory.mktemp("corridor"),
        (-30.0, -1.5, 0.0),
        (30.0, 1.5, 20.0),
        boxes=[],
        name="corridor",
    )
    return load_scene(path)


@pytest.fixture(scope="module")
def hall(tmp_path_factory):
    """A 40 x 40 m hall, 3 m tall, with one pillar."""
    path = write_box_room_obj(
        tmp_path_factory.mktemp("hall"),
        (-20.0, -20.0, 0.0),
        (20.0, 20.0, 3.0),
        boxes=[((1.0, -0.5, 0.0), (2.0, 0.5, 3.0), (0.5, 0.5, 0.5))],
        name="hall",
    )
    return load_scene(path)


@pytest.fixture(scope="module")
def box_room(tmp_path_factory):
    return load_scene(write_box_room_obj(tmp_path_factory.mktemp("box")))


def test_grid_covers_the_viewpoints_plus_the_sensor_range_below_the_view_cap(corridor):
    config = ScanConfig(scan_radius=4.0, n_heights=1)
    poses = plan_scan_poses(corridor, config, start=[0.0, 0.0, 1.0, 0.0])
    lo, hi = explored_bounds(corridor, poses, 3.0, heights=[1.0])
    xy = poses[:, :2, 3]
    np.testing.assert_allclose(lo[:2], np.maximum(xy.min(0) - 3.0, [-30.0, -1.5]))
    np.testing.assert_allclose(hi[:2], np.minimum(xy.max(0) + 3.0, [30.0, 1.5]))
    assert hi[0] < 8.0 and lo[0] > -8.0  # Not the 60 m of the bounding box.
    np.testing.assert_allclose(lo[2], 0.0)  # The floor.
    np.testing.assert_allclose(hi[2], 1.0 + 3.0 * np.tan(VIEW_HALF_ANGLE))  # Not the 20 m roof.
    # Without a robot height, the highest viewpoint caps it.
    _, hi2 = explored_bounds(corridor, poses, 3.0)
    np.testing.assert_allclose(hi2[2], poses[:, 2, 3].max() + 3.0 * np.tan(VIEW_HALF_ANGLE))


def test_over_a_flat_scene_the_grid_reaches_above_the_cameras(tmp_path):
    """A ground plane's bounds are 0 m tall: cut to them, the grid held no free space around
    the cameras (pybullet's stadium: the start lay outside the map, tracking judged the map to
    disagree with 91 % of the view). It now reaches CAMERA_HEADROOM above them."""
    from nerfcbf_drake.nerf.build import CAMERA_HEADROOM

    path = tmp_path / "ground.obj"
    path.write_text(
        "v -30 -30 0\nv 30 -30 0\nv 30 30 0\nv -30 30 0\nvn 0 0 1\n"
        "f 1//1 2//1 3//1\nf 1//1 3//1 4//1\n"
    )
    ground = load_scene(path)
    poses = plan_scan_poses(
        ground, ScanConfig(scan_radius=3.0, n_heights=1), start=[0.0, 0.0, 1.0, 0.0]
    )
    lo, hi = explored_bounds(ground, poses, 10.0, heights=[1.0])
    np.testing.assert_allclose([lo[2], hi[2]], [0.0, 1.0 + CAMERA_HEADROOM])
    m = NerfMap.for_scene(ground, build_field_config(), bounds=(lo, hi))
    assert m.covers([0.0, 0.0, 1.0])


def test_a_room_within_reach_keeps_its_exact_bounds_and_build(box_room):
    config = BuildConfig()
    poses, field_config, (lo, hi) = plan_build(box_room, config, progress=False)
    assert field_config is config.field
    assert np.array_equal(lo, box_room.bounds[0]) and np.array_equal(hi, box_room.bounds[1])
    np.testing.assert_array_equal(
        poses, plan_scan_poses(box_room, config.scan, extra_heights=robot_heights(box_room))
    )
    m = NerfMap.for_scene(box_room, field_config, bounds=(lo, hi))
    assert m.field.grid_shape == SdfGridField(*box_room.bounds, field_config).grid_shape


def test_field_config_coarsens_to_the_vertex_budget_keeping_ratios():
    base = build_field_config()
    lo, hi = np.zeros(3), np.array([40.0, 30.0, 8.0])
    assert grid_vertices(lo, hi, base) > 100_000_000
    coarse = explored_field_config(base, lo, hi, 20_000_000)
    assert grid_vertices(lo, hi, coarse) <= 20_000_000
    # The smallest whole centimetre that fits: one less would not.
    finer = explored_field_config(base, lo, hi, grid_vertices(lo, hi, coarse) - 1)
    assert finer.voxel_size == pytest.approx(coarse.voxel_size + 0.01)
    scale = coarse.voxel_size / base.voxel_size
    assert scale > 1
    for name in ("color_voxel_size", "truncation", "padding"):
        assert getattr(coarse, name) == pytest.approx(getattr(base, name) * scale)
    assert coarse.beta == base.beta
    assert explored_field_config(base, lo, lo + 1.0, 20_000_000) is base
    # grid_vertices counts what SdfGridField allocates.
    f = SdfGridField(lo, [3.0, 2.0, 1.0], coarse)
    assert grid_vertices(lo, [3.0, 2.0, 1.0], coarse) == int(np.prod(f.grid_shape))


def test_frame_budget_replans_a_coarser_grid_of_viewpoints(corridor):
    config = ScanConfig(scan_radius=6.0, n_heights=1)
    start = [0.0, 0.0, 1.0, 0.0]
    full = plan_scan_poses(corridor, config, start=start)
    capped = plan_scan_poses(
        corridor, ScanConfig(scan_radius=6.0, n_heights=1, max_frames=len(full) // 4), start=start
    )
    assert len(full) // 8 < len(capped) <= len(full) // 4
    # Still spread over the whole explored stretch, not its first quarter.
    span = np.ptp(full[:, 0, 3]), np.ptp(capped[:, 0, 3])
    assert span[1] > 0.8 * span[0], span
    with pytest.raises(ValueError, match="max_frames"):
        plan_scan_poses(corridor, ScanConfig(max_frames=-1), start=start)


@pytest.mark.slow
def test_build_plan_fits_the_memory_budget(hall):
    config = BuildConfig(scan=ScanConfig(scan_radius=5.0), memory_gib=1.5)
    poses, field_config, (lo, hi) = plan_build(hall, config, progress=False)
    vertices = grid_vertices(lo, hi, field_config)
    assert field_config.voxel_size > config.field.voxel_size
    assert BYTES_PER_VERTEX * vertices <= 0.5 * 1.5 * 2**30
    frame_bytes = 240 * 136 * 7
    assert BASE_BYTES + BYTES_PER_VERTEX * vertices + frame_bytes * len(poses) <= 1.5 * 2**30
    full = plan_scan_poses(hall, config.scan, extra_heights=robot_heights(hall))
    assert MIN_FRAMES <= len(poses) < len(full)
    # A block build keeps the configured voxel, unless it takes the dense grid's fit
    # (`fit_voxel`: a map built on first use).
    for fit, voxel in ((False, config.field.voxel_size), (True, field_config.voxel_size)):
        blocks = BuildConfig(
            scan=ScanConfig(scan_radius=5.0), memory_gib=1.5, storage="blocks", fit_voxel=fit
        )
        _, block_config, _ = plan_build(hall, blocks, progress=False)
        assert block_config.voxel_size == pytest.approx(voxel)
        assert block_config.truncation == pytest.approx(
            config.field.truncation * voxel / config.field.voxel_size
        )
    with pytest.raises(ValueError, match="memory_gib 0.7 leaves room"):
        plan_build(
            hall, BuildConfig(scan=ScanConfig(scan_radius=5.0), memory_gib=0.7), progress=False
        )
    with pytest.raises(ValueError, match="memory_gib"):
        plan_build(hall, BuildConfig(memory_gib=0.0), progress=False)


def test_map_covers_only_its_grid(corridor):
    m = NerfMap.for_scene(
        corridor, build_field_config(), bounds=([-4.0, -1.5, 0.0], [4.0, 1.5, 3.0])
    )
    lo, hi = m.field.bounds()
    inside = m.covers(
        [[0.0, 0.0, 1.0], [lo[0] + 1e-3, 0.0, 1.0], [-10.0, 0.0, 1.0], [0.0, 0.0, 5.0]]
    )
    np.testing.assert_array_equal(inside, [True, True, False, False])
    assert m.covers([0.0, 0.0, 1.0]).shape == (1,)


class _PoseRenderer:
    """Renders each pose as images filled with its translation's x (depth) and y (colour)."""

    def render_depth(self, X):
        return np.broadcast_to(X[:, 0, 3, None, None], (len(X), 2, 3)).astype(np.float32)

    def render_color(self, X):
        values = np.broadcast_to(X[:, 1, 3, None, None, None], (len(X), 2, 3, 3))
        return values.astype(np.uint8)


def test_render_frames_puts_every_batch_at_its_poses_and_refuses_no_poses():
    poses = np.tile(np.eye(4), (7, 1, 1))
    poses[:, 0, 3] = np.arange(7) * 0.5
    poses[:, 1, 3] = np.arange(7) + 10
    depths, colors = render_frames(_PoseRenderer(), poses, batch=3)
    assert depths.shape == (7, 2, 3) and depths.dtype == np.float32
    assert colors.shape == (7, 2, 3, 3) and colors.dtype == np.uint8
    np.testing.assert_allclose(depths[:, 0, 0], np.arange(7) * 0.5)
    np.testing.assert_array_equal(colors[:, 1, 2, 0], np.arange(7) + 10)
    with pytest.raises(ValueError, match="no poses"):
        render_frames(_PoseRenderer(), np.zeros((0, 4, 4)))
