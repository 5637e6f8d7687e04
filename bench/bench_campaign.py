"""Benchmark: campaign throughput with 1 and 2 Ray workers, and the warm workers' per-episode
overhead against the uncached episode, all in the same run on identical episode sets.

    PYTHONPATH=. python bench/bench_campaign.py [--episodes 16] [--episode-seconds 3] [--json F]

Runs the same small ground-truth campaign (Room1, single and double integrator, every family)
five times, each into a fresh directory and each on its own private Ray, in the order

    before x1, warm x1, warm x2, warm x1, before x1

where `warm` is the campaign as it runs (`runner.run_spec`: each scene's meshes loaded once
per worker, `runner.SceneCache`) and `before` runs every episode as it ran before the warm
workers (`run_episode` without the render engine: the station and the ground-truth predictor
each load the room's meshes anew). For each run: its wall time (Ray start-up, actor warm-up,
all episodes), the steady episode rate (episodes per minute between the first and the last
finished episode), and the per-episode overhead (episode wall time minus its simulation's wall
time: the start-pose check, the build, the scoring), median and quartiles. Ratios compare the
2-worker rate with the mean of the two warm 1-worker runs around it, and the warm overhead
with the before overhead (means of the bracketing runs), which cancels slow drift of a shared
machine's load. The load average (1 min) is printed before and after every run.
"""

import argparse
import json
import os
import tempfile
import time

import numpy as np

from nerfcbf_drake.campaign.config import CampaignConfig
from nerfcbf_drake.campaign.results import read_results
from nerfcbf_drake.campaign.runner import run_campaign


def uncached_episode(config, spec, scenes):
    """An episode as before the warm workers: the scene stays loaded, its meshes do not."""
    import time as _time

    from nerfcbf_drake.campaign.generator import teleop_config
    from nerfcbf_drake.campaign.results import episode_row
    from nerfcbf_drake.sim.episode import run_episode

    start = _time.perf_counter()
    metrics, systems = run_episode(teleop_config(config, spec), scene=scenes.scene(spec.scene))
    return episode_row(
        spec, config.controller, metrics, systems.logger.table(), _time.perf_counter() - start
    )


def one(mode, workers, episodes, seconds, root):
    config = CampaignConfig(
        episodes=episodes,
        episode_seconds=seconds,
        workers=workers,
        robots=["single", "double"],
        predictors=["ground-truth"],
        out=os.path.join(root, f"{mode}{workers}_{time.time_ns()}"),
    ).validate()
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    run_campaign(config, progress=False, episode_fn=uncached_episode if mode == "before" else None)
    wall = time.perf_counter() - start
    rows = read_results(config.out).to_pylist()
    ok = [r for r in rows if r["status"] == "ok"]
    done = np.sort([r["finished_at"] for r in ok])
    rate = 60.0 * (len(done) - 1) / (done[-1] - done[0]) if len(done) > 1 else float("nan")
    overhead = np.array([r["wall_seconds"] - r["sim_wall_seconds"] for r in ok])
    sim = np.array([r["sim_wall_seconds"] for r in ok])
    return {
        "mode": mode,
        "workers": workers,
        "episodes": len(rows),
        "ok": len(ok),
        "wall_s": wall,
        "episodes_per_min_steady": rate,
        "episodes_per_min_total": 60.0 * len(ok) / wall,
        "overhead_s_median": float(np.median(overhead)),
        "overhead_s_quartiles": [float(np.percentile(overhead, q)) for q in (25, 75)],
        "sim_wall_s_median": float(np.median(sim)),
        "load_before": load_before,
        "load_after": os.getloadavg()[0],
        "rows": {
            r["episode_id"]: {
                k: r[k] for k in ("collided", "min_true_clearance_m", "mean_intervention", "steps")
            }
            for r in ok
        },
        # Episodes with a filter step over 2 s (the filter's default wall-clock budget,
        # past which it brakes): their rows depend on the load.
        "over_budget": sorted(r["episode_id"] for r in ok if r["step_ms_max"] > 2000.0),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--episode-seconds", type=float, default=3.0)
    p.add_argument("--json")
    args = p.parse_args()
    plan = [("before", 1), ("warm", 1), ("warm", 2), ("warm", 1), ("before", 1)]
    with tempfile.TemporaryDirectory() as root:
        runs = []
        for mode, workers in plan:
            runs.append(one(mode, workers, args.episodes, args.episode_seconds, root))
            r = runs[-1]
            print(
                f"{r['mode']:6s} x{r['workers']}: {r['ok']}/{r['episodes']} ok in "
                f"{r['wall_s']:.1f} s; {r['episodes_per_min_steady']:.1f} episodes/min "
                f"steady, {r['episodes_per_min_total']:.1f} with start-up; overhead median "
                f"{r['overhead_s_median']:.3f} s (quartiles "
                f"{r['overhead_s_quartiles'][0]:.3f}-{r['overhead_s_quartiles'][1]:.3f}), "
                f"simulation {r['sim_wall_s_median']:.2f} s; load {r['load_before']:.1f} -> "
                f"{r['load_after']:.1f}; episodes with a step over 2 s: "
                f"{r['over_budget']}",
                flush=True,
            )
    before = [r for r in runs if r["mode"] == "before"]
    warm1 = [r for r in runs if r["mode"] == "warm" and r["workers"] == 1]
    (warm2,) = [r for r in runs if r["workers"] == 2]
    same = all(r["rows"] == runs[0]["rows"] for r in runs)
    differ = sorted({i for r in runs for i in r["rows"] if r["rows"][i] != runs[0]["rows"][i]})
    ratio = warm2["episodes_per_min_steady"] / np.mean(
        [r["episodes_per_min_steady"] for r in warm1]
    )
    overhead_before = np.mean([r["overhead_s_median"] for r in before])
    overhead_warm = np.mean([r["overhead_s_median"] for r in warm1])
    rate_ratio = np.mean([r["episodes_per_min_steady"] for r in warm1]) / np.mean(
        [r["episodes_per_min_steady"] for r in before]
    )
    print(f"2 workers / 1 worker (steady rate, warm): {ratio:.2f}x")
    print(
        f"per-episode overhead, 1 worker: before {overhead_before:.3f} s, warm "
        f"{overhead_warm:.3f} s ({overhead_before / overhead_warm:.1f}x less); steady rate "
        f"warm / before {rate_ratio:.2f}x"
    )
    print(
        f"every run gave the same rows (collided, min clearance, mean intervention, steps): "
        f"{same}; episodes that differ between runs: {differ}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "runs": runs,
                    "ratio_2_over_1": ratio,
                    "overhead_before_s": overhead_before,
                    "overhead_warm_s": overhead_warm,
                    "same_rows": same,
                },
                f,
                indent=2,
                default=str,
            )


if __name__ == "__main__":
    main()
