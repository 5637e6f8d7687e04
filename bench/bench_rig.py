"""Benchmark: foresight over a camera rig vs the paper's single camera, in the same run.

    python bench/bench_rig.py [--repeats 30] [--predictor ground-truth|nerf|both] [--json F]

On the shipped Room1, 0.3 m from the wall the start pose faces, one barrier prediction
(`Barrier.predict`: the batched predictor call, the observation cap and the crossing check,
i.e. what the filter pays per candidate batch) for 10 and 100 candidate commands, with
  * `front`: the paper's `VisualBarrier` on one 120x68 camera (the baseline);
  * each multi-camera rig (`RigBarrier`: candidates x cameras in one predictor call).
Also the predictor call alone (10 candidates: `predict_min_depth` on 10 poses vs
`predict_min_range` on 10 x K poses, each camera searched on its own) and, for the rigs,
`group_call_10`: the call `RigBarrier.predict` makes (`predict_group_min`: a candidate's
cameras share one best-so-far, started from the observation cap), and `predict_{n}_unshared`:
the barrier as it was before that (every camera of every candidate predicted on its own, then
capped; the same h, bit for bit), the baseline of the shared bound in the same run. Medians
and 95th percentiles of wall-clock ms, and the median of this process's CPU time per call
(all threads; on a shared machine it moves less with the load than wall time); ratios are to
`front` with the same predictor and candidate count (the `_unshared` rows to `front`'s
`predict_{n}`). Prints the load average before and after.
"""

import argparse
import json
import os
import time

import numpy as np

from nerfcbf_drake.registry import PREDICTORS
from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.safety.barrier import OBSERVATION_SLACK, VisualBarrier
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.safety.rig_barrier import RigBarrier
from nerfcbf_drake.scenes.scene import default_start_pose, load_scene
from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
from nerfcbf_drake.sensing.rig import RIG_NAMES, make_rig
from nerfcbf_drake.timing import sample_ms


def timed(fn, repeats):
    samples = sample_ms(fn, repeats)
    cpu = np.empty(int(repeats))
    for i in range(len(cpu)):  # This process's CPU time (all threads): less load-sensitive.
        start = time.process_time()
        fn()
        cpu[i] = 1e3 * (time.process_time() - start)
    return {
        "median_ms": float(np.median(samples)),
        "p95_ms": float(np.percentile(samples, 95)),
        "cpu_median_ms": float(np.median(cpu)),
    }


def unshared_predict(barrier, state, next_states, depth_now):
    """`RigBarrier.predict` before the shared bound: N x K separate minima, capped, crossing
    check (tests/test_rig_foresight.py checks it gives the same h)."""
    mins = np.minimum(
        barrier.predict_minima(next_states),
        barrier.observed_bound(depth_now, state, next_states) + OBSERVATION_SLACK,
    )
    h = barrier._h(mins.min(axis=1), next_states)
    return np.where(barrier.crosses_observed_surface(depth_now, state, next_states), np.inf, h)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--predictor", choices=("ground-truth", "nerf", "both"), default="both")
    p.add_argument("--json")
    args = p.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.1f}")

    scene = load_scene(None)
    model = make_model("single")
    config = CbfConfig()
    start = np.asarray(default_start_pose(scene), dtype=float)
    truth = PREDICTORS.create("ground-truth", scene, make_rig("front").camera)
    centre = truth.predict_depth(planar_poses_to_X_WC(start[None]))[0]
    wall = float(centre[centre.shape[0] // 2, centre.shape[1] // 2])
    state = start + np.array([np.cos(start[3]), np.sin(start[3]), 0.0, 0.0]) * (wall - 0.3)
    rng = np.random.default_rng(0)
    commands = {n: model.clip_command(rng.normal(0.0, 1.0, (n, 3))) for n in (10, 100)}

    nerf_map = None
    predictors = ("ground-truth", "nerf") if args.predictor == "both" else (args.predictor,)
    results = {}
    for predictor_name in predictors:
        if predictor_name == "nerf" and nerf_map is None:
            from nerfcbf_drake.sim.diagram import load_nerf_map

            nerf_map = load_nerf_map(scene)
        rows = {}
        for rig_name in RIG_NAMES:
            rig = make_rig(rig_name)
            predictor = PREDICTORS.create(predictor_name, scene, rig.camera, nerf_map)
            if rig_name == "front":
                barrier = VisualBarrier(model, predictor, config)
                depth_now = predictor.predict_depth(planar_poses_to_X_WC(state[None]))[0]
            else:
                barrier = RigBarrier(model, predictor, config, rig)
                depth_now = predictor.predict_depth(rig.X_WC(state[None])[0])
            row = {}

            def cold(fn):
                # Each call pays what the first batch of a step pays: the rig barrier computes
                # its per-image terms once per image and state, and would reuse them here.
                def call():
                    if rig_name != "front":
                        barrier._terms_key = None
                    return fn()

                return call

            for n, u in commands.items():
                nxt = model.step(state, u, 0.1)
                barrier.predict(state, nxt, depth_now)  # Warm up.
                row[f"predict_{n}"] = timed(
                    cold(lambda: barrier.predict(state, nxt, depth_now)), args.repeats
                )
                if rig_name != "front":
                    row[f"predict_{n}_unshared"] = timed(
                        cold(lambda: unshared_predict(barrier, state, nxt, depth_now)), args.repeats
                    )
            nxt = model.step(state, commands[10], 0.1)
            if rig_name == "front":
                X = planar_poses_to_X_WC(model.planar_pose(nxt))
                call = lambda: predictor.predict_min_depth(X)  # noqa: E731
            else:
                X = rig.X_WC(model.planar_pose(nxt)).reshape(-1, 4, 4)
                call = lambda: predictor.predict_min_range(X)  # noqa: E731
            row["predictor_call_10"] = timed(call, args.repeats)
            if rig_name != "front":
                upper = (barrier.observed_bound(depth_now, state, nxt) + OBSERVATION_SLACK).min(
                    axis=1
                )
                row["group_call_10"] = timed(
                    lambda: predictor.predict_group_min(X, len(rig), True, upper), args.repeats
                )
            rows[rig_name] = row
        for row in rows.values():
            for key, value in row.items():
                base = {"group_call_10": "predictor_call_10"}.get(key, key.replace("_unshared", ""))
                value["ratio_to_front"] = value["median_ms"] / rows["front"][base]["median_ms"]
                value["cpu_ratio_to_front"] = (
                    value["cpu_median_ms"] / rows["front"][base]["cpu_median_ms"]
                )
        results[predictor_name] = rows
        for rig_name, row in rows.items():
            print(
                f"{predictor_name:12s} {rig_name:10s} "
                + "  ".join(
                    f"{k} {v['median_ms']:7.1f} ms (p95 {v['p95_ms']:6.1f}, "
                    f"x{v['ratio_to_front']:.2f};"
                    f" cpu {v['cpu_median_ms']:.1f} ms, x{v['cpu_ratio_to_front']:.2f})"
                    for k, v in row.items()
                ),
                flush=True,
            )
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
