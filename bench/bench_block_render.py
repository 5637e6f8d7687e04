"""The C renderer and min-depth query on block storage against the dense snapshot, one run.

    python bench/bench_block_render.py [--map FILE] [--scene NAME] [--rounds R] [--repeats N]
                                       [--out FILE]

Both renderers snapshot the SAME map (`FastRenderConfig.storage` "dense" and "blocks",
`nerf.blocks.RenderBlocks`); the bench first checks that they give the same depths and
minimum depths bit for bit at every pose it times, then times, alternating the two in
`rounds` rounds so both see the same load, the per-image minimum-depth query (what the
filter asks for) and whole images for 1 / 10 / 100 candidates around held-out poses, at the
CBF camera, with one render thread (the CPU time of the calling thread: the kernel runs in
it). Reports per row the median of each, the ratio blocks / dense (below 1: blocks faster),
the bytes each storage takes, the block snapshot's build time, and the load average.
"""

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.bench_nerf import candidate_poses  # noqa: E402
from nerfcbf_drake.assets import room1_map_path  # noqa: E402
from nerfcbf_drake.nerf.accuracy import heldout_poses  # noqa: E402
from nerfcbf_drake.nerf.blocks import RenderBlocks  # noqa: E402
from nerfcbf_drake.nerf.build import robot_heights  # noqa: E402
from nerfcbf_drake.nerf.checkpoint import load_map  # noqa: E402
from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer  # noqa: E402
from nerfcbf_drake.scenes.scene import load_scene  # noqa: E402
from nerfcbf_drake.sensing.camera import cbf_camera_config  # noqa: E402


def _cpu_ms(fn, repeats):
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t = time.thread_time()
        fn()
        out.append(1e3 * (time.thread_time() - t))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map", default=str(room1_map_path()))
    parser.add_argument("--scene", default=None, help="scene of the map (default: Room1)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--centres", type=int, default=8, help="held-out poses to start from")
    parser.add_argument("--out", default="out/bench_block_render.json")
    args = parser.parse_args(argv)
    scene = load_scene(args.scene)
    nerf_map = load_map(args.map, scene=scene)
    cam = cbf_camera_config()
    dense = FastDepthRenderer(
        nerf_map.field,
        nerf_map.render_config,
        nerf_map.observed,
        closed_faces=nerf_map.closed_faces,
    )
    t = time.perf_counter()
    blocks = FastDepthRenderer(
        nerf_map.field,
        dataclasses.replace(nerf_map.render_config, storage="blocks"),
        nerf_map.observed,
        closed_faces=nerf_map.closed_faces,
    )
    snapshot_s = time.perf_counter() - t
    t = time.perf_counter()
    RenderBlocks.from_dense(dense._sdf_np, dense._skip_np)
    convert_s = time.perf_counter() - t
    if dense.backend != "c":
        raise SystemExit("the C kernel is not available: nothing to compare")
    rng = np.random.default_rng(0)
    centres = heldout_poses(scene, args.centres, seed=7, heights=robot_heights(scene))
    poses = {}
    for n in (1, 10, 100):
        poses[n] = [
            candidate_poses(np.r_[X[:3, 3], np.arctan2(X[1, 2], X[0, 2])], n, rng) for X in centres
        ]
    # Same numbers first: a faster wrong renderer is no result.
    for n, batches in poses.items():
        for X in batches:
            a, b = dense.render(X, cam, num_threads=1), blocks.render(X, cam, num_threads=1)
            if not (
                np.array_equal(a[0].numpy(), b[0].numpy())
                and np.array_equal(a[1].numpy(), b[1].numpy())
            ):
                raise SystemExit(f"blocks and dense images differ ({n} candidates)")
            if not np.array_equal(
                dense.render_min_depth(X, cam, num_threads=1),
                blocks.render_min_depth(X, cam, num_threads=1),
            ):
                raise SystemExit(f"blocks and dense minimum depths differ ({n} candidates)")
    load0 = os.getloadavg()[0]
    samples = {}
    for _ in range(args.rounds):
        for name, r in (("dense", dense), ("blocks", blocks)):
            for n, batches in poses.items():
                for what, fn in (("min_query", r.render_min_depth), ("images", r.render)):
                    key = (what, n, name)
                    samples.setdefault(key, [])
                    for X in batches:
                        samples[key] += _cpu_ms(lambda: fn(X, cam, num_threads=1), args.repeats)
    load1 = os.getloadavg()[0]
    rows = []
    for what in ("min_query", "images"):
        for n in poses:
            d = float(np.median(samples[(what, n, "dense")]))
            b = float(np.median(samples[(what, n, "blocks")]))
            rows.append(
                {"query": what, "candidates": n, "dense_ms": d, "blocks_ms": b, "ratio": b / d}
            )
    rb = blocks.blocks
    memory = {
        "dense_bytes": rb.dense_nbytes,
        "blocks_bytes": rb.nbytes,
        "sdf_pool_blocks": int(rb.sdf_pool.shape[0]),
        "skip_pool_blocks": int(rb.skip_pool.shape[0]),
        "sdf_table_blocks": int(rb.sdf_table.size),
        "skip_table_blocks": int(rb.skip_table.size),
    }
    result = {
        "map": args.map,
        "rows": rows,
        "memory": memory,
        "block_snapshot_s": snapshot_s,
        "block_convert_s": convert_s,
        "load": [load0, load1],
        "centres": args.centres,
        "rounds": args.rounds,
        "repeats": args.repeats,
    }
    print(f"{'query':>10} {'n':>4} {'dense ms':>9} {'blocks ms':>9} {'ratio':>6}")
    for r in rows:
        print(
            f"{r['query']:>10} {r['candidates']:>4} {r['dense_ms']:9.3f} "
            f"{r['blocks_ms']:9.3f} {r['ratio']:6.3f}"
        )
    print(
        f"storage: dense {memory['dense_bytes'] / 1e6:.2f} MB, blocks "
        f"{memory['blocks_bytes'] / 1e6:.2f} MB ({memory['sdf_pool_blocks']} SDF and "
        f"{memory['skip_pool_blocks']} skip pool blocks of {memory['sdf_table_blocks']}); "
        f"conversion {1e3 * convert_s:.1f} ms; load {load0:.2f} -> {load1:.2f}"
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
