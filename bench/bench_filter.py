"""Benchmark: one control step of the visual CBF filter with ground-truth foresight.

    python bench/bench_filter.py [--repeats 200] [--scene PATH] [--json out.json]

Cases, on the shipped Room1 at the scene's start pose:
  * nominal safe: 2.5 m from the wall, the nominal is certified with one predicted image;
  * 10-candidate batch: 0.2 m from the wall at 1 m/s, the nominal fails and one batch of 10
    candidates is rendered (11 predicted images);
and, as the same-run baseline, one bare Drake depth render at 120x68. Times are medians and
95th percentiles of wall-clock milliseconds; ratios are to the bare render.
"""

import argparse
import json
import time

import numpy as np

from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.safety.cbf import CbfConfig, VisualCbf
from nerfcbf_drake.safety.predictors import GroundTruthPredictor
from nerfcbf_drake.scenes.scene import default_start_pose, load_scene
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.timing import sample_ms


def timed(fn, repeats):
    samples = sample_ms(fn, repeats)
    return float(np.median(samples)), float(np.percentile(samples, 95))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--scene")
    p.add_argument("--json")
    args = p.parse_args()

    scene = load_scene(args.scene)
    camera = cbf_camera_config()
    predictor = GroundTruthPredictor(scene, camera)
    model = make_model("single")
    cbf = VisualCbf(model, predictor, CbfConfig())
    start = np.asarray(default_start_pose(scene), dtype=float)
    heading = np.array([np.cos(start[3]), np.sin(start[3]), 0.0, 0.0])
    # Distance to the wall straight ahead (the image centre; the floor is nearer at the bottom).
    centre = predictor.predict_depth(planar_poses_to_X_WC(start[None]))[0][
        camera.height // 2, camera.width // 2
    ]
    wall_distance = float(centre)
    near = start + heading * (wall_distance - 0.2)
    u0 = np.array([1.0, 0.0, 0.0])
    rng = np.random.default_rng(0)

    def jitter(state):  # A new pose each call, as in a moving robot (defeats render caching).
        return state + np.array([1e-3, 1e-3, 0.0, 1e-3]) * rng.uniform(-1, 1, 4)

    def bare_render():
        predictor.predict_depth(planar_poses_to_X_WC(jitter(start)[None]))

    def step(state):
        s = jitter(state)
        depth = predictor.predict_depth(planar_poses_to_X_WC(s[None]))[0]
        t0 = time.perf_counter()
        result = cbf.solve(depth, u0, s)
        return result, 1e3 * (time.perf_counter() - t0)

    for _ in range(20):  # Warm up the renderer.
        bare_render()
    render_ms = timed(bare_render, args.repeats)
    results = {}
    for name, state, expected in (("nominal_safe", start, 1), ("batch_10", near, 11)):
        samples, candidates = [], []
        for _ in range(args.repeats):
            r, ms = step(state)
            samples.append(ms)
            candidates.append(r.candidates)
        if np.median(candidates) != expected:
            raise RuntimeError(
                f"{name}: expected {expected} predicted images per step, "
                f"got median {np.median(candidates)}"
            )
        results[name] = {
            "median_ms": float(np.median(samples)),
            "p95_ms": float(np.percentile(samples, 95)),
            "predicted_images": int(np.median(candidates)),
        }
    results["bare_render_120x68"] = {"median_ms": render_ms[0], "p95_ms": render_ms[1]}
    results["scene"] = scene.name
    results["triangles"] = int(len(scene.triangles))
    print(f"{'case':<22}{'median ms':>12}{'p95 ms':>10}{'x render':>10}")
    for name in ("bare_render_120x68", "nominal_safe", "batch_10"):
        r = results[name]
        print(
            f"{name:<22}{r['median_ms']:>12.2f}{r['p95_ms']:>10.2f}"
            f"{r['median_ms'] / render_ms[0]:>10.1f}"
        )
    print("paper (RTX 3090, NICE-SLAM): nominal safe 10 ms, 10-candidate batch 95 ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
