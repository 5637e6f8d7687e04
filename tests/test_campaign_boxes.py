"""Campaigns in a world that changed after mapping: boxes per episode (campaign.boxes,
scene_boxes), reproducible, in free space, in the robot's way, scored and replayed with them."""

import json
import logging
import math

import numpy as np
import pytest

from nerfcbf_drake.campaign.boxes import (
    AHEAD_M,
    BOTTOM_BELOW_ROBOT_M,
    FOOTPRINT_M,
    TOP_ABOVE_ROBOT_M,
    clear_of_room,
    nominal_path,
)
from nerfcbf_drake.campaign.config import FAMILIES, CampaignConfig
from nerfcbf_drake.campaign.generator import EpisodeGenerator, teleop_config
from nerfcbf_drake.campaign.results import read_results
from nerfcbf_drake.campaign.runner import run_campaign
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.evaluation.collision import scene_distance
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.scenes.boxes import (
    SceneBox,
    add_boxes,
    box_triangles,
    footprint_distance,
    scene_with_boxes,
)
from nerfcbf_drake.scenes.scene import load_scene
from tests.test_campaign import _config, write_room_with_block


@pytest.fixture(scope="module")
def block_room(tmp_path_factory):
    return str(write_room_with_block(tmp_path_factory.mktemp("boxes") / "block_room.obj"))


def _box(b):
    return SceneBox(b["center"], b["size"], b["yaw"])


def _room_points_inside(scene, box, per_edge=40):
    """Points of the room's surface inside `box`, sampled densely on the triangles near it
    (barycentric grid): an independent check of `clear_of_room`."""
    v, t = box_triangles(box)
    lo, hi = v.min(axis=0), v.max(axis=0)
    tri = scene.vertices[scene.triangles]
    near = np.all((tri.min(axis=1) <= hi) & (tri.max(axis=1) >= lo), axis=1)
    k = np.arange(per_edge + 1) / per_edge
    a, b = np.meshgrid(k, k, indexing="ij")
    keep = a + b <= 1.0
    w = np.stack([a[keep], b[keep], 1.0 - a[keep] - b[keep]], axis=1)  # (S, 3).
    points = np.einsum("sk,fkj->fsj", w, tri[near]).reshape(-1, 3)
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    d = points - np.asarray(box.center)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    return points[np.all(np.abs(local) < 0.5 * np.asarray(box.size) - 1e-6, axis=1)]


# ------------------------------------------------------------------------------------------
# The scene with boxes.


def test_add_boxes_puts_a_box_in_the_rendered_world_and_the_ground_truth(block_room):
    from nerfcbf_drake.nerf.map import scene_info
    from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
    from nerfcbf_drake.sensing.drake_render import SceneRenderer

    room = load_scene(block_room)
    box = SceneBox([-1.0, 0.0, 1.0], [0.4, 0.6, 1.0], 0.0)
    changed = add_boxes(room, [box])
    assert changed.name == room.name and changed.path == room.path  # Its map is found as before.
    assert len(room.geometries) == 1 and room.extra.get("boxes") is None  # Unchanged.
    # Ground truth: 0.3 m from the box's near face (x = -1.2); 1 m from the floor without it.
    point = np.array([[-1.5, 0.0, 1.0]])
    np.testing.assert_allclose(scene_distance(changed).distance(point)[0], 0.3, atol=1e-12)
    np.testing.assert_allclose(scene_distance(room).distance(point)[0], 1.0, atol=1e-12)
    # Rendered: facing +x from x = -2.5 the camera sees the box's face at 1.3 m (the block's
    # face at x = 0.5, 3 m, without it).
    X = planar_poses_to_X_WC(np.array([[-2.5, 0.0, 1.0, 0.0]]))
    camera = cbf_camera_config()
    depth = SceneRenderer(changed, camera).render_depth(X)[0]
    before = SceneRenderer(room, camera).render_depth(X)[0]
    h, w = depth.shape
    np.testing.assert_allclose(depth[h // 2, w // 2], 1.3, atol=2e-3)
    np.testing.assert_allclose(before[h // 2, w // 2], 3.0, atol=2e-3)
    # A campaign worker's variant: the room's render engine cloned with the box put in renders
    # the same image as the scene registered from scratch.
    from nerfcbf_drake.campaign.runner import SceneCache

    cache = SceneCache()
    cache._scenes[block_room] = room
    raw = [{**box.as_dict(), "in_way": True}]
    variant, engine = cache.with_boxes(block_room, raw)
    assert cache.with_boxes(block_room, raw)[0] is variant  # Cached.
    np.testing.assert_allclose(
        SceneRenderer(variant, camera, render_engine=engine).render_depth(X)[0], depth
    )
    np.testing.assert_allclose(
        SceneRenderer(room, camera, render_engine=cache.render_engine(block_room)).render_depth(X)[
            0
        ],
        before,
    )  # The room's own engine is left without the box.
    # The map's view of the scene: same file, another content (an earlier version).
    a, b = scene_info(room), scene_info(changed)
    assert a["sha256"] != b["sha256"] and b["file"] == "block_room.obj + 1 box"
    assert a["bounds_lo"] == b["bounds_lo"] and a["bounds_hi"] == b["bounds_hi"]
    # scene_with_boxes: the same boxes give the scene itself, other ones are an error.
    assert scene_with_boxes(changed, [box]) is changed
    assert scene_with_boxes(room, []) is room
    with pytest.raises(ValueError, match="other boxes"):
        scene_with_boxes(changed, [SceneBox([1.0, 1.0, 1.0], [0.2, 0.2, 0.2])])


def test_teleop_config_rejects_a_bad_box():
    from nerfcbf_drake.config import TeleopConfig

    with pytest.raises(UserError, match=r"boxes\[0\].size"):
        TeleopConfig(boxes=[SceneBox([0, 0, 0], [0.2, -1.0, 0.3])]).validate()
    with pytest.raises(UserError, match=r"boxes\[1\].center"):
        TeleopConfig(
            boxes=[SceneBox([0, 0, 0], [0.2, 0.2, 0.3]), SceneBox([0, 0], [0.2, 0.2, 0.3])]
        ).validate()


def test_clear_of_room_finds_a_box_cutting_a_surface(block_room):
    room = load_scene(block_room)
    v, t = room.vertices, room.triangles
    assert clear_of_room(SceneBox([-1.5, 0.0, 1.0], [0.5, 0.5, 1.0], 0.4), v, t)
    # 1 cm into the block's face (x = 0.5), rotated 45 degrees: only its edge reaches in.
    cut = SceneBox([0.5 - 0.3 * math.sqrt(2) + 0.01, 0.0, 1.0], [0.6, 0.6, 0.5], math.pi / 4)
    assert len(_room_points_inside(room, cut)) > 0 and not clear_of_room(cut, v, t, gap=0.0)
    # 1 cm short of it: clear without a gap, not with the default 5 cm.
    short = SceneBox([0.5 - 0.3 * math.sqrt(2) - 0.01, 0.0, 1.0], [0.6, 0.6, 0.5], math.pi / 4)
    assert clear_of_room(short, v, t, gap=0.0) and not clear_of_room(short, v, t)
    # Enclosing the block's corner (vertices inside, faces crossing).
    assert not clear_of_room(SceneBox([1.7, 0.6, 1.0], [0.3, 0.3, 0.3], 0.0), v, t)
    # Through the ceiling.
    assert not clear_of_room(SceneBox([-1.5, 0.0, 2.3], [0.3, 0.3, 0.5], 0.0), v, t)
    # The test is about surfaces: a box inside the closed block touches none (the placer never
    # centres one there: its centres lie in the reachable free space or on the nominal path).
    assert clear_of_room(SceneBox([1.1, 0.0, 1.0], [0.4, 0.4, 0.4], 0.0), v, t)


# ------------------------------------------------------------------------------------------
# The boxes of a campaign's episodes.


@pytest.mark.slow
def test_box_draws_are_reproducible_and_leave_starts_and_scripts_alone(tmp_path, block_room):
    kw = dict(
        scenes=[block_room],
        episodes=42,
        robots=["single", "double", "dubins"],
        families=["forward", "any"],
        episode_seconds=4.0,
    )
    config = _config(tmp_path, boxes=[1, 3], **kw)
    a, b = EpisodeGenerator(config), EpisodeGenerator(config)
    specs = [a.spec(i) for i in range(config.episodes)]
    for i in (41, 0, 17):
        assert b.spec(i) == specs[i]  # Any order, any generator.
    # Every plant of one (scene, family, repetition) meets the same boxes.
    assert specs[0].dynamics != specs[2].dynamics and specs[0].family == specs[2].family
    assert specs[0].boxes == specs[2].boxes == specs[4].boxes
    # Starts and scripts are those of the same campaign without boxes.
    plain = EpisodeGenerator(_config(tmp_path, **kw))
    for i in (0, 5, 23):
        p = plain.spec(i)
        assert p.boxes == [] and (p.start, p.script) == (specs[i].start, specs[i].script)
    # Counts in 1..3, all three seen; another seed draws other boxes.
    counts = [len(s.boxes) for s in specs]
    assert set(counts) == {1, 2, 3}
    other = EpisodeGenerator(_config(tmp_path, boxes=[1, 3], seed=5, **kw))
    assert other.spec(0).boxes != specs[0].boxes
    # The episode's config lists its boxes.
    run = teleop_config(config, specs[0])
    assert [bx.as_dict() for bx in run.boxes] == [
        {k: bx[k] for k in ("center", "size", "yaw")} for bx in specs[0].boxes
    ]


def test_boxes_are_in_free_space_span_the_robot_and_one_is_in_the_way(tmp_path, block_room):
    config = _config(
        tmp_path,
        scenes=[block_room],
        episodes=35,
        boxes=[1, 3],
        robots=["single"],
        families=list(FAMILIES),
        episode_seconds=5.0,
    )
    gen = EpisodeGenerator(config)
    room, _, free = gen.scene(0)
    in_way_episodes = 0
    for i in range(config.episodes):
        spec = gen.spec(i)
        boxes = [_box(b) for b in spec.boxes]
        assert 1 <= len(boxes) <= 3
        changed = add_boxes(room, boxes)
        start = np.asarray(spec.start)
        # The start keeps its clearance margin with the boxes (true clearance of the new soup).
        assert (
            scene_distance(changed).distance(start[None, :3])[0] - BODY_RADIUS
            >= config.start_margin
        )
        path = nominal_path(spec.policy, spec.script, spec.start, config.episode_seconds)
        for raw, box in zip(spec.boxes, boxes):
            assert len(_room_points_inside(room, box)) == 0  # Clear of the room.
            lo_z = box.center[2] - 0.5 * box.size[2]
            hi_z = box.center[2] + 0.5 * box.size[2]
            # Spans the robot's height band, within the documented ranges.
            assert (
                free.z - BOTTOM_BELOW_ROBOT_M[1] - 1e-9
                <= lo_z
                <= free.z - BOTTOM_BELOW_ROBOT_M[0] + 1e-9
            )
            assert (
                free.z + TOP_ABOVE_ROBOT_M[0] - 1e-9 <= hi_z <= free.z + TOP_ABOVE_ROBOT_M[1] + 1e-9
            )
            assert all(FOOTPRINT_M[0] <= s <= FOOTPRINT_M[1] for s in box.size[:2])
            # Its footprint centre is inside the room's walls.
            assert -3 < box.center[0] < 3 and -2 < box.center[1] < 2
            if raw["in_way"]:  # The body on the nominal path would touch it.
                assert footprint_distance(box, path).min() <= BODY_RADIUS
        for j, first in enumerate(boxes):
            for second in boxes[j + 1 :]:  # Boxes do not overlap.
                gap = math.hypot(
                    first.center[0] - second.center[0], first.center[1] - second.center[1]
                )
                assert gap > 0.5 * (math.hypot(*first.size[:2]) + math.hypot(*second.size[:2]))
        if spec.boxes[0]["in_way"]:
            in_way_episodes += 1
            # Ahead within AHEAD_M along the path (plus the box's reach and LATERAL_M).
            near = np.flatnonzero(footprint_distance(boxes[0], path) <= BODY_RADIUS)[0]
            arc = np.linalg.norm(np.diff(path[: near + 1], axis=0), axis=1).sum()
            assert arc <= AHEAD_M[1] + 1e-9
    # Most episodes have a box in their way (the rest drive into a wall within a metre).
    assert in_way_episodes >= 0.6 * config.episodes, in_way_episodes


def test_a_straight_forward_script_gets_its_box_ahead(tmp_path, block_room):
    from nerfcbf_drake.campaign.boxes import BoxPlacer

    config = _config(tmp_path, scenes=[block_room], episodes=1)
    gen = EpisodeGenerator(config)
    room, _, free = gen.scene(0)
    placer = BoxPlacer(room, free, config.start_margin)
    start = [-2.5, 0.0, 1.0, 0.0]  # Facing +x down the room, 3 m to the block.
    script = [[0.0, 1.0, 0.0, 0.0]]
    for seed in range(5):
        boxes = placer.draw(np.random.default_rng(seed), 1, start, "velocity-script", script, 5.0)
        assert len(boxes) == 1 and boxes[0]["in_way"]
        x, y = boxes[0]["center"][:2]
        assert -2.5 + AHEAD_M[0] - 1e-9 <= x <= 0.5 and abs(y) <= 0.15 + 1e-9


def test_campaign_config_rejects_bad_boxes(tmp_path, capsys):
    from diagrams.campaign import main

    for bad in ([3, 1], [0, 2], [1], [1, 99]):
        with pytest.raises(ValueError, match=r"boxes(\[\d\])? must"):
            CampaignConfig(boxes=bad).validate()
    from nerfcbf_drake.config import TeleopConfig

    with pytest.raises(ValueError, match="run.boxes"):
        CampaignConfig(
            run=TeleopConfig(mapping="inline", boxes=[SceneBox([0, 0, 0], [0.2, 0.2, 0.2])])
        ).validate()
    assert main(["--boxes", "3", "1", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "boxes must be" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------------------------------
# End to end.


@pytest.mark.slow
def test_a_tiny_box_campaign_scores_the_boxes_and_its_replay_reruns_them(tmp_path):
    """Room1, ground-truth foresight, 2 episodes of 1 s with boxes: the rows carry the boxes,
    the collision scoring sees them, and a replay YAML reruns an episode with them."""
    from diagrams.room1_teleop import main as teleop_main
    from nerfcbf_drake.campaign.report import write_replay_config, write_report
    from nerfcbf_drake.config import load_config

    config = _config(
        tmp_path,
        episodes=2,
        boxes=[2, 2],
        families=["forward", "adversarial"],
        predictors=["ground-truth"],
        episode_seconds=1.0,
    )
    run_campaign(config, progress=False)
    rows = read_results(config.out).to_pylist()
    assert [r["status"] for r in rows] == ["ok", "ok"]
    gen = EpisodeGenerator(config)
    for row in rows:
        spec = gen.spec(row["episode_id"])
        assert row["boxes"] == len(spec.boxes) == 2
        assert json.loads(row["boxes_json"]) == spec.boxes
        assert row["boxes_in_way"] == sum(b["in_way"] for b in spec.boxes)
        # The swept clearance is measured against the room with the boxes: no farther than the
        # start's true clearance in that world.
        changed = add_boxes(load_scene(None), [_box(b) for b in spec.boxes])
        start = np.asarray(spec.start)
        assert row["min_true_clearance_m"] <= (
            scene_distance(changed).distance(start[None, :3])[0] - BODY_RADIUS + 1e-9
        )
        assert row["steps"] == 10 and row["ended_braked"] in (True, False)
    report = write_report(config, rows, config.out).read_text()
    assert "boxes 2-2 per episode" in report and "## Boxes and how episodes ended" in report
    path, _ = write_replay_config(config, rows[0], config.out)
    loaded = load_config(path)
    assert [b.as_dict() for b in loaded.boxes] == [
        {k: b[k] for k in ("center", "size", "yaw")} for b in gen.spec(0).boxes
    ]
    out = tmp_path / "rerun"
    assert teleop_main(["--config", str(path), "--headless", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    np.testing.assert_allclose(metrics["min_true_clearance_m"], rows[0]["min_true_clearance_m"])
    np.testing.assert_allclose(metrics["mean_intervention"], rows[0]["mean_intervention"])


def test_the_stale_map_warning_comes_once_per_worker(caplog):
    """Every box episode loads the room's map for a changed scene; the worker logs that once."""
    from nerfcbf_drake.assets import room1_map_path
    from nerfcbf_drake.campaign.runner import _STALE_MAP_ONCE
    from nerfcbf_drake.nerf.checkpoint import load_map

    room = load_scene(None)
    log = logging.getLogger("nerfcbf_drake.nerf.checkpoint")
    _STALE_MAP_ONCE.seen = False
    log.addFilter(_STALE_MAP_ONCE)
    try:
        with caplog.at_level("WARNING"):
            for k in range(3):
                changed = add_boxes(room, [SceneBox([-2.0, 1.5 + 0.1 * k, -0.4], [0.3, 0.3, 1.0])])
                load_map(room1_map_path(), scene=changed)
    finally:
        log.removeFilter(_STALE_MAP_ONCE)
    stale = [r for r in caplog.records if "earlier version" in r.getMessage()]
    assert len(stale) == 1 and "room1.obj + 1 box" in stale[0].getMessage()


@pytest.mark.slow
def test_a_box_filling_the_view_keeps_the_tracked_pose():
    """Episode 111 of the `trust` suite's box part (Room1, the shipped map, mapping off, a box
    in the way, single integrator, `teleop`): when the box's face filled the view, the
    relocalisation search fitted its points to a mapped wall elsewhere and the estimate was
    adopted there, 0.6-1.1 m off the truth, for the rest of the episode. A relocalised pose
    is now adopted only where the map's render agrees with the view better than at the
    tracked pose; the estimate stays on the truth and the robot, flagged, brakes."""
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.sim.episode import run_episode

    config = CampaignConfig(
        predictors=["nerf"],
        boxes=[1, 3],
        episodes=315,
        episode_seconds=5.0,
        seed=0,
        run=TeleopConfig(mapping="off"),
    )
    spec = EpisodeGenerator(config).spec(111)
    assert (spec.dynamics, spec.family, len(spec.boxes)) == ("single", "teleop", 1)
    metrics, systems = run_episode(teleop_config(config, spec))
    assert not metrics["collided"]
    assert metrics["tracking_max_error_m"] < 0.05, metrics["tracking_max_error_m"]
    assert metrics["fault_steps"] > 0  # The box filled the view: flagged, braked.
