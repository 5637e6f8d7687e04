"""Benchmark: one NeRF campaign episode with live SLAM, the old map path against the new one.

    python bench/bench_slam_step.py [--episode 1] [--seconds 5] [--rounds 1] [--json out.json]

Runs the same campaign episode (Room1, single integrator, family `any`, NeRF foresight, inline
mapping as campaigns map, default rig ring4-tall; episode `--episode` of the default
generator) through `episode.run_episode`, alternating

  * old: the map path as it was before: a frame is stale when >= 40 pixels disagree anywhere
    (edge seams included) and every stale frame is forced to be a keyframe; every commit
    rebuilds the skip grid; every keyframe marks its observed space with a second fusion;
  * new: the library as it is: stale regions (`slam.health.stale_region`), a stale view
    keyframed again only when its region grows, the skip grid updated over what changed
    (`depth_renderer.update_skip_grid`), the observed grid read off the keyframe's fusion.

(old is the new code with those three pieces patched back, so both run in the same process on
the same warm scene; one untimed warm-up episode runs first.) Reported per run: wall time of
the episode (`run_episode`: build, simulate, score), keyframes, commits, and per control step
the median / max of the SLAM update (tracking, staleness, fusion and, inline, the mapping step)
and of the filter step (`compute_ms`), and the total time in mapping steps and commits. The
load average before and after is printed: compare runs of the same invocation only.
"""

import argparse
import contextlib
import json
import os
import tempfile
import time

import numpy as np

from nerfcbf_drake.campaign.config import CampaignConfig
from nerfcbf_drake.campaign.generator import EpisodeGenerator, teleop_config
from nerfcbf_drake.nerf import map as nerf_map_module
from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer
from nerfcbf_drake.scenes.scene import load_scene
from nerfcbf_drake.sim.episode import run_episode
from nerfcbf_drake.slam import system as slam_system
from nerfcbf_drake.slam.core import NerfSlamCore


@contextlib.contextmanager
def patched(obj, name, value):
    had = name in vars(obj)
    old = vars(obj).get(name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        if had:
            setattr(obj, name, old)
        else:
            delattr(obj, name)


def _full_commit(self):
    renderer = FastDepthRenderer(self.field, self.render_config, self.observed)
    with self.lock:
        self._renderer = renderer
        self.version += 1


@contextlib.contextmanager
def old_path():
    with contextlib.ExitStack() as stack:
        stack.enter_context(patched(slam_system, "stale_region", lambda differ, config: differ))
        stack.enter_context(
            patched(slam_system.NerfSlam, "_stale_view_is_new", lambda self, n_stale: True)
        )
        stack.enter_context(patched(nerf_map_module.NerfMap, "commit", _full_commit))
        stack.enter_context(
            patched(
                NerfSlamCore,
                "_weights_cover_observed",
                property(lambda self: False, lambda self, value: None),
            )
        )
        yield


class Timers:
    """Wall time of every `map_step` and `commit` while installed."""

    def __init__(self):
        self.map_step, self.commit = [], []

    @contextlib.contextmanager
    def installed(self):
        step, commit = NerfSlamCore.map_step, nerf_map_module.NerfMap.commit

        def timed_step(core, *args, **kwargs):
            start = time.perf_counter()
            try:
                return step(core, *args, **kwargs)
            finally:
                self.map_step.append(time.perf_counter() - start)

        def timed_commit(m):
            start = time.perf_counter()
            try:
                return commit(m)
            finally:
                self.commit.append(time.perf_counter() - start)

        with (
            patched(NerfSlamCore, "map_step", timed_step),
            patched(nerf_map_module.NerfMap, "commit", timed_commit),
        ):
            yield


def one(path, config, spec, scene):
    timers = Timers()
    with contextlib.ExitStack() as stack:
        if path == "old":
            stack.enter_context(old_path())
        stack.enter_context(timers.installed())
        start = time.perf_counter()
        metrics, systems = run_episode(teleop_config(config, spec), scene=scene)
        wall = time.perf_counter() - start
    slam = systems.slam
    step_ms = np.asarray(systems.logger.table()["compute_ms"], float)
    update_ms = np.asarray(slam.update_ms, float)
    stale = np.asarray([row[8] for row in slam.health_rows], float)
    return {
        "path": path,
        "wall_s": wall,
        "steps": len(step_ms),
        "keyframes": slam.core.keyframe_count,
        "commits": len(timers.commit),
        "stale_frames": int(np.sum(stale >= slam.staleness.min_pixels)),
        "slam_update_ms_median": float(np.median(update_ms)),
        "slam_update_ms_max": float(np.max(update_ms)),
        "filter_step_ms_median": float(np.median(step_ms)),
        "filter_step_ms_max": float(np.max(step_ms)),
        "map_steps_s": float(np.sum(timers.map_step)),
        "commits_s": float(np.sum(timers.commit)),
        "commit_ms_median": float(1e3 * np.median(timers.commit))
        if timers.commit
        else float("nan"),
        "collided": bool(metrics["collided"]),
        "min_true_depth_m": float(metrics.get("min_true_depth_m", float("nan"))),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--episode", type=int, default=1)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--rounds", type=int, default=1, help="old/new pairs")
    p.add_argument("--json")
    args = p.parse_args()
    config = CampaignConfig(
        predictors=["nerf"],
        robots=["single"],
        families=["any"],
        episodes=args.episode + 1,
        episode_seconds=args.seconds,
        workers=0,
        out=tempfile.gettempdir(),
    ).validate()
    spec = EpisodeGenerator(config).spec(args.episode)
    scene = load_scene(spec.scene or None)
    load_before = os.getloadavg()
    one("new", config, spec, scene)  # Warm-up: imports, map load, kernel caches.
    runs = []
    for _ in range(args.rounds):
        runs += [one("old", config, spec, scene), one("new", config, spec, scene)]
    load_after = os.getloadavg()
    for r in runs:
        print(
            f"{r['path']}: episode {r['wall_s']:.2f} s wall for {r['steps']} steps "
            f"({args.seconds:g} s simulated); {r['keyframes']} keyframes, {r['commits']} "
            f"commits ({r['commit_ms_median']:.0f} ms median), {r['stale_frames']} stale "
            f"frames; SLAM update median {r['slam_update_ms_median']:.0f} ms (max "
            f"{r['slam_update_ms_max']:.0f}), filter step median "
            f"{r['filter_step_ms_median']:.0f} ms (max {r['filter_step_ms_max']:.0f}); "
            f"mapping steps {r['map_steps_s']:.2f} s, commits {r['commits_s']:.2f} s"
        )
    old = np.mean([r["wall_s"] for r in runs if r["path"] == "old"])
    new = np.mean([r["wall_s"] for r in runs if r["path"] == "new"])
    print(f"episode wall time old / new: {old:.2f} / {new:.2f} s = {old / new:.2f}x")
    print(f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "runs": runs,
                    "load_before": load_before,
                    "load_after": load_after,
                    "episode": args.episode,
                    "seconds": args.seconds,
                },
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
