"""Benchmarks of the NeRF map on this machine: NSPredict vs a NICE-style renderer, SLAM costs.

    python bench/bench_nerf.py [--map FILE] [--repeats R] [--out FILE]

NSPredict (the accelerated renderer behind NerfPredictor) and the naive NICE-SLAM-style
renderer (32 uniform + 16 importance samples per ray) render the SAME field, at the same
candidate poses, in the same run, at the CBF camera's 120x68; the table gives their median
times and the ratio, for whole images and for the per-image minimum depth the filter asks
for (`predict_min_depth`, branch and bound over pixel tiles, equal to the images' minimum),
and the whole images with the scalar kernel where the AVX2 one exists. Also: tracking ms per frame
and mapping ms per refinement iteration.
The load average is recorded because other processes on a shared 2-core machine change
the numbers.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nerfcbf_drake.assets import room1_map_path  # noqa: E402
from nerfcbf_drake.nerf import kernel  # noqa: E402
from nerfcbf_drake.nerf.accuracy import heldout_poses  # noqa: E402
from nerfcbf_drake.nerf.build import robot_heights  # noqa: E402
from nerfcbf_drake.nerf.checkpoint import load_map  # noqa: E402
from nerfcbf_drake.nerf.predictor import NerfPredictor  # noqa: E402
from nerfcbf_drake.nerf.train import FrameSet, MapTrainer, TrainConfig  # noqa: E402
from nerfcbf_drake.nerf.volume_render import render_depth_full, render_depth_nice  # noqa: E402
from nerfcbf_drake.scenes.scene import load_scene  # noqa: E402
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC  # noqa: E402
from nerfcbf_drake.sensing.drake_render import SceneRenderer  # noqa: E402
from nerfcbf_drake.slam.core import NerfSlamCore  # noqa: E402
from nerfcbf_drake.timing import sample_ms  # noqa: E402

DEFAULT_MAP = room1_map_path()
DT = 0.1  # seconds; one control period.


def _times(fn, repeats):
    return sample_ms(fn, repeats, warmup=True)


def candidate_poses(center, n, rng):
    """Poses one step after candidate actions u ~ N(0, I) (m/s, rad/s) from a planar pose."""
    u = rng.normal(size=(n, 3))
    p = np.tile(center, (n, 1))
    c, s = np.cos(center[3]), np.sin(center[3])
    p[:, 0] += DT * (c * u[:, 0] - s * u[:, 1])
    p[:, 1] += DT * (s * u[:, 0] + c * u[:, 1])
    p[:, 3] += DT * u[:, 2]
    return planar_poses_to_X_WC(p)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map", default=str(DEFAULT_MAP))
    parser.add_argument("--scene", default=None)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", default="out/bench_nerf.json")
    args = parser.parse_args(argv)
    scene = load_scene(args.scene)
    nerf_map = load_map(args.map, scene=scene)
    cam = cbf_camera_config()
    predictor = NerfPredictor(nerf_map, cam)
    rng = np.random.default_rng(0)
    X0 = heldout_poses(scene, 20, seed=7, heights=robot_heights(scene))[0]
    center = np.r_[X0[:3, 3], np.arctan2(X0[1, 2], X0[0, 2])]
    result = {
        "load_average_before": os.getloadavg(),
        "threads": torch.get_num_threads(),
        "renderer_backend": nerf_map.renderer.backend,
        "kernel": kernel.kernel_info(),
        "predict": {},
    }
    rows = []
    for n in (1, 10, 100):
        X = candidate_poses(center, n, rng)
        fast = _times(lambda: predictor.predict_depth(X), args.repeats)
        # What the filter asks for: each image's minimum depth (exactly the full images' one).
        query = _times(lambda: predictor.predict_min_depth(X), args.repeats)
        nice_repeats = max(1, args.repeats // (4 if n < 100 else 20))
        nice = _times(lambda: render_depth_nice(nerf_map.field, X, cam), nice_repeats)
        entry = {
            "nspredict_ms_median": float(np.median(fast)),
            "nspredict_ms_p90": float(np.percentile(fast, 90)),
            "min_depth_query_ms_median": float(np.median(query)),
            "min_depth_query_ms_p90": float(np.percentile(query, 90)),
            "nice_ms_median": float(np.median(nice)),
            "speedup": float(np.median(nice) / np.median(fast)),
            "query_speedup": float(np.median(nice) / np.median(query)),
        }
        if kernel.simd_available():
            # The baseline-ISA build on the same poses: what the AVX2 build buys.
            os.environ["NERFCBF_SCALAR_KERNEL"] = "1"
            try:
                scalar = _times(lambda: predictor.predict_depth(X), max(3, args.repeats // 2))
            finally:
                del os.environ["NERFCBF_SCALAR_KERNEL"]
            entry["scalar_kernel_ms_median"] = float(np.median(scalar))
        result["predict"][str(n)] = entry
        rows.append((n, entry))
    renderer = nerf_map.renderer
    if renderer.backend == "c":
        # Work per ray (skip jumps + marching steps, tile cone steps spread over the pixels).
        X = candidate_poses(center, 10, np.random.default_rng(1))
        steps = np.zeros((len(X), cam.width * cam.height), np.int32)
        kernel.render_depth(
            renderer._sdf_np,
            renderer._skip_np,
            renderer.march_settings(cam),
            X,
            renderer._rays(cam, "cpu").numpy(),
            1,
            steps=steps,
            image_shape=cam.shape,
            tile=renderer.config.tile,
            bundles=renderer._bundles(cam),
        )
        result["steps_per_ray_10_candidates"] = float(steps.mean())
        result["tile"] = renderer.config.tile
    # Reference full volume render (one view): how much the acceleration saves.
    result["full_render_1_view_ms"] = float(
        np.median(_times(lambda: render_depth_full(nerf_map.field, X0, cam), 1))
    )

    # Tracking and mapping on frames rendered by Drake along a short sweep.
    renderer = SceneRenderer(scene, cam)
    poses = np.stack([center + [0.02 * k, 0.0, 0.0, 0.05 * k] for k in range(12)])
    X_true = planar_poses_to_X_WC(poses)
    depth, color = renderer.render_depth(X_true), renderer.render_color(X_true)
    core = NerfSlamCore(nerf_map, cam)
    track = []
    for x, d, c in zip(X_true, depth, color):
        guess = x.copy()
        guess[:3, 3] += rng.normal(0, 0.01, 3)
        t = time.perf_counter()
        core.track(c, d, guess)
        track.append(time.perf_counter() - t)
    result["track_ms_median"] = 1e3 * float(np.median(track[1:]))
    frames = FrameSet(depth, color, X_true, cam)
    trainer = MapTrainer(nerf_map.field, TrainConfig(rays_per_batch=1024))
    mapping = _times(lambda: trainer.step(frames), max(3, args.repeats // 2))
    result["map_ms_per_iteration_1024_rays"] = float(np.median(mapping))
    commit = _times(nerf_map.commit, 3)
    result["map_commit_ms"] = float(np.median(commit))
    result["load_average_after"] = os.getloadavg()

    print(
        f"NSPredict at {cam.width}x{cam.height}, backend {result['renderer_backend']} "
        f"(kernel build: {result['kernel']['isa']}), {result['threads']} threads, "
        f"load avg {result['load_average_before'][0]:.1f}"
    )
    print(
        "images: whole depth images; min query: each image's minimum depth (what the CBF "
        "uses, equal to the images' minimum); scalar: images with the scalar kernel"
    )
    print(
        f"{'candidates':>10} {'images ms':>10} {'p90':>7} {'min query ms':>13} {'p90':>7} "
        f"{'scalar ms':>10} {'NICE-style ms':>14} {'speed-up':>9} {'query speed-up':>15}"
    )
    for n, e in rows:
        scalar = e.get("scalar_kernel_ms_median", float("nan"))
        print(
            f"{n:>10} {e['nspredict_ms_median']:>10.1f} {e['nspredict_ms_p90']:>7.1f} "
            f"{e['min_depth_query_ms_median']:>13.1f} {e['min_depth_query_ms_p90']:>7.1f} "
            f"{scalar:>10.1f} {e['nice_ms_median']:>14.1f} {e['speedup']:>8.1f}x "
            f"{e['query_speedup']:>14.1f}x"
        )
    if "steps_per_ray_10_candidates" in result:
        print(
            f"steps per ray (10 candidates, {result['tile']}x{result['tile']} tiles): "
            f"{result['steps_per_ray_10_candidates']:.1f}"
        )
    print(f"full volume render, 1 view: {result['full_render_1_view_ms']:.0f} ms")
    print(
        f"tracking: {result['track_ms_median']:.1f} ms/frame; mapping: "
        f"{result['map_ms_per_iteration_1024_rays']:.1f} ms/iteration (1024 rays); "
        f"commit (skip grid): {result['map_commit_ms']:.1f} ms"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
