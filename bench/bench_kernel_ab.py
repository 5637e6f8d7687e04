"""A/B of the NeRF predictor between two checkouts, interleaved on one machine.

    python bench/bench_kernel_ab.py OLD_CHECKOUT NEW_CHECKOUT [--rounds R] [--repeats N]

The rows of bench_nerf.py that the render kernel decides (NSPredict whole images and the
per-image minimum-depth query, 1 / 10 / 100 candidates, the shipped Room1 map, the CBF
camera), timed in alternating child processes, one checkout after the other, `rounds` times,
so that both see the same load on a shared machine. Each child imports `nerfcbf_drake` from
its own checkout (which must have its kernel: built in place, or compiled on first use by
older checkouts). Reports per row the median over all samples of each checkout, the ratio
new / old (below 1: the new one is faster) and the load average over the run, for two
measures: the wall time of the predictor as the filter runs it (torch's thread count), and
the CPU time of the calling thread with one render thread (the kernel then runs in that
thread). On a loaded machine the wall time mostly measures the wait for a core; the CPU
time measures the work.
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

CHILD = r"""
import json, sys, time
import numpy as np
import nerfcbf_drake
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.nerf.build import robot_heights
from nerfcbf_drake.nerf.checkpoint import load_map
from nerfcbf_drake.nerf.accuracy import heldout_poses
from nerfcbf_drake.nerf.predictor import NerfPredictor
from nerfcbf_drake.scenes.scene import load_scene

root, repeats = sys.argv[1], int(sys.argv[2])
assert nerfcbf_drake.__file__.startswith(root), nerfcbf_drake.__file__
scene = load_scene(None)
nerf_map = load_map(root + "/models/room1/room1_map.pt", scene=scene)
cam = cbf_camera_config()
predictor = NerfPredictor(nerf_map, cam)
serial = NerfPredictor(nerf_map, cam, num_threads=1)
X0 = heldout_poses(scene, 20, seed=7, heights=robot_heights(scene))[0]
center = np.r_[X0[:3, 3], np.arctan2(X0[1, 2], X0[0, 2])]
rng = np.random.default_rng(0)
out = {"backend": nerf_map.renderer.backend}
for n in (1, 10, 100):
    u = rng.normal(size=(n, 3))  # bench_nerf.candidate_poses
    p = np.tile(center, (n, 1))
    c, s = np.cos(center[3]), np.sin(center[3])
    p[:, 0] += 0.1 * (c * u[:, 0] - s * u[:, 1])
    p[:, 1] += 0.1 * (s * u[:, 0] + c * u[:, 1])
    p[:, 3] += 0.1 * u[:, 2]
    X = planar_poses_to_X_WC(p)
    for name, fn, fn1 in (("images", predictor.predict_depth, serial.predict_depth),
                          ("min_query", predictor.predict_min_depth, serial.predict_min_depth)):
        fn(X), fn1(X)  # warm-up
        wall, cpu = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(X)
            wall.append(1e3 * (time.perf_counter() - t0))
            c0 = time.thread_time()
            fn1(X)
            cpu.append(1e3 * (time.thread_time() - c0))
        out[f"{name}_{n}"] = wall
        out[f"{name}_{n}_cpu"] = cpu
print("RESULT " + json.dumps(out))
"""


def _run(checkout, repeats):
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(checkout), str(repeats)],
        cwd=checkout,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    line = [s for s in out.stdout.splitlines() if s.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", default="out/bench_kernel_ab.json")
    args = parser.parse_args(argv)
    old, new = args.old.resolve(), args.new.resolve()
    samples = {"old": {}, "new": {}}
    loads = [os.getloadavg()]
    for r in range(args.rounds):
        for label, checkout in (
            (("old", old), ("new", new)) if r % 2 == 0 else (("new", new), ("old", old))
        ):
            result = _run(checkout, args.repeats)
            if result.pop("backend") != "c":
                sys.exit(f"{checkout}: the predictor did not use the C kernel")
            for k, v in result.items():
                samples[label].setdefault(k, []).extend(v)
            loads.append(os.getloadavg())
    rows = {}
    print(
        f"{'row':>14} {'wall: old ms':>12} {'new ms':>8} {'new/old':>8}   "
        f"{'1-thread CPU: old ms':>20} {'new ms':>8} {'new/old':>8}"
    )
    for k in [k for k in samples["old"] if not k.endswith("_cpu")]:
        o, n = np.median(samples["old"][k]), np.median(samples["new"][k])
        oc, nc = np.median(samples["old"][k + "_cpu"]), np.median(samples["new"][k + "_cpu"])
        rows[k] = {
            "old_ms_median": float(o),
            "new_ms_median": float(n),
            "ratio_new_over_old": float(n / o),
            "old_cpu_ms_median": float(oc),
            "new_cpu_ms_median": float(nc),
            "cpu_ratio_new_over_old": float(nc / oc),
            "samples": len(samples["old"][k]),
        }
        print(
            f"{k:>14} {o:>12.1f} {n:>8.1f} {n / o:>8.3f}   {oc:>20.1f} {nc:>8.1f} {nc / oc:>8.3f}"
        )
    one_minute = [load[0] for load in loads]
    print(f"load average (1 min) over the run: {min(one_minute):.1f} to {max(one_minute):.1f}")
    result = {
        "old": str(old),
        "new": str(new),
        "rounds": args.rounds,
        "rows": rows,
        "load_averages": loads,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
