"""Campaigns: the generator, the scripted policies, faults and resume, the report, the CLI.

Most tests inject a cheap `episode_fn` (no simulation) so they check the machinery in seconds;
one runs real episodes in-process, and the Ray ones share one local Ray per module.
"""

import dataclasses
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from nerfcbf_drake.campaign.config import FAMILIES, CampaignConfig, load_campaign_config
from nerfcbf_drake.campaign.generator import EpisodeGenerator, teleop_config
from nerfcbf_drake.campaign.report import clopper_pearson_upper, summarize, write_report
from nerfcbf_drake.campaign.results import COLUMNS, episode_row, read_results
from nerfcbf_drake.campaign.runner import run_campaign
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.robots.plants import BODY_RADIUS


def _box_faces(lo, hi, inward):
    """Quads of an axis-aligned box as OBJ lines (vertex offset handled by the caller)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    if inward:
        quads = [q[::-1] for q in quads]
    return corners, quads


def write_room_with_block(path):
    """A 6 x 4 x 2.5 m room with a closed 1.2 x 1.2 x 2 m block (furniture) inside."""
    lines, offset = [], 0
    for lo, hi, inward in (
        ((-3, -2, 0), (3, 2, 2.5), True),
        ((0.5, -0.6, 0), (1.7, 0.6, 2.0), False),
    ):
        corners, quads = _box_faces(lo, hi, inward)
        lines += [f"v {x} {y} {z}" for x, y, z in corners]
        for q in quads:
            a, b, c, d = (offset + k + 1 for k in q)
            lines += [f"f {a} {b} {c}", f"f {a} {c} {d}"]
        offset += len(corners)
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def block_room(tmp_path):
    return str(write_room_with_block(tmp_path / "block_room.obj"))


def _config(tmp_path, **kwargs):
    base = dict(
        out=str(tmp_path / "campaign"),
        workers=0,
        episode_seconds=1.0,
        robots=["single"],
        families=["forward"],
        episodes=4,
    )
    base.update(kwargs)
    return CampaignConfig(**base).validate()


# ------------------------------------------------------------------------------------------
# Generator.


@pytest.mark.slow
def test_generator_is_reproducible_and_starts_in_the_connected_free_space(tmp_path, block_room):
    config = _config(
        tmp_path,
        scenes=[block_room],
        episodes=140,
        robots=["single", "double"],
        families=list(FAMILIES),
        start_margin=0.2,
    )
    a, b = EpisodeGenerator(config), EpisodeGenerator(config)
    specs = [a.spec(i) for i in range(config.episodes)]
    # Episode i depends only on the settings, the seed and i: any order, any generator.
    for i in (139, 0, 77, 5):
        assert b.spec(i) == specs[i]
    other = EpisodeGenerator(
        _config(
            tmp_path,
            scenes=[block_room],
            episodes=140,
            robots=["single", "double"],
            families=list(FAMILIES),
            start_margin=0.2,
            seed=1,
        )
    )
    assert other.spec(3).start != specs[3].start
    # Plants share the start and script of a (scene, family, repetition).
    assert specs[0].dynamics != specs[7].dynamics and specs[0].family == specs[7].family
    assert specs[0].start == specs[7].start and specs[0].script == specs[7].script

    scene, distance, free = a.scene(0)
    starts = np.array([s.start for s in specs])
    clearance = distance.distance(starts[:, :3]) - BODY_RADIUS
    assert np.all(clearance >= 0.2)
    inside_block = (starts[:, 0] > 0.5) & (starts[:, 0] < 1.7) & (np.abs(starts[:, 1]) < 0.6)
    assert not inside_block.any()
    assert np.all(np.abs(starts[:, 0]) < 3.0) and np.all(np.abs(starts[:, 1]) < 2.0)
    np.testing.assert_allclose(starts[:, 2], 1.0)  # The scene's default start height.
    assert np.ptp(starts[:, 3]) > 5.0  # Yaw spread over the circle.
    # The block's interior is free space that the flood fill must not reach.
    i = np.argmin(np.abs(free.xs - 1.1))
    j = np.argmin(np.abs(free.ys - 0.0))
    inside = [[free.xs[i], free.ys[j], free.z]]
    assert distance.distance(inside)[0] - BODY_RADIUS >= 0.2 and not free.reachable[i, j]
    # The fill is lazy: it never measured the block's interior.
    assert np.isnan(free.clearance_grid[i, j])
    # About the room's free area minus the block's, at 0.25 m clearance from every wall.
    np.testing.assert_allclose(free.area_m2, (6 - 0.5) * (4 - 0.5) - (1.2 + 0.5) ** 2, rtol=0.05)


@pytest.mark.slow
def test_starts_reproduce_the_committed_campaign_and_start_radius_limits_them(tmp_path):
    """start_radius 0 (the default) keeps the starts of the committed 336-episode campaign over
    the four shipped scenes, digit for digit; a radius keeps every start that close to the
    scene's default start (planar distance; the jitter stays inside the fill's cells)."""
    import pyarrow.parquet as pq

    from nerfcbf_drake.scenes.scene import default_start_pose, load_scene

    committed = os.path.join(
        os.path.dirname(__file__), "..", "docs", "campaign_results", "gt336_ring4tall"
    )
    settings = json.loads(open(os.path.join(committed, "campaign.json")).read())
    keys = (
        "scenes",
        "episodes",
        "dynamics",
        "predictors",
        "families",
        "seed",
        "episode_seconds",
        "start_margin",
        "speed",
    )
    # The committed file predates the robots option: its `dynamics` are today's `robots`.
    renamed = {"dynamics": "robots"}
    config = CampaignConfig(
        **{renamed.get(k, k): settings[k] for k in keys}, out=str(tmp_path)
    ).validate()
    assert config.start_radius == 0.0
    rows = pq.read_table(os.path.join(committed, "results.parquet")).to_pylist()
    assert len(rows) == 336
    gen = EpisodeGenerator(config)
    for row in rows:
        spec = gen.spec(row["episode_id"])
        assert spec.start == [row["start_x"], row["start_y"], row["start_z"], row["start_yaw"]], (
            row["episode_id"]
        )
        assert (spec.scene_name, spec.dynamics, spec.family) == (
            row["scene"],
            row["plant"],
            row["family"],
        )

    near = EpisodeGenerator(
        CampaignConfig(
            **{**{renamed.get(k, k): settings[k] for k in keys}, "scenes": ["multiroom"]},
            start_radius=1.5,
            out=str(tmp_path),
        ).validate()
    )
    seed_xy = default_start_pose(load_scene("multiroom"))[:2]
    starts = np.array([near.spec(i).start for i in range(60)])
    far = np.array([[r["start_x"], r["start_y"]] for r in rows if r["scene"] == "multiroom"])
    np.testing.assert_array_less(np.hypot(*(starts[:, :2] - seed_xy).T), 1.5 + 0.05)
    assert np.hypot(*(far - seed_xy).T).max() > 3.0  # Without it they go further.
    assert near.scene(0)[2].area_m2 < gen.scene(1)[2].area_m2


def test_families_ask_for_what_they_say(tmp_path, block_room):
    config = _config(
        tmp_path, scenes=[block_room], episodes=70, families=list(FAMILIES), episode_seconds=8.0
    )
    gen = EpisodeGenerator(config)
    by_family = {}
    for i in range(config.episodes):
        spec = gen.spec(i)
        by_family.setdefault(spec.family, []).append(spec)
        assert spec.script[0][0] == 0.0
        assert all(b[0] > a[0] for a, b in zip(spec.script, spec.script[1:]))
        teleop_config(config, spec)  # Every episode is a valid run.
    heading = {
        f: np.degrees(
            np.arctan2(
                [r[2] for s in by_family[f] for r in s.script],
                [r[1] for s in by_family[f] for r in s.script],
            )
        )
        for f in ("forward", "reverse", "strafe")
    }
    assert np.all(np.abs(heading["forward"]) <= 30.0 + 1e-9)
    assert np.all(np.abs(heading["reverse"]) >= 150.0 - 1e-9)
    assert np.all(np.abs(np.abs(heading["strafe"]) - 90.0) <= 20.0 + 1e-9)
    spins = [r for s in by_family["spin-and-go"] for r in s.script[0::2]]
    assert all(r[1] == r[2] == 0.0 and 0.8 <= abs(r[3]) <= 1.6 for r in spins)
    keys = [r[1:] for s in by_family["teleop"] for r in s.script]
    assert all(set(k) <= {-1.0, 0.0, 1.0} for k in keys)
    assert all(s.policy == "key-script" for s in by_family["teleop"])

    # adversarial: straight at the nearest surface at the robot's height: the planar distance
    # to the walls and the block drops at full rate that way.
    def planar(x, y):
        walls = min(3.0 - abs(x), 2.0 - abs(y))
        gap = np.maximum([0.5 - x, -0.6 - y], 0.0) + np.maximum([x - 1.7, y - 0.6], 0.0)
        return min(walls, float(np.hypot(*gap)))

    for spec in by_family["adversarial"]:
        x, y, z, yaw = spec.start
        fwd, left = spec.script[0][1:3]
        world = np.array(
            [math.cos(yaw) * fwd - math.sin(yaw) * left, math.sin(yaw) * fwd + math.cos(yaw) * left]
        )
        np.testing.assert_allclose(np.linalg.norm(world), config.speed)
        step = 0.05 * world / np.linalg.norm(world)
        np.testing.assert_allclose(planar(x, y) - planar(x + step[0], y + step[1]), 0.05, atol=1e-3)


# Episode specs (start and script, boxes) of a planar campaign in the block room, hashed: the
# digests main's generator (8b0e687, before the 3-D families and the free volume) gives.
PLANAR_SPEC_DIGESTS = {
    (): "58fda52ee9573248bc438a041e09c5e2d846090ff728a2d1822b2ecd41c513a3",
    (1, 2): "7110e86ec4629591f196a63e30bfd2a3c7b780f01f6542503530c877d453cda0",
}


@pytest.mark.parametrize("boxes", sorted(PLANAR_SPEC_DIGESTS), ids=["no-boxes", "boxes"])
def test_planar_robots_episodes_are_bit_identical_to_before_the_3d_families(tmp_path, boxes):
    """The planar robots' episodes (every family, boxes or not) are what the generator gave
    before robots that climb got a free volume and 3-D families: same seed, same episodes."""
    import hashlib

    room = str(write_room_with_block(tmp_path / "block_room.obj"))
    config = CampaignConfig(
        scenes=[room],
        robots=["single", "double", "dubins"],
        families=list(FAMILIES) + ["paper"],
        episodes=48,
        boxes=list(boxes),
        out=str(tmp_path / "out"),
        workers=0,
    ).validate()
    gen = EpisodeGenerator(config)
    specs = [dataclasses.asdict(gen.spec(i)) for i in range(config.episodes)]
    for spec in specs:
        spec["scene"] = ""  # The file's path, not part of what the episode does.
    digest = hashlib.sha256(json.dumps(specs, sort_keys=True).encode()).hexdigest()
    assert digest == PLANAR_SPEC_DIGESTS[boxes]


def test_3d_families_fly_a_robot_that_climbs_from_random_heights(tmp_path, block_room):
    """The quadrotor's starts fill the free volume (random heights, clear of the block and of
    floor and ceiling by its bounding radius plus the margin); climb / descend / any-3d /
    adversarial-3d ask for what they say; the planar families fly level (up = 0)."""
    from nerfcbf_drake.campaign.config import CLIMB_FAMILIES
    from nerfcbf_drake.robots.robot import make_robot

    families = list(CLIMB_FAMILIES) + ["forward", "adversarial", "teleop"]
    config = _config(
        tmp_path,
        scenes=[block_room],
        robots=["quadrotor"],
        families=families,
        episodes=70,
        episode_seconds=8.0,
    )
    gen = EpisodeGenerator(config)
    radius = make_robot("quadrotor").collision.bounding_radius()
    by_family = {}
    for i in range(config.episodes):
        spec = gen.spec(i)
        by_family.setdefault(spec.family, []).append(spec)
        teleop_config(config, spec)  # Every episode is a valid run.
    specs = [s for f in families for s in by_family[f]]
    starts = np.array([s.start for s in specs])
    _, distance, _ = gen.scene(0)
    clearance = distance.distance(starts[:, :3]) - radius
    assert np.all(clearance >= config.start_margin)
    assert np.all((starts[:, 2] > radius + 0.3 - 1e-9) & (starts[:, 2] < 2.5 - radius - 0.3 + 1e-9))
    assert np.ptp(starts[:, 2]) > 1.0  # Random heights, not the default start's.
    inside_block = ((starts[:, 0] > 0.5) & (starts[:, 0] < 1.7) & (np.abs(starts[:, 1]) < 0.6)) & (
        starts[:, 2] < 2.0
    )
    assert not inside_block.any()
    # Above the block (2.0 m high, ceiling 2.5 m) there is no room for the body: not reached.
    volume = gen.free_space(0, "quadrotor")
    assert volume.volume and volume.cells.shape[1] == 3
    assert not volume.contains([[1.1, 0.0, 2.25]])[0]

    def rows(family):
        return np.array([r[1:4] for s in by_family[family] for r in s.script])

    def up_angle(v):
        return np.degrees(np.arccos(v[:, 2] / np.linalg.norm(v, axis=1)))

    assert np.all(up_angle(rows("climb")) <= 30.0 + 1e-9)
    assert np.all(up_angle(rows("descend")) >= 150.0 - 1e-9)
    speeds = np.linalg.norm(rows("any-3d"), axis=1)
    assert np.all((speeds >= 0.3 * config.speed - 1e-9) & (speeds <= config.speed + 1e-9))
    assert rows("any-3d")[:, 2].min() < -0.3 and rows("any-3d")[:, 2].max() > 0.3
    # adversarial-3d: full speed at the floor, the ceiling or the nearest surface in 3-D (the
    # distance to the mesh drops at full rate that way).
    targets = set()
    for spec in by_family["adversarial-3d"]:
        x, y, z, yaw = spec.start
        assert len(spec.script) == 1 and len(spec.script[0]) == 5
        fwd, left, up = spec.script[0][1:4]
        world = np.array(
            [
                math.cos(yaw) * fwd - math.sin(yaw) * left,
                math.sin(yaw) * fwd + math.cos(yaw) * left,
                up,
            ]
        )
        np.testing.assert_allclose(np.linalg.norm(world), config.speed)
        if np.allclose(world, [0.0, 0.0, -config.speed], atol=1e-12):
            targets.add("floor")
        elif np.allclose(world, [0.0, 0.0, config.speed], atol=1e-12):
            targets.add("ceiling")
        else:
            targets.add("nearest")
            p = np.array([x, y, z])
            step = 0.05 * world / config.speed
            drop = distance.distance(p[None])[0] - distance.distance((p + step)[None])[0]
            np.testing.assert_allclose(drop, 0.05, atol=1e-3)
    assert targets == {"floor", "ceiling", "nearest"}
    # The planar families fly level: [t, forward, left, up = 0, yaw_rate] (keys: R / F idle).
    for family in ("forward", "adversarial", "teleop"):
        assert all(len(r) == 5 and r[3] == 0.0 for s in by_family[family] for r in s.script)
    assert all(s.policy == "key-script" for s in by_family["teleop"])


def test_3d_families_are_refused_for_a_robot_that_moves_at_one_height(tmp_path):
    with pytest.raises(UserError, match="climb.*robot 'single' moves at one height"):
        _config(tmp_path, robots=["quadrotor", "single"], families=["forward", "climb"])
    # Boxes are placed in a planar robot's height band on its planar path.
    with pytest.raises(UserError, match=r"boxes: \[1, 2\].*robot 'quadrotor' climbs"):
        _config(tmp_path, robots=["quadrotor"], boxes=[1, 2])


# ------------------------------------------------------------------------------------------
# Scripted policies.


def test_velocity_script_tracks_velocities_and_key_script_plays_keys():
    from pydrake.systems.framework import DiagramBuilder  # noqa: F401 (Drake importable)

    from nerfcbf_drake.robots.dynamics import make_model
    from nerfcbf_drake.sim.policies import (
        KEY_REPEAT_DELAY_S,
        TELEOP_HOLD_S,
        TELEOP_SPEED,
        TELEOP_VELOCITY_GAIN,
        KeyScriptPolicy,
        ScriptedKeyboard,
        ScriptSegment,
        VelocityScriptPolicy,
    )

    double = make_model("double")
    policy = VelocityScriptPolicy(double, [ScriptSegment(0.0, [0.5, -0.2, 0.3])])
    context = policy.CreateDefaultContext()
    # Facing +y, moving at 0.1 m/s along +y: the body-frame velocity error is (0.4, -0.2).
    policy.get_input_port(0).FixValue(context, [0, 0, 1, math.pi / 2, 0.0, 0.1])
    np.testing.assert_allclose(
        policy.get_output_port(0).Eval(context),
        [TELEOP_VELOCITY_GAIN * 0.4, TELEOP_VELOCITY_GAIN * -0.2, 0.3],
        atol=1e-12,
    )
    dubins = VelocityScriptPolicy(make_model("dubins"), [ScriptSegment(0.0, [0.5, -0.2, 0.3])])
    dctx = dubins.CreateDefaultContext()
    dubins.get_input_port(0).FixValue(dctx, np.zeros(4))
    np.testing.assert_allclose(dubins.get_output_port(0).Eval(dctx), [0.5, 0.3])

    keyboard = ScriptedKeyboard(
        [
            ScriptSegment(0.0, [1, 0, 0]),
            ScriptSegment(1.0, [0, 0, 0]),
            ScriptSegment(2.0, [0, -1, 1]),
        ]
    )
    keyboard.now = 0.0
    assert keyboard.GetButtonClicks("Forward (Up)") == 1
    keyboard.now = KEY_REPEAT_DELAY_S - 0.01
    assert keyboard.GetButtonClicks("Forward (Up)") == 1  # Auto-repeat starts later.
    keyboard.now = 0.99
    assert keyboard.GetButtonClicks("Forward (Up)") > 10
    keyboard.now = 5.0
    assert keyboard.GetButtonClicks("Strafe right (D)") > 10
    assert keyboard.GetButtonClicks("Back (Down)") == 0
    with pytest.raises(ValueError, match=r"\{-1, 0, 1\}"):
        ScriptedKeyboard([ScriptSegment(0.0, [0.5, 0, 0])])

    single = make_model("single")
    keys = KeyScriptPolicy(single, [ScriptSegment(0.0, [1, 0, 0]), ScriptSegment(1.0, [0, 0, 0])])
    # The real TeleopPolicy logic, polled every control step: driving while held and for the
    # hold time after the last auto-repeat click, then nothing.
    times = np.round(np.arange(0.0, 2.5, 0.1), 10)
    forward = np.array([keys.desired_velocity(t)[0] for t in times])
    last_click = 1.0 - 1e-9 - ((1.0 - KEY_REPEAT_DELAY_S) % (1 / 30))
    driving = times < np.ceil(last_click * 10) / 10 + TELEOP_HOLD_S - 1e-9
    np.testing.assert_allclose(forward, np.where(driving, TELEOP_SPEED, 0.0))
    assert driving[:16].all() and not driving[17:].any()


# ------------------------------------------------------------------------------------------
# Faults, resume, interrupt (in-process runner with an injected episode function).


def fake_row(config, spec, collided=False, clearance=0.3):
    n = 10
    table = {
        "compute_ms": np.linspace(1.0, 10.0, n),
        "intervened": np.r_[np.ones(2), np.zeros(8)],
        "true_min_depth": np.full(n, 1.0),
        "true_clearance": np.r_[np.full(5, 0.3), np.full(5, 0.9)],
        "intervention": np.r_[0.5, 0.2, np.zeros(8)],
        "nominal_v_forward": np.ones(n),
        "command_v_forward": np.r_[0.5, 0.8, np.ones(8)],
        "t": 0.1 * np.arange(n),
        "infeasible": np.r_[np.zeros(n - 1), 1.0],
        "fault": np.zeros(n),
        "x": 0.1 * np.arange(n),
        "y": np.zeros(n),
        "z": np.zeros(n),
        "yaw": np.zeros(n),
    }
    metrics = {
        "collided": collided,
        "first_collision_t": 0.5 if collided else None,
        "min_true_clearance_m": -0.01 if collided else clearance,
        "tick_min_true_clearance_m": clearance,
        "min_true_depth_m": 0.2,
        "mean_intervention": 0.1,
        "max_intervention": 0.5,
        "max_intervention_while_far": 0.2,
        "infeasible_steps": 1,
        "steps": n,
        "tracking_ate_rmse_m": 0.0,
        "tracking_max_error_m": 0.0,
        "sim_seconds": 1.0,
        "wall_seconds": 0.01,
    }
    return episode_row(spec, config.controller, metrics, table, 0.01)


def test_an_episode_row_says_how_far_the_robot_drove_and_where_it_ended(tmp_path, block_room):
    """Liveness columns: the path's true length, the end pose and the unverified steps."""
    config = _config(tmp_path, episodes=1, scenes=[block_room])
    spec = EpisodeGenerator(config).spec(0)
    row = fake_row(config, spec)
    np.testing.assert_allclose(
        [row["path_length_m"], row["end_x"], row["end_y"], row["end_yaw"]],
        [0.9, 0.9, 0.0, 0.0],
        atol=1e-12,
    )
    assert row["unverified_steps"] == 0


def pid_row(config, spec, scenes):
    """A fake row tagged with the process that ran it (the worker recycling tests)."""
    return {**fake_row(config, spec), "worker": str(os.getpid())}


def test_resume_skips_finished_and_redoes_failed(tmp_path, block_room):
    calls, tries = [], []

    def flaky(config, spec, scenes):
        calls.append(spec.episode_id)
        tries.append(spec.episode_id)
        if spec.episode_id == 2 and tries.count(2) == 1:
            raise ValueError("first try fails")
        return fake_row(config, spec)

    config = _config(tmp_path, episodes=6, scenes=[block_room])
    run_campaign(config, progress=False, episode_fn=flaky)
    rows = {r["episode_id"]: r for r in read_results(config.out).to_pylist()}
    assert rows[2]["status"] == "failed" and "ValueError: first try fails" in rows[2]["error"]
    assert rows[2]["collided"] is None
    assert sum(r["status"] == "ok" for r in rows.values()) == 5
    calls.clear()
    run_campaign(config, progress=False, episode_fn=flaky)
    assert calls == [2]  # Only the failed one ran again.
    rows = read_results(config.out).to_pylist()
    assert [r["status"] for r in rows] == ["ok"] * 6
    # A resume with other settings is refused (it would mix two campaigns).
    with pytest.raises(ValueError, match="other settings.*seed"):
        run_campaign(
            _config(tmp_path, episodes=6, seed=3, scenes=[block_room]),
            progress=False,
            episode_fn=flaky,
        )


def test_resume_accepts_an_older_campaign_json_without_settings_added_since(tmp_path):
    """campaign.json from an older version lacks the settings added since: they are no change
    while they hold their default now; a real change, or a new setting off its default, is
    still refused (named with its dotted key)."""
    from nerfcbf_drake.campaign.runner import SETTINGS_FILE, check_settings
    from nerfcbf_drake.options import load_yaml

    committed = os.path.join(
        os.path.dirname(__file__),
        "..",
        "docs",
        "campaign_results",
        "gt336_ring4tall",
        SETTINGS_FILE,
    )
    old = json.loads(open(committed).read())
    # As an older version wrote it: no start_radius, and two run keys (at their defaults) gone.
    old.pop("start_radius", None)
    del old["run"]["cbf"]["line_search_candidates"], old["run"]["scene_up"]
    out = tmp_path / "old"
    out.mkdir()
    (out / SETTINGS_FILE).write_text(json.dumps(old))

    def config(**changes):
        c = load_yaml(CampaignConfig, text=json.dumps(old))
        for key, value in changes.items():
            target = c
            *path, last = key.split(".")
            for name in path:
                target = getattr(target, name)
            setattr(target, last, value)
        return c.validate()

    assert (
        config().run.cbf.line_search_candidates == CampaignConfig().run.cbf.line_search_candidates
    )
    assert "search" not in old["run"]["cbf"] and config().run.cbf.search == "boundary"
    # The search option came with a new default: an older run used the paper's search, so
    # the default now would mix two searches in one table.
    with pytest.raises(ValueError, match=r"other settings \(run.cbf.search\)"):
        check_settings(config(), out)
    paper = {"run.cbf.search": "paper"}
    check_settings(config(**paper), out)  # Resumes (and leaves the old file as it was).
    assert json.loads((out / SETTINGS_FILE).read_text()) == old
    check_settings(config(workers=1, timeout_s=20.0, **paper), out)  # Not identity settings.
    for key, value, name in (
        ("seed", 12, "seed"),
        ("run.cbf.d_c", 0.2, "run.cbf.d_c"),
        ("start_radius", 2.0, "start_radius"),
        ("run.cbf.line_search_candidates", 9, "run.cbf.line_search_candidates"),
        ("run.scene_up", "y", "run.scene_up"),
    ):
        with pytest.raises(ValueError, match=rf"other settings \({name}\)"):
            check_settings(config(**{key: value, **paper}), out)


def test_a_nerf_navigation_campaign_resumes_and_refuses_other_nerf_nav_settings(tmp_path):
    """nerf_nav is an identity setting of a nerf-navigation campaign only: the directory it
    wrote resumes with the same settings (it was refused before: the check dropped the key it
    had written), and another iteration count is refused by name."""
    from nerfcbf_drake.campaign.runner import SETTINGS_FILE, check_settings

    def config(**nav):
        c = CampaignConfig(
            controller="nerf-navigation", scenes=["room1"], episodes=2, families=["paper"]
        )
        for key, value in nav.items():
            setattr(c.nerf_nav, key, value)
        return c.validate()

    out = tmp_path / "nav"
    out.mkdir()
    check_settings(config(first_iterations=500), out)
    written = json.loads((out / SETTINGS_FILE).read_text())
    assert written["nerf_nav"]["first_iterations"] == 500
    check_settings(config(first_iterations=500), out)  # The same settings resume.
    with pytest.raises(ValueError, match=r"other settings \(nerf_nav.first_iterations\)"):
        check_settings(config(first_iterations=400), out)
    # A visual-CBF campaign writes no nerf_nav, so its nerf_nav defaults change nothing.
    plain = tmp_path / "plain"
    plain.mkdir()
    check_settings(CampaignConfig(scenes=["room1"], episodes=2).validate(), plain)
    assert "nerf_nav" not in json.loads((plain / SETTINGS_FILE).read_text())
    check_settings(CampaignConfig(scenes=["room1"], episodes=2).validate(), plain)


def test_ctrl_c_leaves_a_valid_table_of_what_finished(tmp_path, block_room):
    import pyarrow.parquet as pq

    def interrupted(config, spec, scenes):
        if spec.episode_id == 3:
            raise KeyboardInterrupt
        return fake_row(config, spec)

    config = _config(tmp_path, episodes=6, scenes=[block_room])
    with pytest.raises(KeyboardInterrupt):  # Raised on once the table is written.
        run_campaign(config, progress=False, episode_fn=interrupted)
    table = pq.read_table(os.path.join(config.out, "results.parquet")).to_pylist()
    assert [r["episode_id"] for r in table] == [0, 1, 2]
    assert all(r["status"] == "ok" for r in table)
    # A torn journal line (a kill mid-write) is ignored, the table still reads.
    with open(os.path.join(config.out, "episodes.jsonl"), "a") as f:
        f.write('{"episode_id": 4, "stat')
    assert len(read_results(config.out).to_pylist()) == 3


# ------------------------------------------------------------------------------------------
# Warm workers.


def test_a_campaign_lifts_the_filters_wall_clock_watchdog(tmp_path):
    """Teleop brakes a step over 2 s of wall clock; a campaign must not (its rows would depend
    on the machine's load: the committed full campaign's ground-truth rows that differ from a
    quiet rerun each had a step over 2 s). YAML overrides keep it lifted."""
    from nerfcbf_drake.campaign.config import CAMPAIGN_STEP_BUDGET_MS
    from nerfcbf_drake.safety.cbf import CbfConfig

    assert CbfConfig().step_budget_ms == 2000.0
    assert CampaignConfig().run.cbf.step_budget_ms == CAMPAIGN_STEP_BUDGET_MS >= 3.6e6
    assert _config(tmp_path).run.cbf.step_budget_ms == CAMPAIGN_STEP_BUDGET_MS


# Columns that time the run or name who ran it; every other column is the episode itself.
TIMING_COLUMNS = {
    "wall_seconds",
    "sim_wall_seconds",
    "step_ms_p50",
    "step_ms_p95",
    "step_ms_p99",
    "step_ms_max",
    *(name for name, _, _ in COLUMNS if name.startswith("loop_")),
    "mapping_training_steps_per_s",
    "worker",
    "finished_at",
}


def _episode(row):
    return {k: v for k, v in row.items() if k not in TIMING_COLUMNS}


def _uncached_row(config, spec):
    """The episode as `room1_teleop` runs it: its own scene load, meshes registered anew."""
    from nerfcbf_drake.scenes.scene import load_scene
    from nerfcbf_drake.sim.episode import run_episode

    metrics, systems = run_episode(
        teleop_config(config, spec), scene=load_scene(spec.scene or None)
    )
    return episode_row(spec, config.controller, metrics, systems.logger.table(), 0.0)


def _assert_same_episode(a, b):
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], float) and math.isnan(a[key]):
            assert math.isnan(b[key]), key
        else:
            assert a[key] == b[key], (key, a[key], b[key])


@pytest.mark.slow
def test_a_warm_worker_gives_the_rows_of_a_cold_one(tmp_path, block_room):
    """An episode run by a worker that ran others before (other scenes and plants, the scene
    meshes cached: `runner.SceneCache`) gives the row, timings aside, of the same episode run
    alone by a fresh worker, and of it run with nothing cached (as room1_teleop does)."""
    from nerfcbf_drake.campaign.runner import EpisodeWorker

    config = _config(
        tmp_path,
        scenes=[block_room, ""],
        robots=["single", "double"],
        families=["any"],
        episodes=5,
    )
    gen = EpisodeGenerator(config)
    specs = [gen.spec(i) for i in (0, 3, 2, 1, 4)]  # Scenes and plants interleaved.
    warm = EpisodeWorker(config)
    warm.warm()
    rows = [warm.run(dataclasses.asdict(s)) for s in specs]
    assert [r["status"] for r in rows] == ["ok"] * 5, [r["error"] for r in rows]
    assert {(r["scene"], r["plant"]) for r in rows} == {
        ("block_room", "single"),
        ("block_room", "double"),
        ("room1", "single"),
        ("room1", "double"),
    }
    assert all(r["steps"] == 10 for r in rows)
    for spec, row in zip(specs, rows):
        _assert_same_episode(_episode(row), _episode(_uncached_row(config, spec)))
    cold = EpisodeWorker(config).run(dataclasses.asdict(specs[-1]))
    _assert_same_episode(_episode(cold), _episode(rows[-1]))
    # The rows are sensitive to what they compare: another episode differs.
    assert _episode(rows[0])["min_true_clearance_m"] != _episode(rows[4])["min_true_clearance_m"]


@pytest.mark.slow
def test_a_warm_worker_gives_the_rows_of_a_cold_one_with_the_nerf_map(tmp_path):
    """NeRF episodes (the tests' small box map, online mapping inline) too: an episode run
    after others in one worker gives the row of it run alone in a fresh one. (Online
    mapping's ray samples come from a seeded generator: torch's global RNG, seeded at random
    per process, made NeRF episodes differ between any two runs.)"""
    from box_rooms import small_box_map, small_box_scene

    from nerfcbf_drake.campaign.runner import EpisodeWorker
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.nerf.checkpoint import save_map

    save_map(small_box_map(), tmp_path / "box_map.pt")
    config = CampaignConfig(
        scenes=[str(small_box_scene().path)],
        episodes=3,
        episode_seconds=1.0,
        workers=0,
        predictors=["nerf"],
        robots=["single", "double"],
        families=["any"],
        out=str(tmp_path / "unused"),
        run=TeleopConfig(mapping="inline", rig="front", map=str(tmp_path / "box_map.pt")),
    )
    config.validate()
    gen = EpisodeGenerator(config)
    warm = EpisodeWorker(config)
    rows = [warm.run(dataclasses.asdict(gen.spec(i))) for i in (0, 1, 2)]
    assert [r["status"] for r in rows] == ["ok"] * 3, [r["error"] for r in rows]
    assert all(r["tracking_ate_rmse_m"] > 0 for r in rows)  # The SLAM estimate drove.
    cold = EpisodeWorker(config).run(dataclasses.asdict(gen.spec(2)))
    _assert_same_episode(_episode(cold), _episode(rows[2]))


@pytest.mark.slow
def test_the_driver_makes_each_scenes_nerf_map_once_before_any_episode(
    tmp_path, monkeypatch, capsys
):
    """With predictor nerf, `run_campaign` builds a missing map once per scene, before the
    first episode (workers only load maps), with progress lines; a rerun builds nothing. The
    build is a stub (an empty coarse map of the scene: a real build takes minutes)."""
    import shutil

    import nerfcbf_drake.nerf.build as build
    from nerfcbf_drake.cache import CACHE_ENV
    from nerfcbf_drake.nerf.field import FieldConfig
    from nerfcbf_drake.nerf.map import NerfMap
    from nerfcbf_drake.scenes.scene import load_scene

    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    scenes = [str(write_room_with_block(tmp_path / f"{name}.obj")) for name in ("box_a", "box_b")]
    events = []

    def fake_build(scene, config=None, seed=0, progress=True):
        events.append(("build", scene.name))
        return NerfMap.for_scene(scene, FieldConfig(voxel_size=0.25, color_voxel_size=0.5))

    def episode(config, spec, scene_cache):
        scene = load_scene(spec.scene)
        events.append(("episode", scene.name, build.cached_map_path(scene).is_file()))
        return fake_row(config, spec)

    monkeypatch.setattr(build, "build_map", fake_build)
    config = _config(tmp_path, scenes=scenes, predictors=["nerf"], episodes=4)
    run_campaign(config, progress=True, episode_fn=episode)
    assert events[:2] == [("build", "box_a"), ("build", "box_b")]
    assert sorted(events[2:]) == [("episode", "box_a", True)] * 2 + [("episode", "box_b", True)] * 2
    out = capsys.readouterr().out
    assert "NeRF map 1/2, scene 'box_a'" in out and "(building it)" in out
    assert "NeRF map 2/2, scene 'box_b': ready" in out
    events.clear()
    run_campaign(
        _config(
            tmp_path, scenes=scenes, predictors=["nerf"], episodes=4, out=str(tmp_path / "again")
        ),
        progress=False,
        episode_fn=episode,
    )
    assert [e[0] for e in events] == ["episode"] * 4  # Cached: nothing built.
    # Ground-truth campaigns need no map: nothing is built or loaded.
    shutil.rmtree(tmp_path / "cache")
    events.clear()
    run_campaign(
        _config(tmp_path, scenes=scenes, episodes=2, out=str(tmp_path / "gt")),
        progress=False,
        episode_fn=episode,
    )
    assert [e[0] for e in events] == ["episode"] * 2


# ------------------------------------------------------------------------------------------
# Report.


def test_clopper_pearson_upper_bound():
    np.testing.assert_allclose(clopper_pearson_upper(0, 300), 1 - 0.025 ** (1 / 300))
    np.testing.assert_allclose(clopper_pearson_upper(0, 1000), 0.003682, atol=1e-6)
    np.testing.assert_allclose(clopper_pearson_upper(2, 10), 0.5561, atol=1e-4)  # Tables.
    assert clopper_pearson_upper(5, 5) == 1.0 and math.isnan(clopper_pearson_upper(0, 0))
    with pytest.raises(ValueError):
        clopper_pearson_upper(3, 2)


@pytest.mark.slow
def test_report_on_a_tiny_campaign(tmp_path, block_room):
    def two_collisions(config, spec, scenes):
        if spec.episode_id == 5:
            raise RuntimeError("boom")
        return fake_row(
            config, spec, collided=spec.episode_id in (1, 3), clearance=0.1 + 0.01 * spec.episode_id
        )

    config = _config(tmp_path, episodes=8, robots=["single", "double"], scenes=[block_room])
    run_campaign(config, progress=False, episode_fn=two_collisions)
    rows = read_results(config.out).to_pylist()
    stats = summarize(rows)
    single = stats[("block_room", "single", "ground-truth", "forward")]
    double = stats[("block_room", "double", "ground-truth", "forward")]
    # Episodes alternate plants: single 0, 2, 4, 6; double 1, 3, 5 (failed), 7.
    assert (single["episodes"], single["collisions"], single["failed"]) == (4, 0, 0)
    assert (double["episodes"], double["collisions"], double["failed"]) == (3, 2, 1)
    np.testing.assert_allclose(single["upper95"], 1 - 0.025**0.25)
    np.testing.assert_allclose(single["intervened_fraction"], 0.2)
    np.testing.assert_allclose(single["step_ms_max"], 10.0)
    np.testing.assert_allclose(single["infeasible_rate"], 0.1)
    path = write_report(config, rows, config.out, command="python -m diagrams.campaign test")
    text = path.read_text()
    assert "| block_room | double | ground-truth | forward | 3 | 2 | 99.16 % |" in text
    assert (
        f"| block_room | single | ground-truth | forward | 4 | 0 | "
        f"{100 * (1 - 0.025**0.25):.2f} % |" in text
    )
    assert "2 collisions in 7" in text and "episode 5 (single" not in text
    assert "RuntimeError: boom" in text
    # The worst episodes come with a command that reruns them alone, collisions first.
    worst = [line for line in text.splitlines() if line.startswith("- episode ")]
    assert worst[0].startswith("- episode 1 ") and worst[1].startswith("- episode 3 ")
    assert "python -m diagrams.room1_teleop --config" in text
    assert (tmp_path / "campaign" / "replay" / "episode_000001.yaml").is_file()
    assert (tmp_path / "campaign" / "min_clearance.png").stat().st_size > 1000


def test_the_tracking_table_leaves_out_the_rows_of_a_robot_that_is_its_own_model(tmp_path):
    """A real planar episode records tracking_error_max_m 0 and no p99 (its plant is its
    model): the table leaves it out rather than take a percentile of None (it stopped every
    planar campaign's report)."""
    from nerfcbf_drake.campaign.report import tracking_lines

    config = CampaignConfig(robots=["single", "quadrotor"], out=str(tmp_path)).validate()
    planar = {"plant": "single", "tracking_error_max_m": 0.0, "tracking_error_p99_m": None}
    assert tracking_lines(config, [planar, dict(planar)]) == []
    quad = {"plant": "quadrotor", "tracking_error_max_m": 0.04, "tracking_error_p99_m": 0.03}
    lines = tracking_lines(config, [planar, quad])
    assert [line.split("|")[1].strip() for line in lines if line.startswith("| ")][1:] == [
        "quadrotor"
    ]


@pytest.mark.slow
def test_report_tracking_table_per_robot_that_tracks_its_model(tmp_path, block_room):
    """The report's tracking table: per robot whose plant tracks its model, the 99th
    percentile of the episodes' p99 and the largest error, beside the committed bound and
    the d_c used; nothing for robots that are their own model (their rows have no error)."""
    from nerfcbf_drake.campaign.config import resolved_runs
    from nerfcbf_drake.campaign.report import tracking_lines

    def tracked(config, spec, scenes):
        row = fake_row(config, spec, collided=False, clearance=0.2)
        if spec.dynamics == "quadrotor":
            row.update(
                tracking_error_p99_m=0.01 * (spec.episode_id + 1),
                tracking_error_max_m=0.02 * (spec.episode_id + 1),
            )
        return row

    config = _config(tmp_path, episodes=6, robots=["single", "quadrotor"], scenes=[block_room])
    run_campaign(config, progress=False, episode_fn=tracked)
    rows = read_results(config.out).to_pylist()
    assert all(r["tracking_error_max_m"] is None for r in rows if r["plant"] == "single")
    lines = tracking_lines(config, [r for r in rows if r["status"] == "ok"])
    quad = [line for line in lines if line.startswith("| quadrotor |")]
    assert len(quad) == 1 and not any(line.startswith("| single |") for line in lines)
    run = {r.robot: r for r in resolved_runs(config)}["quadrotor"]
    p99 = np.percentile([0.02, 0.04, 0.06], 99)  # Episodes 1, 3, 5 are the quadrotor's.
    bound = run.make_robot().tracking_bound_m
    cells = [c.strip() for c in quad[0].strip("|").split("|")]
    assert cells[:3] == ["quadrotor", run.model, "3"]
    np.testing.assert_allclose(
        [float(c) for c in cells[3:7]], [p99, 0.12, bound, run.cbf.d_c], atol=6e-4
    )
    text = write_report(config, rows, config.out).read_text()
    assert "## Tracking error of the robots that track their model" in text
    planar = _config(tmp_path, episodes=2, out=str(tmp_path / "planar"), scenes=[block_room])
    run_campaign(planar, progress=False, episode_fn=tracked)
    assert tracking_lines(planar, read_results(planar.out).to_pylist()) == []


@pytest.mark.slow
def test_replay_config_reruns_the_episode(tmp_path):
    """An episode run by the campaign and its replay YAML run alone give the same numbers."""
    from diagrams.room1_teleop import main as teleop_main
    from nerfcbf_drake.campaign.report import write_replay_config

    config = _config(tmp_path, episodes=2, families=["any"], episode_seconds=1.0)
    run_campaign(config, progress=False)
    row = read_results(config.out).to_pylist()[1]
    assert row["status"] == "ok" and row["steps"] == 10
    path, command = write_replay_config(config, row, config.out)
    out = tmp_path / "rerun"
    assert teleop_main(["--config", str(path), "--headless", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    np.testing.assert_allclose(metrics["min_true_clearance_m"], row["min_true_clearance_m"])
    np.testing.assert_allclose(metrics["mean_intervention"], row["mean_intervention"])


# ------------------------------------------------------------------------------------------
# Command line.


def test_cli_rejects_bad_input_with_one_line(tmp_path, capsys):
    from diagrams.campaign import main

    assert main(["--families", "forward", "--episodes", "0", "--out", str(tmp_path)]) == 2
    assert "episodes must lie in [1, 10000000], got 0" in capsys.readouterr().err
    assert main(["--scene", str(tmp_path / "nope.obj"), "--out", str(tmp_path / "a")]) == 2
    assert "does not exist" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("episodez: 3\n")
    assert main(["--config", str(bad), "--out", str(tmp_path / "b")]) == 2
    assert "bad campaign config file" in capsys.readouterr().err


def test_cli_config_file_and_flags_override(tmp_path):
    from diagrams.campaign import config_from_args, parse_args

    path = tmp_path / "c.yaml"
    path.write_text("episodes: 12\nseed: 4\nfamilies: [forward, any]\nrun: {cbf: {d_c: 0.2}}\n")
    config = config_from_args(
        parse_args(
            [
                "--config",
                str(path),
                "--seed",
                "9",
                "--alpha",
                "0.3",
                "--dynamics",
                "double",
                "--out",
                "x",
                "--rig",
                "front",
                "--depth-noise",
                "d435",
            ]
        )
    )
    assert (config.run.rig, config.run.depth_noise.preset) == ("front", "d435")
    assert (config.episodes, config.seed, config.families) == (12, 9, ["forward", "any"])
    assert config.robots == ["double"]
    assert (config.run.cbf.d_c, config.run.cbf.alpha) == (0.2, 0.3)
    assert load_campaign_config(None).episodes == CampaignConfig().episodes


@pytest.mark.slow
def test_campaign_scenes_take_room1_teleops_scene_options(tmp_path, block_room):
    """--scene-up (and run.scene_up in the YAML) and URDF scenes work for campaign scenes:
    the block room written y-up, loaded with scene_up y, is the z-up room, so its episode
    starts where the z-up file's does and sees the same clearances; read z-up, the file is
    another (sideways) room."""
    from diagrams.campaign import config_from_args, parse_args

    text = open(block_room).read().splitlines()
    yup = tmp_path / "block_room_yup.obj"  # World (x, y, z) is the file's (x, -z, y).
    yup.write_text(
        "\n".join(
            f"v {float(x)} {float(z)} {-float(y)}" if line.startswith("v ") else line
            for line in text
            for x, y, z in [line.split()[1:4] if line.startswith("v ") else (0, 0, 0)]
        )
        + "\n"
    )
    urdf = tmp_path / "block_room.urdf"
    urdf.write_text(
        '<?xml version="1.0"?><robot name="room"><link name="base"><visual>'
        '<geometry><mesh filename="block_room.obj"/></geometry></visual></link>'
        "</robot>\n"
    )
    (tmp_path / "c.yaml").write_text("run: {scene_up: y}\n")
    args = [
        "--workers",
        "0",
        "--episodes",
        "1",
        "--episode-seconds",
        "1",
        "--families",
        "any",
        "--dynamics",
        "single",
    ]
    runs = {
        "z": ["--scene", block_room],
        "y": ["--scene", str(yup), "--scene-up", "y"],
        "yaml": ["--config", str(tmp_path / "c.yaml"), "--scene", str(yup)],
        "urdf": ["--scene", str(urdf)],
    }
    rows = {}
    for name, extra in runs.items():
        config = config_from_args(parse_args(args + extra + ["--out", str(tmp_path / name)]))
        assert config.run.scene_up == ("y" if name in ("y", "yaml") else "z")
        run_campaign(config, progress=False)
        (rows[name],) = read_results(config.out).to_pylist()
        assert rows[name]["status"] == "ok", (name, rows[name]["error"])
    start = [rows["z"][k] for k in ("start_x", "start_y", "start_z", "start_yaw")]
    for row in rows.values():
        np.testing.assert_allclose(
            [row[k] for k in ("start_x", "start_y", "start_z", "start_yaw")], start, atol=1e-9
        )
        np.testing.assert_allclose(
            row["min_true_clearance_m"], rows["z"]["min_true_clearance_m"], atol=1e-6
        )
    # Read z-up, the y-up file is a room on its side: its start lies elsewhere.
    sideways = EpisodeGenerator(
        config_from_args(parse_args(args + ["--scene", str(yup), "--out", str(tmp_path / "side")]))
    ).spec(0)
    assert not np.allclose(sideways.start[:3], start[:3], atol=1e-3)


@pytest.mark.slow
def test_cli_end_to_end_in_process(tmp_path):
    from diagrams.campaign import main

    out = tmp_path / "c"
    assert (
        main(
            [
                "--workers",
                "0",
                "--episodes",
                "3",
                "--episode-seconds",
                "1",
                "--families",
                "forward",
                "--families",
                "teleop",
                "--dynamics",
                "double",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    rows = read_results(out).to_pylist()
    assert [r["status"] for r in rows] == ["ok"] * 3
    assert [r["family"] for r in rows] == ["forward", "teleop", "forward"]
    assert all(r["steps"] == 10 and r["collided"] is False for r in rows)
    assert "95 % upper" in (out / "REPORT.md").read_text()


@pytest.mark.slow
def test_quick_end_to_end(tmp_path):
    out = tmp_path / "cq"
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "diagrams.campaign", "--quick", "--out", str(out), "--no-progress"],
        check=True,
        timeout=600,
    )
    rows = read_results(out).to_pylist()
    assert len(rows) == 21 and all(r["status"] == "ok" for r in rows)
    assert {r["family"] for r in rows} == set(FAMILIES)
    assert {r["plant"] for r in rows} == {"single", "double", "dubins"}
    assert "95 % upper bound" in (out / "REPORT.md").read_text()
    assert time.perf_counter() - start < 600


# ------------------------------------------------------------------------------------------
# Ray: faults with real actors, and a run against a `ray start --head` cluster.


@pytest.fixture
def ray_pickles_this_module():
    """Ray workers cannot import this test module: ship its functions by value."""
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def _ray_faults(config, spec, scenes):
    if spec.episode_id == 1:
        raise ValueError("raised on purpose")
    if spec.episode_id == 2:
        time.sleep(3600)  # Hangs.
    if spec.episode_id == 3:
        os._exit(7)  # The worker process dies.
    return fake_row(config, spec)


@pytest.mark.slow
def test_ray_records_raising_hanging_and_crashing_episodes_and_completes(
    tmp_path, block_room, ray_pickles_this_module
):
    config = _config(tmp_path, episodes=7, workers=2, timeout_s=8.0, scenes=[block_room])
    start = time.perf_counter()
    run_campaign(config, progress=False, episode_fn=_ray_faults)
    rows = {r["episode_id"]: r for r in read_results(config.out).to_pylist()}
    assert sorted(rows) == list(range(7))
    assert "ValueError: raised on purpose" in rows[1]["error"]
    assert rows[2]["error"].startswith("timeout")
    assert rows[3]["error"].startswith("worker died")
    assert all(rows[i]["status"] == "ok" for i in (0, 4, 5, 6))
    assert all(rows[i]["status"] == "failed" for i in (1, 2, 3))
    assert time.perf_counter() - start < 120


@pytest.mark.slow
def test_ray_workers_are_replaced_after_worker_episodes(
    tmp_path, block_room, ray_pickles_this_module
):
    config = _config(tmp_path, episodes=6, workers=1, worker_episodes=2, scenes=[block_room])
    run_campaign(config, progress=False, episode_fn=pid_row)
    rows = sorted(read_results(config.out).to_pylist(), key=lambda r: r["episode_id"])
    assert [r["status"] for r in rows] == ["ok"] * 6
    pids = [r["worker"] for r in rows]
    # One actor at a time, two episodes each: three processes, in order.
    assert pids[0] == pids[1] != pids[2] == pids[3] != pids[4] == pids[5]
    assert len(set(pids)) == 3


@pytest.mark.slow
def test_ray_workers_over_the_memory_limit_are_replaced(
    tmp_path, block_room, ray_pickles_this_module
):
    # A 1 MB limit: every worker is over it after its first episode.
    config = _config(tmp_path, episodes=3, workers=1, worker_memory_mb=1.0, scenes=[block_room])
    run_campaign(config, progress=False, episode_fn=pid_row)
    rows = read_results(config.out).to_pylist()
    assert [r["status"] for r in rows] == ["ok"] * 3
    assert len({r["worker"] for r in rows}) == 3
    assert "_worker_rss_mb" not in rows[0]  # The driver's bookkeeping stays out of the table.


def test_resident_memory_is_read():
    from nerfcbf_drake.campaign.runner import resident_mb

    assert resident_mb() is None or 1.0 < resident_mb() < 1e6


KILLER = """
import os, signal, sys, time
starts, victim = sys.argv[1], int(sys.argv[2])
deadline = time.time() + 300
while time.time() < deadline:
    if os.path.exists(starts):
        for line in open(starts).read().splitlines():
            episode, pid = map(int, line.split())
            if episode == victim:
                time.sleep(0.1)  # Mid-episode: building or simulating (either takes longer).
                os.kill(pid, signal.SIGKILL)
                print(pid)
                sys.exit(0)
    time.sleep(0.05)
sys.exit(1)
"""


def _announced_episode(config, spec, scenes):
    """A real episode (`runner.run_spec`) that first notes its id and worker pid in a file.
    The episode the killer waits for (CAMPAIGN_TEST_VICTIM) then holds a second before it
    runs, so the kill lands in it: on an idle machine a warm 1 s episode can end before the
    killer's 0.1 s wait does, and the kill then hit the worker's next episode."""
    from nerfcbf_drake.campaign.runner import run_spec

    with open(os.environ["CAMPAIGN_TEST_STARTS"], "a") as f:
        f.write(f"{spec.episode_id} {os.getpid()}\n")
    if str(spec.episode_id) == os.environ.get("CAMPAIGN_TEST_VICTIM"):
        time.sleep(1.0)
    return run_spec(config, spec, scenes)


def _journal(out):
    with open(os.path.join(out, "episodes.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


@pytest.mark.slow
def test_a_worker_killed_mid_episode_loses_nothing_and_its_episode_runs_again(
    tmp_path, block_room, ray_pickles_this_module, monkeypatch
):
    """12 real episodes of 1 s on 2 Ray workers; another process SIGKILLs the worker running
    episode 5 a tenth of a second into it. The campaign completes with an ok row for every episode:
    episode 5's failure ("worker died ... run again") is journaled, then it runs again on a
    fresh worker; every other episode ran exactly once; the table has one row per episode."""
    starts = tmp_path / "starts.txt"
    monkeypatch.setenv("CAMPAIGN_TEST_STARTS", str(starts))  # Ray workers inherit it.
    monkeypatch.setenv("CAMPAIGN_TEST_VICTIM", "5")
    config = _config(
        tmp_path,
        episodes=12,
        workers=2,
        scenes=[block_room],
        robots=["single", "double"],
        families=["forward", "any"],
    )
    killer = subprocess.Popen(
        [sys.executable, "-c", KILLER, str(starts), "5"], stdout=subprocess.PIPE, text=True
    )
    try:
        run_campaign(config, progress=False, episode_fn=_announced_episode)
    finally:
        killer.wait(timeout=30)
    killed = int(killer.stdout.read())
    ran = [tuple(map(int, line.split())) for line in starts.read_text().splitlines()]
    assert (5, killed) in ran and [e for e, _ in ran].count(5) == 2
    assert sorted(e for e, _ in ran if e != 5) == [i for i in range(12) if i != 5]
    journal = _journal(config.out)
    assert [r["episode_id"] for r in journal if r["status"] != "ok"] == [5]
    (death,) = [r for r in journal if r["status"] != "ok"]
    assert death["error"].startswith("worker died") and "run again" in death["error"]
    assert sorted(r["episode_id"] for r in journal if r["status"] == "ok") == list(range(12))
    rows = read_results(config.out).to_pylist()
    assert [r["episode_id"] for r in rows] == list(range(12))
    assert all(r["status"] == "ok" and r["steps"] == 10 for r in rows)
    assert rows[5]["worker"].split(":")[1] != str(killed)


@pytest.mark.slow
def test_a_killed_driver_resumes_and_completes(tmp_path, block_room):
    """SIGKILL of the campaign's driver process (and so its private Ray) after a few rows:
    rerunning the same command skips what finished (those rows stay as written) and completes
    the campaign, one ok row per episode."""
    out = tmp_path / "c"
    command = [
        sys.executable,
        "-m",
        "diagrams.campaign",
        "--scene",
        block_room,
        "--episodes",
        "12",
        "--episode-seconds",
        "1",
        "--families",
        "forward",
        "--dynamics",
        "single",
        "--dynamics",
        "double",
        "--workers",
        "2",
        "--out",
        str(out),
        "--no-progress",
    ]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(
            [os.path.dirname(os.path.dirname(os.path.abspath(__file__)))]
            + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        ),
    }
    driver = subprocess.Popen(
        command,
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 300
        while not (out / "episodes.jsonl").is_file() or len(_journal(out)) < 3:
            assert driver.poll() is None and time.time() < deadline, "no rows came"
            time.sleep(0.1)
        os.kill(driver.pid, 9)
        driver.wait(timeout=30)
    finally:
        try:  # What the driver started (its Ray) shares its process group.
            os.killpg(driver.pid, 9)
        except ProcessLookupError:
            pass
    before = {r["episode_id"]: r for r in _journal(out) if r["status"] == "ok"}
    assert 3 <= len(before) < 12
    assert not (out / "REPORT.md").exists()
    subprocess.run(
        command, env=env, check=True, timeout=600, stdout=subprocess.DEVNULL, start_new_session=True
    )
    journal = _journal(out)
    ok = [r["episode_id"] for r in journal if r["status"] == "ok"]
    assert sorted(ok) == list(range(12))  # Each once: what had finished did not run again.
    rows = {r["episode_id"]: r for r in read_results(out).to_pylist()}
    assert sorted(rows) == list(range(12)) and all(r["status"] == "ok" for r in rows.values())
    for i, row in before.items():
        assert rows[i]["finished_at"] == row["finished_at"]
        assert rows[i]["min_true_clearance_m"] == row["min_true_clearance_m"]
    assert "95 % upper" in (out / "REPORT.md").read_text()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_campaign_on_a_ray_start_head_cluster(tmp_path, block_room, ray_pickles_this_module):
    port = _free_port()
    temp = f"/tmp/ray_campaign_test_{port}"
    head = subprocess.Popen(
        [
            "ray",
            "start",
            "--head",
            "--block",
            f"--port={port}",
            "--num-cpus=2",
            "--node-ip-address=127.0.0.1",
            "--include-dashboard=false",
            f"--temp-dir={temp}",
            "--disable-usage-stats",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        config = _config(
            tmp_path, episodes=4, workers=2, address=f"127.0.0.1:{port}", scenes=[block_room]
        )
        deadline = time.time() + 60
        while True:  # Wait for the head's GCS to listen.
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.time() < deadline, "ray head did not start"
                time.sleep(0.5)
        run_campaign(config, progress=False, episode_fn=lambda c, s, scenes: fake_row(c, s))
        rows = read_results(config.out).to_pylist()
        assert [r["status"] for r in rows] == ["ok"] * 4
        assert len({r["worker"] for r in rows}) >= 1
    finally:
        os.killpg(head.pid, 15)  # The head and the processes it started, by its group id.
        try:
            head.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, 9)
        shutil.rmtree(temp, ignore_errors=True)


def test_docs_list_the_results_schema():
    from pathlib import Path

    from nerfcbf_drake.campaign.results import COLUMNS

    text = (Path(__file__).resolve().parent.parent / "docs" / "campaigns.md").read_text()
    rows = [line.split("|")[1:4] for line in text.splitlines() if line.startswith("| `")]
    documented = [
        (n.strip().strip("`"), t.strip(), d.strip())
        for n, t, d in rows
        if t.strip() in ("int64", "float64", "string", "bool")
    ]
    assert documented == [tuple(c) for c in COLUMNS]


def test_html_replay_of_an_episode(tmp_path):
    from nerfcbf_drake.campaign.replay import write_html_replay

    config = _config(tmp_path, episodes=1, episode_seconds=1.0)
    spec = EpisodeGenerator(config).spec(0)
    path = tmp_path / "replay" / "episode_000000.html"
    metrics = write_html_replay(config, spec, path)
    assert metrics["steps"] == 10 and metrics["status"] == "completed"
    html = path.read_text()
    assert html.lstrip().lower().startswith("<!doctype html") or "<html" in html[:200].lower()
    assert "animation" in html.lower() and len(html) > 100_000  # The room mesh is embedded.
