"""Redraws `min_clearance.png` of committed campaign runs from their results.parquet alone.

    python -m tools.redraw_campaign_figures docs/campaign_results

Every directory under the given ones that holds a `results.parquet` gets its figure redrawn
with the current `campaign.report.clearance_figure`; no episode is rerun and nothing else in
the directory is written (the parquet is read directly, not through the journal).
"""

import argparse
import sys
from pathlib import Path

import pyarrow.parquet as pq

from nerfcbf_drake.campaign.report import FIGURE_DPI, clearance_figure, summarize


def redraw(run_dir: Path) -> bool:
    """Redraws one run's figure; False when it has no ok episode to draw."""
    import matplotlib.pyplot as plt

    rows = pq.read_table(run_dir / "results.parquet").to_pylist()
    fig = clearance_figure(summarize(rows))
    if fig is None:
        return False
    fig.savefig(run_dir / "min_clearance.png", dpi=FIGURE_DPI)
    plt.close(fig)
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("roots", nargs="+", type=Path, help="folders to search for runs")
    args = parser.parse_args(argv)
    runs = sorted({p.parent for root in args.roots for p in root.rglob("results.parquet")})
    for run in runs:
        print(f"{run}: {'redrawn' if redraw(run) else 'no ok episode, left alone'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
