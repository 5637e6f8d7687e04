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
import os
import shlex
import sys
import time
from pathlib import Path
from typing import List, Optional, Tuple

from nerfcbf_drake.cache import check_writable
from nerfcbf_drake.campaign.config import (
    FAMILIES,
    NOT_CAMPAIGN_FLAGS,
    CampaignConfig,
    load_campaign_config,
)
from nerfcbf_drake.campaign.runner import check_settings
from nerfcbf_drake.campaign.suite import shipped_suites
from nerfcbf_drake.errors import (
    ArgumentParser,
    UserError,
    cli_main,
    interrupt_exit_code,
    interrupt_signal,
)
from nerfcbf_drake.options import FlagBinding, OptionSpec, add_flags, apply_flags

log = logging.getLogger("nerfcbf_drake.campaign")

# --quick: every family and plant once with ground truth, 3 s episodes.
QUICK = {
    "episodes": 21,
    "episode_seconds": 3.0,
    "predictors": ["ground-truth"],
    "dynamics": ["single", "double", "dubins"],
    "families": list(FAMILIES),
}


def is_campaign_flag(spec: OptionSpec) -> bool:
    """The campaign's own options, and the run options no episode sets (`run.<key>`)."""
    parts = spec.key.split(".")
    return parts[0] != "run" or parts[1] not in NOT_CAMPAIGN_FLAGS


def make_parser() -> Tuple[argparse.ArgumentParser, List[FlagBinding]]:
    """The command line: the actions (--config, --suite, --compare, --quick, ...), then every
    flagged `CampaignConfig` option and the shared run options' flags (options.py)."""
    p = ArgumentParser(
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
        "--html-replays",
        action="store_true",
        help="rerun the 5 worst episodes with Meshcat and save HTML replays",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p, add_flags(p, CampaignConfig, keys=is_campaign_flag)


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    return make_parser()[0].parse_args(argv)


def config_from_args(args: argparse.Namespace) -> CampaignConfig:
    """The config file's `CampaignConfig` (or the defaults), --quick's presets, then the flags
    given; validated."""
    config = load_campaign_config(args.config)
    if args.quick:
        for key, value in QUICK.items():
            setattr(config, key, value)
    return apply_flags(args, config, make_parser()[1]).validate()


def warn_about_workers(workers: int, address: str) -> None:
    """More local Ray actors than cores share them: allowed (a stated cap, MAX_WORKERS), but
    said, since episodes then take longer and the per-episode timeout counts wall time."""
    cores = os.cpu_count() or 1
    if not address and workers > cores:
        log.warning(
            "workers: %d episodes in flight on this machine's %d cores share them (each runs "
            "slower; --timeout counts wall seconds)",
            workers,
            cores,
        )


def check_scenes(scenes: List[str], up: str = "z") -> None:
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


def suite_main(args: argparse.Namespace, argv: List[str]) -> int:
    from nerfcbf_drake.campaign.suite import load_suite, part_configs, run_suite

    flags = {b.dest: b.flag for b in make_parser()[1]}
    others = sorted(
        flags.get(k, "--" + k.replace("_", "-"))
        for k, v in vars(args).items()
        if k not in SUITE_FLAGS and v is not None
    )
    if others:
        raise UserError(
            f"--suite takes only --out, --workers, --address, --quick, --no-progress and "
            f"--html-replays; the suite's parts set {', '.join(others)}"
        )
    if not args.out:
        raise UserError("--suite needs --out DIR")
    suite = load_suite(args.suite)
    configs = part_configs(suite, args.out, args.workers, args.address, args.quick)
    for up in sorted({c.run.scene_up for _, c in configs}):
        check_scenes(sorted({s for _, c in configs for s in c.scenes if c.run.scene_up == up}), up)
    check_writable(args.out, "suite directory (--out)")
    for _, config in configs:  # Any part with other settings stops the suite now.
        check_writable(config.out, f"part directory {config.out}")
        check_settings(config, config.out)
    warn_about_workers(max(c.workers for _, c in configs), configs[0][1].address)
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
    except RuntimeError as e:  # A fault, not bad input: exit 1.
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


def compare_main(a: str, b: str, common_only: bool = False) -> int:
    from nerfcbf_drake.campaign.results import NOTE, compare_dirs

    lines = compare_dirs(a, b, common_only=common_only)
    for line in lines:
        print(line)
    differences = [line for line in lines if not line.startswith(NOTE)]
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
    config = config_from_args(args)
    check_scenes(config.scenes, config.run.scene_up)
    check_writable(config.out, "campaign directory (--out)")
    check_settings(config, config.out)
    warn_about_workers(config.workers, config.address)
    from nerfcbf_drake.campaign.report import clopper_pearson_upper, write_report
    from nerfcbf_drake.campaign.results import read_results
    from nerfcbf_drake.campaign.runner import run_campaign

    if config.boxes and "nerf" in config.predictors:
        log.warning(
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
