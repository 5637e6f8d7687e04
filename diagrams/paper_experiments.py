"""Reproduce the paper's Section V experiments: figures, the runs' campaign and REPORT.md.

    python -m diagrams.paper_experiments                 # full run (<= 30 min on 2 cores)
    python -m diagrams.paper_experiments --quick         # one short run of each (CI, ~1 min)
    python -m diagrams.paper_experiments --out DIR --predictor ground-truth --seed 0
    python -m diagrams.paper_experiments --workers 2     # the episodes on a local Ray

The closed-loop runs are the paper suite, run and stored by the campaign engine into
DIR/suite/ (one campaign per setting: its results.parquet, REPORT.md and per-run
episodes/<id>/{log.csv,metrics.json}; a rerun into the same DIR resumes it). Writes
DIR/REPORT.md (our numbers beside the paper's claims, all safety numbers by ground truth),
DIR/summary.json and DIR/figures/*.png (+ a video). Seeded: the same command on the same
machine gives the same numbers (timings aside); see docs/experiments.md, "Reproducibility",
for across machines.
"""

import argparse
import logging
import sys

from nerfcbf_drake.cache import check_writable
from nerfcbf_drake.errors import ArgumentParser, cli_main
from nerfcbf_drake.options import Range, check_number
from nerfcbf_drake.registry import PREDICTORS


def parse_args(argv=None):
    p = ArgumentParser(
        description=__doc__.split("\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true", help="one short run of each experiment")
    p.add_argument("--out", default="out/paper", help="output directory (default: out/paper)")
    p.add_argument(
        "--predictor",
        choices=PREDICTORS.names,
        default=None,
        help="foresight of the 'ours' rows (default: nerf when available, else "
        "ground-truth); ground-truth rows are always run as the reference",
    )
    p.add_argument("--seed", type=int, default=0, help="base seed (run k uses seed + k)")
    p.add_argument(
        "--workers",
        type=int,
        default=0,
        help="run the episodes on a local Ray with this many workers (default 0: one after "
        "another in this process, as the timings in the report assume)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


@cli_main
def main(argv=None):
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    check_number("--seed", args.seed, Range.parse("[0, 4294967296)"), integer=True)
    check_number("--workers", args.workers, Range.parse("[0, 1024]"), integer=True)
    check_writable(args.out, "output directory (--out)")
    from nerfcbf_drake.experiments.paper import run_all

    summary = run_all(
        args.out,
        quick=args.quick,
        predictor=args.predictor,
        seed=args.seed,
        show_progress=not args.no_progress,
        workers=args.workers,
    )
    print(
        f"wrote {args.out}/REPORT.md, {args.out}/summary.json and {args.out}/figures/ "
        f"in {summary['wall_seconds']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
