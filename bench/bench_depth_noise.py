"""Benchmark: the cost of the simulated depth sensor per 120x68 frame.

    python bench/bench_depth_noise.py [--repeats 300] [--json out.json]

Cases, on the true depth image of the shipped Room1 at the scene's start pose (walls, floor
and furniture edges, so the edge model has work to do):
  * `d435` and `kinect-v1`: `DepthNoise.corrupt` (axial noise, lateral jitter, edge holes and
    flying pixels, dropouts, range);
  * the filter's pixel rules: `DepthPixelRules.interpret` + `remember` (one frame);
and, as the same-run baseline, one bare Drake depth render of the same camera. Times are
medians and 95th percentiles of wall-clock milliseconds; ratios are to the bare render.
"""

import argparse
import json

import numpy as np

from nerfcbf_drake.safety.predictors import GroundTruthPredictor
from nerfcbf_drake.scenes.scene import default_start_pose, load_scene
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.depth_noise import DepthNoise, DepthNoiseConfig
from nerfcbf_drake.sensing.depth_validity import DepthPixelRules, near_depth
from nerfcbf_drake.timing import sample_ms


def timed(fn, repeats):
    samples = sample_ms(fn, repeats, warmup=True)
    return float(np.median(samples)), float(np.percentile(samples, 95))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--repeats", type=int, default=300)
    p.add_argument("--json")
    args = p.parse_args()

    scene = load_scene()
    camera = cbf_camera_config()
    predictor = GroundTruthPredictor(scene, camera)
    start = np.asarray(default_start_pose(scene), dtype=float)
    rng = np.random.default_rng(0)

    def render():  # A new pose each call (defeats render caching).
        pose = start + np.array([1e-3, 1e-3, 0.0, 1e-3]) * rng.uniform(-1, 1, 4)
        return predictor.predict_depth(planar_poses_to_X_WC(pose[None]))[0]

    image = render()
    results = {"bare_render": timed(render, args.repeats)}
    for preset in ("d435", "kinect-v1"):
        noise = DepthNoise(DepthNoiseConfig(preset=preset), camera)
        results[preset] = timed(lambda: noise.corrupt(image, rng), args.repeats)
    d435 = DepthNoise(DepthNoiseConfig(preset="d435"), camera)
    frame = d435.corrupt(image, rng)
    rules = DepthPixelRules(
        camera.shape, d435.min_range, near_depth(d435.min_range, 0.1, 0.5, 0.05)
    )

    def pixel_rules():
        rules.interpret(frame)
        rules.remember(frame)

    results["pixel_rules"] = timed(pixel_rules, args.repeats)
    base = results["bare_render"][0]
    report = {
        name: {"median_ms": m, "p95_ms": p95, "ratio_to_render": m / base}
        for name, (m, p95) in results.items()
    }
    for name, row in report.items():
        print(
            f"{name:12s} median {row['median_ms']:.3f} ms  p95 {row['p95_ms']:.3f} ms  "
            f"x{row['ratio_to_render']:.2f} of a bare render"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
