"""Evaluation campaign: many randomized episodes, scored by ground truth, with a safety report.

    python -m diagrams.campaign --quick --out /tmp/cq          # a couple of minutes
    python -m diagrams.campaign --episodes 2100 --predictor ground-truth --out out/campaign
    python -m diagrams.campaign --address 127.0.0.1:6379 ...   # on a running Ray cluster
    python -m diagrams.campaign --suite full --out out/full    # a suite: its parts in turn
    python -m diagrams.campaign --compare out/a out/b          # same rows, timings aside?

Writes OUT/results.parquet (one row per episode, schema in docs/campaigns.md), OUT/REPORT.md
and figures. Rerunning with the same --out resumes: finished episodes are skipped, failed
ones run again. `--config FILE` reads a YAML `CampaignConfig` (nerfcbf_drake/campaign/
config.py); flags given on the command line override it, and --quick's presets.

`--suite NAME_OR_FILE` runs a suite (nerfcbf_drake/campaign/suite.py; shipped: full, paper, trust)
into OUT/<part>/ with OUT/REPORT.md over all parts; only --out, --workers, --address,
--quick (one short episode per cell of each part), --no-progress and --html-replays apply.
`--compare A B` compares two campaign (or suite) directories episode by episode, timings
aside, and exits 1 if any row differs.
"""

import argparse
import logging
import shlex
import sys
import time
from pathlib import Path

from nerfcbf_drake.cache import check_writable
from nerfcbf_drake.campaign.config import EXTRA_FAMILIES, FAMILIES, load_campaign_config
from nerfcbf_drake.campaign.runner import check_settings
from nerfcbf_drake.campaign.suite import shipped_suites
from nerfcbf_drake.config import MAP_STORAGES, TeleopConfig
from nerfcbf_drake.errors import cli_main, interrupt_exit_code, interrupt_signal
from nerfcbf_drake.registry import CONTROLLERS, MAPPING_MODES, PREDICTORS, RIGS
from nerfcbf_drake.robots.dynamics import MODELS
from nerfcbf_drake.scenes.scene import UP_AXES
from nerfcbf_drake.sensing.depth_noise import PRESETS

# --quick: every family and plant once with ground truth, 3 s episodes.
QUICK = {
    "episodes": 21,
    "episode_seconds": 3.0,
    "predictors": ["ground-truth"],
    "dynamics": ["single", "double", "dubins"],
    "families": list(FAMILIES),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n", 2)[2],
    )
    p.add_argument("--config", help="YAML file with a CampaignConfig")
    p.add_argument(
        "--suite",
        metavar="NAME_OR_FILE",
        help=f"run a campaign suite (shipped: {', '.join(shipped_suites())}; or a suite YAML file)",
    )
    p.add_argument(
        "--compare",
        nargs=2,
        metavar=("A", "B"),
        help="compare two campaign or suite directories (timings aside)",
    )
    p.add_argument(
        "--common-only",
        action="store_true",
        help="with --compare: only the episodes both hold (episode i is the same "
        "in a campaign of fewer episodes)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"small preset: {QUICK['episodes']} ground-truth episodes of "
        f"{QUICK['episode_seconds']:g} s (every family and plant)",
    )
    p.add_argument(
        "--scene",
        action="append",
        dest="scenes",
        metavar="PATH",
        help="scene file or shipped scene name (room1, multiroom, corridor_poles, "
        "office; repeatable; default: Room1)",
    )
    p.add_argument(
        "--scene-up",
        dest="scene_up",
        choices=UP_AXES,
        help="the scene files' up axis; y rotates y-up files into z-up (default: z; "
        "applies to every --scene)",
    )
    p.add_argument(
        "--scan-radius",
        dest="scan_radius",
        type=float,
        metavar="M",
        help="meters from the start a map build explores for a scene with no map "
        "yet (predictor nerf; default 0: the scene's diagonal, at most 15 m)",
    )
    p.add_argument("--episodes", type=int, help="episodes in total, dealt over the cells")
    p.add_argument("--dynamics", action="append", choices=sorted(MODELS), help="repeatable")
    p.add_argument(
        "--predictor",
        action="append",
        dest="predictors",
        choices=PREDICTORS.names,
        help="repeatable; " + PREDICTORS.help_text(),
    )
    p.add_argument(
        "--families",
        action="append",
        choices=FAMILIES + EXTRA_FAMILIES,
        metavar="FAMILY",
        help=f"nominal family (repeatable): {', '.join(FAMILIES)}"
        f" (default: all), or {', '.join(EXTRA_FAMILIES)}",
    )
    p.add_argument("--controller", choices=CONTROLLERS.names, help=CONTROLLERS.help_text())
    p.add_argument("--seed", type=int)
    p.add_argument("--out", help="campaign directory (resumed if it exists)")
    p.add_argument("--address", help="Ray cluster address (default: a private local Ray)")
    p.add_argument("--workers", type=int, help="parallel episodes (0: in this process)")
    p.add_argument(
        "--worker-episodes",
        dest="worker_episodes",
        type=int,
        help="episodes a Ray worker runs before a fresh process replaces it (default 50; 0: never)",
    )
    p.add_argument(
        "--worker-memory-mb",
        dest="worker_memory_mb",
        type=float,
        help="replace a Ray worker whose resident memory exceeds this after an "
        "episode (default 3000; 0: no limit)",
    )
    p.add_argument("--episode-seconds", dest="episode_seconds", type=float)
    p.add_argument(
        "--timeout",
        dest="timeout_s",
        type=float,
        help="wall seconds before an episode counts as failed",
    )
    p.add_argument(
        "--start-margin", dest="start_margin", type=float, help="true clearance of a start pose, m"
    )
    p.add_argument(
        "--start-radius",
        dest="start_radius",
        type=float,
        help="start poses within this distance of the scene's default start, m "
        "(default 0: anywhere in its reachable free space)",
    )
    p.add_argument("--speed", type=float, help="top nominal speed of the scripts, m/s")
    p.add_argument(
        "--boxes",
        type=int,
        nargs=2,
        metavar=("MIN", "MAX"),
        help="put MIN..MAX boxes into the scene per episode after mapping (one in "
        "the robot's way; the NeRF map is stale there; docs/campaigns.md)",
    )
    # Run options shared by every episode (TeleopConfig).
    p.add_argument("--d-c", dest="d_c", type=float, help="minimum safe clearance, meters")
    p.add_argument("--alpha", type=float, help="CBF rate in (0, 1)")
    p.add_argument("--beta", type=float, help="velocity weight of the double-integrator CBF")
    p.add_argument("--batch-size", dest="batch_size", type=int, help="candidates per batch")
    p.add_argument(
        "--mapping",
        choices=MAPPING_MODES.names,
        help="online mapping of the NeRF: " + MAPPING_MODES.help_text(),
    )
    p.add_argument("--map", help="NeRF checkpoint (default: the scene's shipped map)")
    p.add_argument(
        "--map-storage",
        dest="map_storage",
        choices=MAP_STORAGES,
        help="what the NeRF renderer reads (default: dense); a map built on first "
        "use with 'blocks' is a block build, cached apart",
    )
    p.add_argument(
        "--rig",
        choices=RIGS.names,
        help=f"depth cameras on the body (default: {TeleopConfig().rig}): " + RIGS.help_text(),
    )
    p.add_argument(
        "--depth-noise",
        dest="depth_noise",
        choices=sorted(PRESETS),
        help="the CBF camera as a real depth sensor (default: none, Drake's render)",
    )
    p.add_argument(
        "--frame-drop",
        dest="frame_drop",
        type=float,
        metavar="P",
        help="probability that a depth frame is never delivered",
    )
    p.add_argument(
        "--latency-ms",
        dest="latency_ms",
        type=float,
        metavar="MS",
        help="depth frame delivery delay",
    )
    p.add_argument(
        "--html-replays",
        action="store_true",
        help="rerun the 5 worst episodes with Meshcat and save HTML replays",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def config_from_args(args):
    config = load_campaign_config(args.config)
    if args.quick:
        for key, value in QUICK.items():
            setattr(config, key, value)
    for key in (
        "scenes",
        "episodes",
        "dynamics",
        "predictors",
        "families",
        "controller",
        "seed",
        "out",
        "address",
        "workers",
        "worker_episodes",
        "worker_memory_mb",
        "episode_seconds",
        "timeout_s",
        "start_margin",
        "start_radius",
        "speed",
        "boxes",
    ):
        value = getattr(args, key)
        if value is not None:
            setattr(config, key, value)
    for key in ("d_c", "alpha", "beta", "batch_size"):
        value = getattr(args, key)
        if value is not None:
            setattr(config.run.cbf, key, value)
    for key in ("mapping", "map", "map_storage", "rig", "scene_up", "scan_radius"):
        value = getattr(args, key)
        if value is not None:
            setattr(config.run, key, value)
    for key, field_name in (
        ("depth_noise", "preset"),
        ("frame_drop", "frame_drop"),
        ("latency_ms", "latency_ms"),
    ):
        value = getattr(args, key)
        if value is not None:
            setattr(config.run.depth_noise, field_name, value)
    return config.validate()


def check_scenes(scenes, up="z"):
    """Loads each scene once (with the up axis `up`): a bad scene file is a one-line error
    now, not mid-campaign."""
    from nerfcbf_drake.assets import shipped_scene_dir
    from nerfcbf_drake.scenes.scene import load_scene

    for path in scenes:
        if not Path(path).exists() and shipped_scene_dir(path) is None:
            raise FileNotFoundError(f"scene file {path} does not exist")
        load_scene(path, up=up)


# The flags a suite takes; every other campaign flag belongs in the suite's parts.
SUITE_FLAGS = (
    "suite",
    "out",
    "workers",
    "address",
    "quick",
    "no_progress",
    "html_replays",
    "compare",
    "common_only",
)


def suite_main(args, argv):
    from nerfcbf_drake.campaign.suite import load_suite, part_configs, run_suite

    others = sorted(k for k, v in vars(args).items() if k not in SUITE_FLAGS and v is not None)
    try:
        if others:
            raise ValueError(
                f"--suite takes only --out, --workers, --address, --quick, "
                f"--no-progress and --html-replays; the suite's parts set "
                f"{', '.join('--' + k.replace('_', '-') for k in others)}"
            )
        if not args.out:
            raise ValueError("--suite needs --out DIR")
        if args.workers is not None and args.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {args.workers}")
        suite = load_suite(args.suite)
        configs = part_configs(suite, args.out, args.workers, args.address, args.quick)
        for up in sorted({c.run.scene_up for _, c in configs}):
            check_scenes(
                sorted({s for _, c in configs for s in c.scenes if c.run.scene_up == up}), up
            )
        check_writable(args.out, "suite directory (--out)")
        for _, config in configs:  # Any part with other settings stops the suite now.
            check_writable(config.out, f"part directory {config.out}")
            check_settings(config, config.out)
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    command = "python -m diagrams.campaign " + " ".join(shlex.quote(a) for a in argv)
    start = time.perf_counter()
    try:
        report = run_suite(
            suite,
            args.out,
            workers=args.workers,
            address=args.address,
            quick=args.quick,
            progress=not args.no_progress,
            command=command,
            html_replays=args.html_replays,
        )
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:  # The reports of what finished are written.
        print(
            f"{e or 'interrupted'} by {interrupt_signal(e)}; rerun the same command to resume",
            file=sys.stderr,
        )
        return interrupt_exit_code(e)
    print(
        f"suite {args.suite}: {len(configs)} parts in {time.perf_counter() - start:.0f} s; "
        f"wrote {report}"
    )
    return 0


def compare_main(a, b, common_only=False):
    from nerfcbf_drake.campaign.results import compare_dirs

    try:
        differences = compare_dirs(a, b, common_only=common_only)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for line in differences:
        print(line)
    print(
        f"{a} and {b}: "
        + (f"{len(differences)} differences" if differences else "every row agrees (timings aside)")
    )
    return 1 if differences else 0


@cli_main
def main(argv=None):
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    if args.compare:
        return compare_main(*args.compare, common_only=args.common_only)
    if args.suite:
        return suite_main(args, argv)
    try:
        config = config_from_args(args)
        check_scenes(config.scenes, config.run.scene_up)
        check_writable(config.out, "campaign directory (--out)")
        check_settings(config, config.out)
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from nerfcbf_drake.campaign.report import clopper_pearson_upper, write_report
    from nerfcbf_drake.campaign.results import read_results
    from nerfcbf_drake.campaign.runner import run_campaign

    if config.boxes and "nerf" in config.predictors:
        logging.getLogger("nerfcbf_drake.campaign").warning(
            "boxes: %d-%d per episode are put into the scene after mapping; NeRF foresight "
            "uses the map built before them (%s), which is stale where they stand",
            config.boxes[0],
            config.boxes[1],
            config.run.map or "the scene's shipped map",
        )
    start = time.perf_counter()
    interrupted = None
    try:
        run_campaign(config, progress=not args.no_progress)
    except RuntimeError as e:  # The campaign could not run (its table keeps what finished).
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: the report of what finished, then 130/143.
        interrupted = e
    wall = time.perf_counter() - start
    rows = read_results(config.out).to_pylist()
    command = "python -m diagrams.campaign " + " ".join(shlex.quote(a) for a in argv)
    report = write_report(
        config, rows, config.out, command=command, wall_seconds=wall, html_replays=args.html_replays
    )
    ok = [r for r in rows if r["status"] == "ok"]
    k = sum(bool(r["collided"]) for r in ok)
    print(
        f"{len(ok)} ok, {len(rows) - len(ok)} failed of {config.episodes}; {k} collisions, "
        + (
            f"95 % upper bound {100 * clopper_pearson_upper(k, len(ok)):.2f} %; "
            if ok
            else "no bound without an ok episode; "
        )
        + f"{wall:.0f} s; wrote {report} and {config.out}/results.parquet"
    )
    if interrupted is not None:
        print(
            f"interrupted by {interrupt_signal(interrupted)}; rerun the same command to resume",
            file=sys.stderr,
        )
        return interrupt_exit_code(interrupted)
    return 0


if __name__ == "__main__":
    sys.exit(main())
