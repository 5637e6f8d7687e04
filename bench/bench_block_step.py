"""Benchmark: a refinement step on sparse blocks (`nerf.block_field.BlockSdfField`) against the
same step on the dense grid, for the same map.

    python bench/bench_block_step.py [--map FILE --scene SCENE ...] [--steps 20] [--rounds 3]
                                     [--rays 2048] [--json out.json]

Per map (default: the shipped Room1 map; more with --map/--scene pairs): the dense field and
a block field of the same SDF, observed mask and colour features (`BlockGrid.from_dense`,
`BlockSdfField.color_from_dense` where the colour spacing is twice the voxel, as by default;
else the block colour starts at zero) are trained, in the same process and alternating, on
the same Drake frames around the scene's default start, both with sparse gradients, without
map-guided samples and with the opacity loss on, `rays` rays a step, in two settings:
geometry only (`w_color = 0`) and with the colour loss (`w_color = 0.2`, the default).
Reported per setting: the median and p90 ms of a step and their ratio; and what each field's
parameters, Adam moments and gradient buffers hold (the dense SDF and colour grids against
the block SDF and colour pools). The load average before and after is printed: compare runs
of one invocation only.
"""

import argparse
import copy
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_map_step import start_frames, time_steps  # noqa: E402  (this folder)

from nerfcbf_drake.assets import room1_map_path  # noqa: E402
from nerfcbf_drake.nerf.block_field import BlockSdfField  # noqa: E402
from nerfcbf_drake.nerf.blocks import BlockGrid  # noqa: E402
from nerfcbf_drake.nerf.checkpoint import load_map  # noqa: E402
from nerfcbf_drake.nerf.train import MapTrainer, TrainConfig  # noqa: E402
from nerfcbf_drake.scenes.scene import load_scene  # noqa: E402


def trained_bytes(param):
    """Parameter + two Adam moments + the sparse accumulator (value, mark, list entry)."""
    n = param.numel()
    return n * (4 + 8 + 4) + (n // param.shape[1]) * (1 + 4)


def step_times(nerf_map, scene, steps, rounds, rays):
    frames = start_frames(scene)
    field = nerf_map.field
    observed = (
        nerf_map.observed
        if nerf_map.observed is not None
        else torch.ones(field.sdf.shape[2:], dtype=torch.bool)
    )
    grid = BlockGrid.from_dense(
        field.sdf.detach()[0, 0],
        observed,
        field.origin,
        field.config.voxel_size,
        field.config.truncation,
    )
    reference = BlockSdfField(grid, field.config)
    same_colour = abs(reference.color_voxel_size - field.config.color_voxel_size) < 1e-9
    out = {
        "vertices": int(field.sdf.numel()),
        "blocks_allocated": int(grid.allocated),
        "colour_copied": bool(same_colour),
        "dense_trained_bytes": int(trained_bytes(field.sdf) + trained_bytes(field.color_grid)),
        "blocks_trained_bytes": int(
            trained_bytes(reference.sdf) + trained_bytes(reference.color_grid)
        ),
    }
    for name, w_color in (("geometry", 0.0), ("colour", 0.2)):
        config = TrainConfig(rays_per_batch=rays, w_color=w_color, n_guided=0, w_opacity=1.0)
        times = {"dense": [], "blocks": []}
        for _ in range(rounds):
            for path in ("dense", "blocks"):
                if path == "dense":
                    f = copy.deepcopy(field)
                else:
                    f = BlockSdfField(copy.deepcopy(grid), field.config)
                    if same_colour:
                        f.color_from_dense(field.color_grid)
                        f.decoder.load_state_dict(field.decoder.state_dict())
                trainer = MapTrainer(f, config, seeded_ray_samples=True)
                assert trainer.sink is not None
                times[path] += time_steps(trainer, frames, steps)
        dense, blocks = np.median(times["dense"]), np.median(times["blocks"])
        out[name] = {
            "dense_step_ms_median": float(dense),
            "blocks_step_ms_median": float(blocks),
            "dense_step_ms_p90": float(np.percentile(times["dense"], 90)),
            "blocks_step_ms_p90": float(np.percentile(times["blocks"], 90)),
            "blocks_over_dense": float(blocks / dense),
        }
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map", action="append", default=[])
    parser.add_argument("--scene", action="append", default=[])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--rays", type=int, default=2048)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if len(args.map) != len(args.scene):
        raise SystemExit("give --map and --scene in pairs")
    pairs = [(str(room1_map_path()), None)] + list(zip(args.map, args.scene))
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    out = {}
    for map_path, scene_path in pairs:
        scene = load_scene(scene_path)
        r = step_times(load_map(map_path, scene=scene), scene, args.steps, args.rounds, args.rays)
        out[scene.name] = r
        print(
            f"{scene.name}: {r['vertices'] / 1e6:.1f} M vertices, {r['blocks_allocated']} "
            f"blocks allocated; trained state dense {r['dense_trained_bytes'] / 1e6:.0f} MB, "
            f"blocks {r['blocks_trained_bytes'] / 1e6:.0f} MB",
            flush=True,
        )
        for name in ("geometry", "colour"):
            t = r[name]
            print(
                f"  {name}: step dense {t['dense_step_ms_median']:.1f} ms (p90 "
                f"{t['dense_step_ms_p90']:.1f}), blocks {t['blocks_step_ms_median']:.1f} ms "
                f"(p90 {t['blocks_step_ms_p90']:.1f}): {t['blocks_over_dense']:.2f}x",
                flush=True,
            )
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
