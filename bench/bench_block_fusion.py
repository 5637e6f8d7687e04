"""Benchmark: TSDF fusion into sparse voxel blocks (`nerf.block_fusion.fuse_blocks`) against
the dense grid's fusion (`nerf.train.fuse_frames`, the C kernel), on a build's scan frames.

    python bench/bench_block_fusion.py [--scene NAME_OR_FILE] [--voxel 0.04] [--every K]
        [--scan-radius R] [--rounds 2] [--out out/bench_block_fusion.json]

The frames are Drake renders of the scene's build scan (`build.plan_build` with the default
BuildConfig: its poses, every K-th of them; 240x136, the scan camera), fused over the build's
grid box (`build.explored_bounds`) at `--voxel` (default the configured 4 cm, whatever voxel
the build's memory budget would pick), truncation 3 voxels, max weight 64, the no-return rule
as the build would set it. In one process, alternating dense and blocks for `--rounds`:

  * wall time of each fusion: dense (one thread, as the build runs it), blocks with one and
    with two threads (tiles in parallel);
  * memory of the fused grid: dense SDF + weights (8 bytes a vertex; the observed bits the
    build derives from the weights are left out of both); blocks: the block tables (slot,
    state, free-block weight) plus the pools of allocated blocks (SDF, weight, observed bit);
  * per m² of the scene's surface inside the grid box (the mesh's triangle area whose
    centroid lies in it);
  * equality: the blocks' SDF and observed mask against the dense result at every observed
    vertex (the script fails if they differ).

The dense grid is allocated for the comparison, so a box too large for this machine's memory
cannot be measured against it (`--skip-dense`: blocks only).
"""

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nerfcbf_drake.nerf.block_fusion import fuse_blocks  # noqa: E402
from nerfcbf_drake.nerf.blocks import BLOCK, BlockGrid  # noqa: E402
from nerfcbf_drake.nerf.build import BuildConfig, plan_build  # noqa: E402
from nerfcbf_drake.nerf.field import SdfGridField, grid_layout  # noqa: E402
from nerfcbf_drake.nerf.scan import render_frames, scan_camera_config  # noqa: E402
from nerfcbf_drake.nerf.train import fuse_frames  # noqa: E402
from nerfcbf_drake.scenes.scene import load_scene  # noqa: E402
from nerfcbf_drake.sensing.drake_render import SceneRenderer  # noqa: E402

MAX_WEIGHT = 64.0


def surface_in_box(scene, lo, hi):
    """Triangle area (m²) of the scene mesh whose centroids lie in [lo, hi]."""
    v = scene.vertices[scene.triangles]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    c = v.mean(axis=1)
    inside = np.all((c >= lo) & (c <= hi), axis=1)
    return float(area[inside].sum())


def block_bytes(grid):
    """Tables (int64 slot, uint8 state, float32 free weight per block) + pools (float32 SDF
    and weight, one byte per observed bit, per vertex of each allocated block)."""
    blocks = grid.state.numel()
    return blocks * (8 + 1 + 4) + grid.allocated * BLOCK**3 * (4 + 4 + 1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default=None, help="scene (default: Room1)")
    parser.add_argument("--voxel", type=float, default=0.04)
    parser.add_argument("--every", type=int, default=1, help="fuse every K-th scan frame")
    parser.add_argument("--scan-radius", type=float, default=None)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--skip-dense", action="store_true")
    parser.add_argument("--tile", type=int, default=None, help="blocks per tile edge")
    parser.add_argument("--out", default="out/bench_block_fusion.json")
    args = parser.parse_args()

    scene = load_scene(args.scene)
    config = BuildConfig()
    if args.scan_radius is not None:
        config.scan = dataclasses.replace(config.scan, scan_radius=args.scan_radius)
    poses, _, (lo, hi) = plan_build(scene, config, progress=True)
    poses = poses[:: args.every]
    field_config = dataclasses.replace(
        config.field, voxel_size=args.voxel, truncation=3 * args.voxel
    )
    cam = scan_camera_config(config.scan)
    t0 = time.perf_counter()
    depths, _ = render_frames(SceneRenderer(scene, cam), poses)
    print(f"{len(poses)} frames rendered in {time.perf_counter() - t0:.1f} s")
    cropped = not (np.array_equal(lo, scene.bounds[0]) and np.array_equal(hi, scene.bounds[1]))
    free_depth = cam.depth_max - field_config.truncation if cropped else 0.0

    # The grid an SdfGridField over the box would have (without allocating it).
    g_lo, shape = grid_layout(lo, hi, field_config)
    origin = torch.tensor(g_lo, dtype=torch.float32)
    rows = {"dense": [], "blocks_1": [], "blocks_2": []}
    dense_bytes = None
    grid = None
    for r in range(args.rounds):
        if not args.skip_dense:
            field = SdfGridField(lo, hi, field_config)
            assert field.grid_shape == shape and torch.equal(field.origin, origin)
            t = time.perf_counter()
            weights = fuse_frames(
                field, depths, poses, cam, max_weight=MAX_WEIGHT, free_depth=free_depth
            )
            rows["dense"].append(time.perf_counter() - t)
            dense_bytes = 8 * int(np.prod(shape))
            dense_sdf, seen = field.sdf.detach()[0, 0], weights > 0
            del field, weights
        for threads in (1, 2):
            grid = BlockGrid(origin, field_config.voxel_size, shape, field_config.truncation)
            t = time.perf_counter()
            stats = fuse_blocks(
                grid,
                depths,
                poses,
                cam,
                max_weight=MAX_WEIGHT,
                free_depth=free_depth,
                threads=threads,
                **({"tile": args.tile} if args.tile else {}),
            )
            rows[f"blocks_{threads}"].append(time.perf_counter() - t)
            if not args.skip_dense and r == 0:
                sdf, observed = grid.to_dense()
                if not (torch.equal(observed, seen) and torch.equal(sdf[seen], dense_sdf[seen])):
                    raise SystemExit("block fusion differs from dense fusion")
        if not args.skip_dense:
            del dense_sdf, seen
        print(f"round {r}: " + ", ".join(f"{k} {v[-1]:.2f} s" for k, v in rows.items() if v))

    area = surface_in_box(scene, lo, hi)
    s = grid.stats()
    result = {
        "scene": scene.name,
        "frames": len(poses),
        "voxel_m": args.voxel,
        "grid_vertices": int(np.prod(shape)),
        "box_lo": lo.tolist(),
        "box_hi": hi.tolist(),
        "surface_m2": area,
        "blocks": s.blocks,
        "allocated": s.allocated,
        "free": s.free,
        "unknown": s.unknown,
        "tiles": stats.tiles,
        "tile_frame_calls": stats.calls,
        "blocks_bytes": block_bytes(grid),
        "dense_bytes": dense_bytes,
        "time_s": {k: [round(v, 3) for v in vals] for k, vals in rows.items()},
        "free_depth": free_depth,
    }
    best = {k: min(v) for k, v in rows.items() if v}
    print(
        f"\n{scene.name}: {len(poses)} frames, {result['grid_vertices'] / 1e6:.1f} M vertices "
        f"at {100 * args.voxel:.0f} cm, {area:.0f} m² of surface in the box"
    )
    print(f"  blocks: {s.allocated} allocated, {s.free} free, {s.unknown} unknown of {s.blocks}")
    mem = f"  memory: blocks {result['blocks_bytes'] / 1e6:.1f} MB"
    if dense_bytes:
        mem += f", dense {dense_bytes / 1e6:.1f} MB ({result['blocks_bytes'] / dense_bytes:.2f}x)"
    print(
        mem
        + f"; blocks {result['blocks_bytes'] / area / 1e3:.1f} kB per m²"
        + (f", dense {dense_bytes / area / 1e3:.1f} kB per m²" if dense_bytes else "")
    )
    line = "  time (best of rounds): " + ", ".join(f"{k} {v:.2f} s" for k, v in best.items())
    if "dense" in best:
        line += (
            f"; blocks/dense {best['blocks_1'] / best['dense']:.2f}x (1 thread), "
            f"{best['blocks_2'] / best['dense']:.2f}x (2 threads)"
        )
    print(line)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
