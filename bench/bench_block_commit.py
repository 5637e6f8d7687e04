"""Benchmark: a commit of a map on sparse blocks during online mapping, incremental
(`RenderBlocks.from_grid(previous=...)`, what `NerfMap.commit` does) against a full rebuild of
the same snapshot, in the same run.

    python bench/bench_block_commit.py --map BLOCK_MAP [--keyframes 6] [--iterations 3]
                                       [--range R] [--json out.json]

The map (a block build's checkpoint) is loaded and committed once. Then, per round, one
keyframe is added (`NerfSlamCore.add_keyframe`: fusion into the blocks, growth if its frustum
reaches past the grid) and refined (`map_step`), and the new snapshot is built both ways:
incrementally from the last commit and in full. The keyframes are the map's own renders at
poses around the grid's centre (turning by 0.4 rad and stepping 0.3 m each), scaled by 0.98
so that fusion and training change the field; `--range R` drops returns beyond R m (a view
at a wall nearby: fusion and training change only what lies within R). Each round checks that both
ways give the same
SDF table and pool, the same skip grid and the same depth images. Reported: per round the
seconds of each and the blocks allocated; medians and their ratio. The load average before
and after is printed: compare runs of one invocation only.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nerfcbf_drake.nerf.block_field import BlockSdfField  # noqa: E402
from nerfcbf_drake.nerf.checkpoint import load_map  # noqa: E402
from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer  # noqa: E402
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC  # noqa: E402
from nerfcbf_drake.slam.core import NerfSlamCore  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", required=True, help="a map on blocks (a block build)")
    p.add_argument("--keyframes", type=int, default=6)
    p.add_argument("--iterations", type=int, default=3, help="refinement steps per keyframe")
    p.add_argument(
        "--range",
        type=float,
        default=0.0,
        help="drop keyframe returns beyond this many m (0: keep all)",
    )
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    nerf_map = load_map(args.map)
    if not isinstance(nerf_map.field, BlockSdfField):
        print(f"{args.map} is not on blocks (build it with --map-storage blocks)")
        return 2
    print(f"load average before: {os.getloadavg()}")
    cam = cbf_camera_config()
    nerf_map.commit()
    lo, hi = nerf_map.field.bounds()
    c = (lo + hi) / 2
    z = float(min(max(lo[2] + 1.0, c[2]), hi[2] - 0.5))
    X = planar_poses_to_X_WC([[c[0] + 0.3 * k, c[1], z, 0.4 * k] for k in range(args.keyframes)])
    depth = nerf_map.render_depth(X, cam) * np.float32(0.98)
    if args.range > 0:
        depth[depth > args.range] = 0.0  # No return: no evidence beyond the range.
    core = NerfSlamCore(nerf_map, cam)
    rows = []
    for k in range(args.keyframes):
        core.add_keyframe(np.zeros(depth[k].shape + (3,), np.uint8), depth[k], X[k])
        core.map_step(iterations=args.iterations, commit=False)
        t = time.perf_counter()
        nerf_map.commit()
        incremental = time.perf_counter() - t
        t = time.perf_counter()
        full = FastDepthRenderer(
            nerf_map.field, nerf_map.render_config, None, closed_faces=nerf_map.closed_faces
        )
        rebuild = time.perf_counter() - t
        a, b = nerf_map.renderer.blocks, full.blocks
        same = (
            np.array_equal(a.sdf_table, b.sdf_table)
            and np.array_equal(a.sdf_pool, b.sdf_pool)
            and np.array_equal(a.skip_pool[a.skip_table], b.skip_pool[b.skip_table])
            and np.array_equal(
                nerf_map.renderer.render(X, cam)[0].numpy(), full.render(X, cam)[0].numpy()
            )
        )
        if not same:
            print(f"keyframe {k}: the incremental commit differs from a full rebuild")
            return 1
        rows.append(
            {
                "keyframe": k,
                "incremental_s": incremental,
                "full_s": rebuild,
                "updated": bool(a.updated),
                "allocated": nerf_map.field.grid.allocated,
                "table_blocks": int(np.prod(nerf_map.field.grid.block_shape)),
            }
        )
        print(
            f"keyframe {k}: incremental {incremental:.3f} s ({'update' if a.updated else 'full'})"
            f", full rebuild {rebuild:.3f} s, {rows[-1]['allocated']} blocks allocated of "
            f"{rows[-1]['table_blocks']}"
        )
    inc = float(np.median([r["incremental_s"] for r in rows]))
    full = float(np.median([r["full_s"] for r in rows]))
    print(f"median: incremental {inc:.3f} s, full rebuild {full:.3f} s, ratio {inc / full:.2f}")
    print(f"load average after: {os.getloadavg()}")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {"map": args.map, "rows": rows, "median_incremental_s": inc, "median_full_s": full},
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
