"""Benchmark: the map's refinement step with sparse grid gradients against autograd's dense ones.

    python bench/bench_map_step.py [--map FILE --scene SCENE ...] [--steps 20] [--rounds 3]
                                   [--episodes 2] [--json out.json]

Both paths run in the same process, alternating, on the same field copy and frames:

  * dense: autograd's gradient of `grid_sample` (a tensor the size of each grid, zeroed and
    scattered into every step) and `LazyAdam`'s scan of it for non-zeros;
  * sparse: `nerf.sparse_grad` (the library's default): the C kernel accumulates into a
    persistent buffer at the vertices the batch reached, and Adam updates just those.

Per map (default: the shipped Room1 map; more with --map/--scene pairs, e.g. a cached
multiroom map): the median ms of a training step (1024 rays, online mapping's batch) and the
ratio. Then `--episodes` NeRF campaign episodes (Room1, single integrator, family `any`,
inline mapping, rig ring4-tall; the episodes of `bench/bench_slam_step.py`) with each path,
alternating: wall time and the time in mapping steps. Also the skip-grid distance transform
on the map's grid (`kernel.chessboard_distance`, the part of a commit that follows the grid's
size). The load average before and after is printed: compare runs of one invocation only.
"""

import argparse
import contextlib
import copy
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nerfcbf_drake.assets import room1_map_path  # noqa: E402
from nerfcbf_drake.nerf import kernel, sparse_grad  # noqa: E402
from nerfcbf_drake.nerf.checkpoint import load_map  # noqa: E402
from nerfcbf_drake.nerf.depth_renderer import BAND_BETAS, SKIP_CAP, _cell_min  # noqa: E402
from nerfcbf_drake.nerf.train import FrameSet, MapTrainer, TrainConfig  # noqa: E402
from nerfcbf_drake.scenes.scene import default_start_pose, load_scene  # noqa: E402
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC  # noqa: E402
from nerfcbf_drake.sensing.drake_render import SceneRenderer  # noqa: E402


@contextlib.contextmanager
def dense_gradients():
    """Within: trainers built keep autograd's dense gradients (the baseline)."""
    original = sparse_grad.available
    sparse_grad.available = lambda device: False
    try:
        yield
    finally:
        sparse_grad.available = original


def start_frames(scene):
    """Drake RGB-D frames at 8 poses around the scene's default start (the CBF camera)."""
    cam = cbf_camera_config()
    start = default_start_pose(scene)
    poses = np.stack([start + [0.05 * k, 0.0, 0.0, 0.4 * k] for k in range(8)])
    X = planar_poses_to_X_WC(poses)
    renderer = SceneRenderer(scene, cam)
    return FrameSet(renderer.render_depth(X), renderer.render_color(X), X, cam)


def time_steps(trainer, frames, steps):
    """ms of each of `steps` training steps, after one warm-up step (the sparse
    accumulators are allocated there)."""
    trainer.step(frames)
    out = []
    for _ in range(steps):
        t = time.perf_counter()
        trainer.step(frames)
        out.append(1e3 * (time.perf_counter() - t))
    return out


def step_times(nerf_map, scene, steps, rounds):
    frames = start_frames(scene)
    times = {"dense": [], "sparse": []}
    for _ in range(rounds):
        for path in ("dense", "sparse"):
            field = copy.deepcopy(nerf_map.field)
            with dense_gradients() if path == "dense" else contextlib.nullcontext():
                trainer = MapTrainer(
                    field, TrainConfig(rays_per_batch=1024), seeded_ray_samples=True
                )
            assert (trainer.sink is None) == (path == "dense")
            times[path] += time_steps(trainer, frames, steps)
    dense, sparse = np.median(times["dense"]), np.median(times["sparse"])
    sdf = nerf_map.field.sdf.detach()
    active = _cell_min(sdf[0, 0].numpy()) <= BAND_BETAS * nerf_map.field.config.beta
    cb = []
    for _ in range(5):
        t = time.perf_counter()
        kernel.chessboard_distance(active, SKIP_CAP)
        cb.append(1e3 * (time.perf_counter() - t))
    return {
        "vertices": int(sdf.numel()),
        "color_entries": int(nerf_map.field.color_grid.numel()),
        "dense_step_ms_median": float(dense),
        "sparse_step_ms_median": float(sparse),
        "dense_step_ms_p90": float(np.percentile(times["dense"], 90)),
        "sparse_step_ms_p90": float(np.percentile(times["sparse"], 90)),
        "speedup": float(dense / sparse),
        "chessboard_ms_median": float(np.median(cb)),
    }


def episode_times(n_episodes, rounds):
    from nerfcbf_drake.campaign.config import CampaignConfig
    from nerfcbf_drake.campaign.generator import EpisodeGenerator, teleop_config
    from nerfcbf_drake.sim.episode import run_episode
    from nerfcbf_drake.slam.core import NerfSlamCore

    config = CampaignConfig(
        predictors=["nerf"],
        robots=["single"],
        families=["any"],
        episodes=max(n_episodes, 1),
        episode_seconds=5.0,
    )
    generator = EpisodeGenerator(config)
    scene = load_scene()
    step = NerfSlamCore.map_step
    spent = []

    def timed(core, *a, **k):
        t = time.perf_counter()
        try:
            return step(core, *a, **k)
        finally:
            spent.append(time.perf_counter() - t)

    rows = []
    NerfSlamCore.map_step = timed
    try:
        run_episode(teleop_config(config, generator.spec(0)), scene=scene)  # warm-up
        for _ in range(rounds):
            for i in range(n_episodes):
                for path in ("dense", "sparse"):
                    spent.clear()
                    with dense_gradients() if path == "dense" else contextlib.nullcontext():
                        t = time.perf_counter()
                        metrics, _ = run_episode(
                            teleop_config(config, generator.spec(i)), scene=scene
                        )
                        wall = time.perf_counter() - t
                    rows.append(
                        {
                            "path": path,
                            "episode": i,
                            "wall_s": wall,
                            "map_steps_s": float(np.sum(spent)),
                            "collided": bool(metrics["collided"]),
                        }
                    )
    finally:
        NerfSlamCore.map_step = step
    out = {}
    for path in ("dense", "sparse"):
        mine = [r for r in rows if r["path"] == path]
        out[path] = {
            "wall_s_total": float(sum(r["wall_s"] for r in mine)),
            "map_steps_s_total": float(sum(r["map_steps_s"] for r in mine)),
            "collided": sum(r["collided"] for r in mine),
            "episodes": len(mine),
        }
    out["wall_ratio"] = out["dense"]["wall_s_total"] / out["sparse"]["wall_s_total"]
    out["map_step_ratio"] = out["dense"]["map_steps_s_total"] / out["sparse"]["map_steps_s_total"]
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", action="append", default=[], help="a map file (with --scene)")
    p.add_argument("--scene", action="append", default=[], help="its scene (path or name)")
    p.add_argument("--steps", type=int, default=20, help="timed steps per path per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--episodes", type=int, default=2, help="campaign episodes per path")
    p.add_argument("--json")
    args = p.parse_args()
    if len(args.map) != len(args.scene):
        p.error("give one --scene per --map")
    if not kernel.has_sparse_grad():
        p.error(
            "the compiled kernel lacks the sparse-gradient functions: "
            "python setup.py build_ext --inplace"
        )
    torch.set_num_threads(1)
    result = {"load_average_before": os.getloadavg(), "threads": 1, "maps": {}}
    maps = [(str(room1_map_path()), "")] + list(zip(args.map, args.scene))
    for path, scene_name in maps:
        scene = load_scene(scene_name or None)
        nerf_map = load_map(path, scene=scene)
        r = step_times(nerf_map, scene, args.steps, args.rounds)
        result["maps"][scene.name] = r
        print(
            f"{scene.name:>16}: {r['vertices'] / 1e6:.2f} M SDF vertices, "
            f"{r['color_entries'] / 1e6:.2f} M colour entries; step dense "
            f"{r['dense_step_ms_median']:.1f} ms (p90 {r['dense_step_ms_p90']:.1f}), sparse "
            f"{r['sparse_step_ms_median']:.1f} ms (p90 {r['sparse_step_ms_p90']:.1f}): "
            f"{r['speedup']:.2f}x; skip-grid distance {r['chessboard_ms_median']:.1f} ms",
            flush=True,
        )
    if args.episodes > 0:
        e = episode_times(args.episodes, max(1, args.rounds // 3))
        result["episodes"] = e
        print(
            f"campaign episodes (Room1, {e['dense']['episodes']} per path): wall dense "
            f"{e['dense']['wall_s_total']:.1f} s, sparse {e['sparse']['wall_s_total']:.1f} s "
            f"({e['wall_ratio']:.2f}x); in mapping steps {e['dense']['map_steps_s_total']:.1f}"
            f" s vs {e['sparse']['map_steps_s_total']:.1f} s ({e['map_step_ratio']:.2f}x); "
            f"collisions {e['dense']['collided']} / {e['sparse']['collided']}"
        )
    result["load_average_after"] = os.getloadavg()
    print(
        f"load average before {result['load_average_before'][0]:.2f}, after "
        f"{result['load_average_after'][0]:.2f}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
