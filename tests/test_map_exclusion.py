"""A region left out of a map build (`ScanConfig.exclude_boxes`): never observed, never trained,
an obstacle for the filter until online mapping sees it."""

import numpy as np
import pytest
from box_rooms import small_box_scene

from diagrams import build_room1_map
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.nerf.build import BuildConfig, build_map
from nerfcbf_drake.nerf.scan import (
    ExcludeBox,
    ScanConfig,
    camera_pose,
    exclude_pixels,
    in_excluded_boxes,
    scan_camera_config,
)
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.slam.core import NerfSlamCore

# Around the box room's table (x 0.8..1.4, y -0.6..0.2, z 0..0.75), axis-aligned.
TABLE_REGION = ExcludeBox(center=[1.1, -0.2, 0.65], size=[1.2, 1.4, 1.3])


def _small_build(boxes, calibration_views=100):
    """The test map of `box_rooms.small_box_map` (same scan and budget), with `boxes`. A
    left-out region makes the margin calibration's min-range renders slow: the tests that
    read no margin take fewer views."""
    config = BuildConfig(
        minutes=2.0,
        max_iterations=40,
        eval_every=10**6,
        n_heldout=4,
        scan=ScanConfig(
            spacing=0.6, n_yaws=6, width=120, height=68, fx=60.0, exclude_boxes=list(boxes)
        ),
        calibration_views=calibration_views,
        coverage_views=0,
        margin_confidence=0.0,
    )
    return build_map(small_box_scene(), config, progress=False), config


@pytest.fixture(scope="module")
def maps():
    """(map without exclusion, map with TABLE_REGION left out, the latter's config)."""
    full, _ = _small_build([], calibration_views=30)
    region, config = _small_build([TABLE_REGION], calibration_views=30)
    return full, region, config


def test_exclude_pixels_are_the_rays_that_enter_the_box():
    """Against a brute-force march (5 mm steps from the camera to the measured depth): every
    marched ray inside the (yawed) box is excluded, and the slab test adds only grazing rays;
    a camera inside the box loses every pixel; no box excludes nothing."""
    scene, cam = small_box_scene(), scan_camera_config(ScanConfig(width=120, height=68, fx=60.0))
    box = ExcludeBox(center=[1.1, -0.2, 0.6], size=[0.8, 1.0, 1.0], yaw=0.4)
    X = np.stack(
        [
            camera_pose([-1.0, 0.1, 1.0], 0.0, 0.2),
            camera_pose([1.8, 1.0, 1.2], -2.4),
            camera_pose([1.1, -0.2, 0.6], 1.0),
        ]
    )  # The last one inside the box.
    depths = SceneRenderer(scene, cam).render_depth(X)
    excluded = exclude_pixels(depths, X, cam, [box])
    rays = cam.pixel_rays().reshape(-1, 3)

    def marched(k, pixels, step, slack=0.0):
        t = np.arange(0.0, 6.0, step)
        p = X[k][:3, 3] + (t[None, :, None] * rays[pixels][:, None, :]) @ X[k][:3, :3].T
        d = depths[k].reshape(-1)[pixels]
        return (box.contains(p) & (t[None, :] <= d[:, None] + slack)).any(axis=1)

    for k in range(2):
        n = depths[k].size
        inside = np.concatenate(
            [marched(k, np.arange(i, min(i + 2048, n)), 0.005) for i in range(0, n, 2048)]
        )
        flat = excluded[k].reshape(-1)
        assert inside.sum() > 200  # The box is well in view of both cameras.
        assert not (inside & ~flat).any()
        # What the 5 mm march missed are grazing rays: a 0.5 mm march finds them inside
        # (up to 1 mm past the depth: rays that end on the box's face).
        extra = np.nonzero(flat & ~inside)[0]
        assert len(extra) <= 0.05 * inside.sum()
        assert marched(k, extra, 0.0005, slack=0.001).all()
    assert excluded[2].all()
    assert not exclude_pixels(depths, X, cam, []).any()
    assert in_excluded_boxes(np.array([box.center, [0.0, 0.0, 0.0]]), [box]).tolist() == [
        True,
        False,
    ]


@pytest.mark.slow
def test_a_build_leaves_the_region_unobserved_and_the_rest_as_it_was(maps):
    full, region, _ = maps
    points = region.field.vertex_points().numpy()
    inside = in_excluded_boxes(points, [TABLE_REGION])
    assert inside.sum() > 1000
    observed, observed_full = region.observed.numpy(), full.observed.numpy()
    assert observed_full[inside].mean() > 0.2  # The full build does observe the region...
    assert not observed[inside].any()  # ...this one nothing of it.
    assert not (observed & ~observed_full).any()  # Leaving out never observes more.
    # Far from the box and not behind it (x < -0.5; the box is at x > 0.5): as observed as
    # with the full scan, bar the few vertices only rays through the box reached.
    far = points[..., 0] < -0.5
    assert observed[far].sum() >= 0.995 * observed_full[far].sum()
    assert region.metadata["exclude_boxes"] == [
        {"center": [1.1, -0.2, 0.65], "size": [1.2, 1.4, 1.3], "yaw": 0.0}
    ]
    assert 0.0 < region.metadata["excluded_pixel_fraction"] < 0.5


@pytest.mark.slow
def test_a_camera_inside_the_left_out_region_sees_an_obstacle_at_the_lens(maps):
    """A ray starting in unobserved (solid) space meets no surface crossing and would render
    as free; a map with regions left out reads such views as blocked (depth 0), image, min
    depth, min range and rig groups alike. A map without the boxes renders as before."""
    full, region, _ = maps
    cam = cbf_camera_config()
    # Above the table inside the region, and outside it.
    X = planar_poses_to_X_WC([[1.1, -0.2, 1.0, 0.0], [-1.0, -0.2, 0.5, 0.0]])
    assert region.blocks_inside_unobserved and not full.blocks_inside_unobserved
    raw = region.renderer.render(X, cam)[0].numpy()
    assert raw[0].min() > 0.3  # Unmasked: nothing at the lens, the solid start unseen.
    depth = region.render_depth(X, cam)
    assert (depth[0] == 0.0).all()
    np.testing.assert_array_equal(depth[1], raw[1])
    mins = region.render_min_depth(X, cam)
    assert mins[0] == 0.0
    assert mins[1] == region.renderer.render_min_depth(X[1:], cam)[0] > 0.5  # Unchanged.
    assert region.render_min_range(X, cam)[0] == 0.0
    np.testing.assert_array_equal(region.render_min_depth(X, cam, group=2), [0.0])
    np.testing.assert_array_equal(
        full.render_depth(X, cam), full.renderer.render(X, cam)[0].numpy()
    )


@pytest.mark.slow
def test_recarving_keeps_the_region_left_out(maps):
    """`--calibrate-only` on a map without an observed grid carves one from its own scan: for a
    map built with a region left out, the same grid as its build's."""
    _, region, config = maps
    built = region.observed
    region.observed = None
    try:
        build_room1_map.carve_from_own_scan(region, small_box_scene(), config)
        np.testing.assert_array_equal(region.observed.numpy(), built.numpy())
    finally:
        region.observed = built


@pytest.mark.slow
def test_pixels_that_reach_the_left_out_region_are_unexplored_and_a_wrong_pose_is_not(maps):
    """`NerfSlamCore.unexplored_pixels`: looking at the table region from x = -1, the pixels
    whose render ends at the region's boundary (no nearer than the true return) are
    unexplored, the walls beside it not; with the full map nothing is. A pose 20 cm off
    (the true depth rendered from elsewhere) in the full map: its render meets mapped
    surfaces first, so none of its pixels count as unexplored (a jump stays visible)."""
    full, region, _ = maps
    scene, cam = small_box_scene(), cbf_camera_config()
    renderer = SceneRenderer(scene, cam)
    X = planar_poses_to_X_WC([[-1.0, -0.2, 0.5, 0.0]])
    depth = renderer.render_depth(X)[0]
    core = NerfSlamCore(region, cam)
    unexplored = core.unexplored_pixels(depth, region.render_depth(X, cam)[0], X[0])
    centre = (cam.height // 2, cam.width // 2)
    assert unexplored[centre]  # The table, behind the region's boundary.
    assert 0.05 < unexplored.mean() < 0.9, unexplored.mean()
    assert not unexplored[:, :3].any() and not unexplored[:, -3:].any()  # Side walls.
    full_core = NerfSlamCore(full, cam)
    assert not full_core.unexplored_pixels(depth, full.render_depth(X, cam)[0], X[0]).any()
    wrong = planar_poses_to_X_WC([[-1.0, 0.0, 0.5, 0.0]])
    assert not full_core.unexplored_pixels(depth, full.render_depth(wrong, cam)[0], wrong[0]).any()


@pytest.mark.slow
def test_driving_at_a_region_the_build_left_out_the_robot_maps_it_and_drives_on(tmp_path):
    """The box room with its whole far half (x > 0, the table and the far wall) left out of
    the map, the robot at x = -1.2 facing it, forward at 1 m/s, NeRF foresight, live SLAM
    with inline mapping, front camera: the tracked view reaches only unexplored space at
    first. Before the unexplored-space rule the inlier fraction was 0.02, tracking unhealthy
    from the first frame and the robot braked at x = -1.2 for good; then the first frame was
    unverified (the motion model held the pose the robot was given) and became a keyframe
    that opened the region. Now that frame starts the map before it is tracked
    (`NerfSlam._bootstrap_unmapped_start`: fewer than `min_mapped_points` of its returns
    reach mapped space), so it is tracked against what it fused and verified, and the robot
    drives on into the region (to x > 0.5, true clearance > 0, no fault)."""
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.nerf.checkpoint import save_map
    from nerfcbf_drake.sim.episode import run_episode
    from nerfcbf_drake.slam.health import SLAM_HEALTH_NAMES

    far_half = ExcludeBox(center=[1.25, 0.0, 1.25], size=[2.5, 3.4, 2.8])
    region, _ = _small_build([far_half])
    observed_before = float(region.observed.float().mean())
    config = TeleopConfig(
        policy="forward",
        scene=str(small_box_scene().path),
        map=str(save_map(region, tmp_path / "far_half.pt")),
        mapping="inline",
        rig="front",
        start=[-1.2, -0.2, 1.0, 0.0],
        robot="single",
        headless=True,
        duration=3.0,
    )
    metrics, systems = run_episode(config, scene=small_box_scene())
    rows = np.array(systems.slam.health_rows)
    name = {n: i for i, n in enumerate(SLAM_HEALTH_NAMES)}
    assert systems.slam.bootstrapped
    assert rows[0, name["unexplored_fraction"]] < 0.2 and rows[0, name["unverified"]] == 0.0
    np.testing.assert_array_equal(rows[:, name["tracking_ok"]], 1.0)
    assert rows[-10:, name["unverified"]].max() == 0.0  # Verified again once mapped.
    assert metrics["fault_steps"] == 0 and not metrics["collided"]
    assert metrics["min_true_clearance_m"] > 0.0
    assert metrics["tracking_max_error_m"] < 0.03
    x = np.asarray(systems.logger.table()["x"])
    assert x[-1] > 0.5, x[-1]  # Into the region (its boundary was at x = 0).
    assert float(systems.slam.core.map.observed.float().mean()) > observed_before + 0.1


@pytest.mark.slow
def test_the_left_out_region_is_an_obstacle_until_online_mapping_sees_it(maps):
    """Looking +x at the table from x = -1: the full map predicts the table (~1.8 m), the map
    without the region its boundary (at or before x = 0.5, 1.5 m), never farther than the truth;
    once
    SLAM keyframes have seen it, the table again. (Runs last: it maps into the fixture's map.)"""
    full, region, _ = maps
    scene, cam = small_box_scene(), cbf_camera_config()
    renderer = SceneRenderer(scene, cam)
    query = planar_poses_to_X_WC([[-1.0, -0.2, 0.5, 0.0]])
    centre = (cam.height // 2, cam.width // 2)
    true = renderer.render_depth(query)[0]
    assert true[centre] == pytest.approx(1.8, abs=0.02)
    assert full.render_depth(query, cam)[0][centre] == pytest.approx(1.8, abs=0.05)
    left_out = region.render_depth(query, cam)[0]
    # At or in front of the box's face (x = 0.5): the space next to it was only ever seen
    # by rays that went on into the box, so the observed boundary lies a little nearer.
    assert 1.2 < left_out[centre] < 1.53, left_out[centre]
    assert region.render_min_depth(query, cam)[0] <= true[true > 0].min() + 0.02

    core = NerfSlamCore(region, cam)
    X = planar_poses_to_X_WC([[-1.0, y, z, 0.0] for y in (-0.6, -0.2, 0.2) for z in (0.4, 0.9)])
    for x, d in zip(X, renderer.render_depth(X)):
        core.add_keyframe(np.zeros(d.shape + (3,), np.uint8), d, x)
    region.commit()
    assert region.render_depth(query, cam)[0][centre] == pytest.approx(true[centre], abs=0.05)


@pytest.mark.parametrize(
    "values, needle",
    [
        (["1", "2", "3", "1", "1"], "needs 6 or 7 numbers"),
        (["1", "2", "3", "1", "0", "1"], "size must be 3 finite numbers > 0"),
        (["1", "2", "nan", "1", "1", "1"], "center must be 3 finite numbers"),
        (["1", "2", "3", "1", "1", "1", "inf"], "yaw must be finite"),
    ],
)
def test_bad_exclude_boxes_are_one_line_errors(tmp_path, capsys, values, needle):
    assert build_room1_map.main(["--exclude-box", *values, "--out", str(tmp_path / "m.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --exclude-box #1") and needle in err and "\n" not in err
    with pytest.raises(UserError, match=r"scan.exclude_boxes\[0\]"):
        build_map(
            small_box_scene(),
            BuildConfig(
                scan=ScanConfig(
                    exclude_boxes=[ExcludeBox(center=[0.0, 0.0, 0.0], size=[1.0, -1.0, 1.0])]
                )
            ),
            progress=False,
        )
