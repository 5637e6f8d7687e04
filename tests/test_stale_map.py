"""A world that changed since mapping: Room1 plus a box, with the shipped Room1 map (built before
the box). The staleness monitor flags the box from the first frame."""

import shutil
from pathlib import Path

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.assets import room1_dir, room1_map_path
from nerfcbf_drake.nerf.checkpoint import load_map
from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.scenes.scene import default_start_pose, load_scene
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.slam.core import NerfSlamCore
from nerfcbf_drake.slam.health import SLAM_HEALTH_NAMES
from nerfcbf_drake.slam.system import NerfSlam
from nerfcbf_drake.timing import CONTROL_PERIOD_S
from tests.test_nerf_slam_system import images

BOX_SIZE = (0.5, 0.2, 0.8)  # x, y, z (m): a box put down after mapping.
BOX_AHEAD = 1.1  # m from the start to the box's near face.


def write_room1_with_box(directory: Path) -> Path:
    """Room1's OBJ with one box centred at the start's height (the robot flies 1 m above the
    floor: a box on the floor would pass under it), its near face BOX_AHEAD in front of the
    start (Room1's start faces +y), in `directory` (with Room1's material, atlas and
    scene.json)."""
    directory.mkdir(parents=True, exist_ok=True)
    source = room1_dir()
    for name in ("room1.mtl", "room1_atlas.png", "scene.json"):
        shutil.copy(source / name, directory / name)
    x, y, z, _ = default_start_pose(load_scene(source / "room1.obj"))
    sx, sy, sz = BOX_SIZE
    lo = np.array([x - sx / 2, y + BOX_AHEAD, z - sz / 2])
    hi = lo + [sx, sy, sz]
    text = (source / "room1.obj").read_text()
    n_v = sum(1 for line in text.splitlines() if line.startswith("v "))
    n_n = sum(1 for line in text.splitlines() if line.startswith("vn "))
    corners = [
        (
            lo[0] if i & 1 == 0 else hi[0],
            lo[1] if i & 2 == 0 else hi[1],
            lo[2] if i & 4 == 0 else hi[2],
        )
        for i in range(8)
    ]
    # Faces as corner indices (counter-clockwise seen from outside) and their normals.
    quads = [
        ((0, 2, 6, 4), (-1, 0, 0)),
        ((1, 5, 7, 3), (1, 0, 0)),
        ((0, 4, 5, 1), (0, -1, 0)),
        ((2, 3, 7, 6), (0, 1, 0)),
        ((0, 1, 3, 2), (0, 0, -1)),
        ((4, 6, 7, 5), (0, 0, 1)),
    ]
    lines = ["", "o new_box"] + [f"v {a:.5f} {b:.5f} {c:.5f}" for a, b, c in corners]
    lines += [f"vn {a} {b} {c}" for _, (a, b, c) in quads]
    for k, (q, _) in enumerate(quads):
        v = [n_v + 1 + i for i in q]
        n = n_n + 1 + k
        lines += [
            f"f {v[0]}/1/{n} {v[1]}/1/{n} {v[2]}/1/{n}",
            f"f {v[0]}/1/{n} {v[2]}/1/{n} {v[3]}/1/{n}",
        ]
    path = directory / "room1.obj"
    path.write_text(text + "\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def changed_room1(tmp_path_factory):
    return load_scene(write_room1_with_box(tmp_path_factory.mktemp("room1_box")))


def standing_slam(nerf_map, camera, start, color, depth):
    """NerfSlam (mapping off) at `start`, standing still, fed the same frame on every tick:
    (system, context)."""
    system = NerfSlam(make_model("single"), NerfSlamCore(nerf_map, camera), start, mapping="off")
    context = system.CreateDefaultContext()
    system.GetInputPort("color_image").FixValue(context, color)
    system.GetInputPort("depth_image").FixValue(context, depth)
    system.GetInputPort("applied_command").FixValue(context, np.zeros(3))
    return system, context


def test_the_monitor_flags_the_box_from_the_first_frame(changed_room1, caplog):
    camera = cbf_camera_config()
    with caplog.at_level("WARNING"):
        nerf_map = load_map(room1_map_path(), scene=changed_room1)  # Earlier version: warns.
    assert any("earlier version" in r.getMessage() for r in caplog.records)
    start = default_start_pose(changed_room1)
    color, depth = images(SceneRenderer(changed_room1, camera), start)
    before = SceneRenderer(load_scene(room1_dir() / "room1.obj"), camera).render_depth(
        planar_poses_to_X_WC(start[None])
    )[0]
    now = depth.get_value().data[:, :, 0]
    box = now < before - 0.05  # Where the box hides the room, by ground truth.
    assert box.sum() > 100
    system, context = standing_slam(nerf_map, camera, start, color, depth)
    with caplog.at_level("WARNING"):
        Simulator(system, context).AdvanceTo(0.5 * CONTROL_PERIOD_S)
    health = dict(zip(SLAM_HEALTH_NAMES, system.GetOutputPort("tracking_health").Eval(context)))
    stale = system.last_stale_mask
    assert health["tracking_ok"] == 1.0  # The box is a small part of the view.
    assert health["stale_pixels"] == stale.sum() >= system.staleness.min_pixels
    assert any("the map is stale" in r.getMessage() for r in caplog.records)
    assert system.core.force_keyframe  # Mapping takes this frame first.
    # The stale pixels are the box's: most of the box is flagged, little else.
    assert (stale & box).sum() >= 0.7 * box.sum()
    assert (stale & ~box).sum() <= 0.1 * stale.sum()


def test_a_stale_view_is_keyframed_once_until_its_stale_region_grows(changed_room1):
    """The same stale view, frame after frame (no mapping: nothing is learnt): only the first
    frame is forced to be a keyframe; a frame whose stale region grew by half (something new
    in view) is forced again."""
    camera = cbf_camera_config()
    nerf_map = load_map(room1_map_path(), scene=changed_room1)
    start = default_start_pose(changed_room1)
    color, depth = images(SceneRenderer(changed_room1, camera), start)
    system, context = standing_slam(nerf_map, camera, start, color, depth)
    simulator = Simulator(system, context)
    forced, regions = [], []
    for k in range(3):
        simulator.AdvanceTo((k + 0.5) * CONTROL_PERIOD_S)
        forced.append(system.core.force_keyframe)
        regions.append(int(system.last_stale_mask.sum()))
    assert forced == [True, False, False]
    assert min(regions) >= system.staleness.min_pixels  # Stale all along.
    # Something new, nearer than the room, beside the box: the region grows by > 60 %.
    grown = depth.get_value().data.copy()
    grown[5:35, 5:30, 0] = 0.6
    d = ImageDepth32F(grown.shape[1], grown.shape[0])
    d.mutable_data[:] = grown
    system.GetInputPort("depth_image").FixValue(context, AbstractValue.Make(d))
    simulator.AdvanceTo(3.5 * CONTROL_PERIOD_S)
    assert system.last_stale_mask.sum() >= 1.5 * min(regions)
    assert system.core.force_keyframe


@pytest.mark.slow  # ~1 min on 2 loaded cores.
def test_closed_loop_the_robot_does_not_drive_into_the_box(changed_room1):
    """NeRF foresight with the stale map, live tracking (inline mapping: deterministic), forward
    policy, rig `front`: by ground truth the robot stays clear of the box."""
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.sim.episode import run_episode

    config = TeleopConfig(
        policy="forward",
        scene=str(changed_room1.path),
        map=str(room1_map_path()),
        mapping="inline",
        rig="front",
        robot="single",
        duration=3.0,
        headless=True,
    )
    metrics, systems = run_episode(config, scene=changed_room1)
    assert not metrics["collided"]
    assert metrics["min_true_clearance_m"] > 0.05
    table = systems.logger.table()
    assert table["slam_stale_pixels"][0] >= systems.slam.staleness.min_pixels  # From step 0.
    # It stopped in front of the box (near face at y = start + BOX_AHEAD), not beside it.
    start = default_start_pose(changed_room1)
    assert table["y"].max() < start[1] + BOX_AHEAD
