"""REPORT.md and figures of a campaign, from its results table alone; the Markdown writer
every report uses.

Per (scene, plant, predictor, family): episodes, collisions (swept path), the 95 %
Clopper-Pearson upper bound on the collision probability, the min-clearance distribution,
conservatism (mean ||u - u0||, fraction of steps intervened, intervention while far from
everything), the infeasible rate and filter step times; then the five worst episodes, each
with the command line that reruns it alone, and the failed episodes with their errors.

A report is a list of lines from section renderers; `markdown_table` makes its tables and
`write_markdown` writes it. The campaign report (`write_report`), the suite report
(`suite.write_suite_report`) and the paper experiments' report (`experiments.report`, sections
over the paper suite's rows) all go through these two.
"""

import functools
import json
import math
from pathlib import Path
from typing import (
    TYPE_CHECKING,
    Any,
    Callable,
    Dict,
    Iterable,
    List,
    Optional,
    Sequence,
    Tuple,
    TypeVar,
    Union,
    cast,
)

import numpy as np

from nerfcbf_drake.outputs import PathLike, atomic_writer, full_disk_says, write_text_atomic

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from nerfcbf_drake.campaign.config import CampaignConfig
    from nerfcbf_drake.campaign.generator import EpisodeGenerator
    from nerfcbf_drake.campaign.results import Row

REPORT = "REPORT.md"
REPLAY_DIR = "replay"
CONFIDENCE = 0.95
WORST = 5
# (scene, plant, predictor, family): a campaign's cell.
Cell = Tuple[str, str, str, str]
# `summarize`'s statistics per cell.
Summary = Dict[Cell, Dict[str, Any]]
_T = TypeVar("_T")
_Write = TypeVar("_Write", bound=Callable[..., Path])


def markdown_table(header: Sequence[str], rows: Iterable[Sequence]) -> List[str]:
    """The lines of a Markdown table: the header, the rule, one line per row (cells str())."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + [
        "| " + " | ".join(str(c) for c in row) + " |" for row in rows
    ]


def write_markdown(path: PathLike, lines: Union[str, Sequence[str]]) -> Path:
    """Writes a report (its text, or its lines joined by newlines) to `path` atomically: a
    temporary file beside it renamed over it, so a reader never sees half a report."""
    text = lines if isinstance(lines, str) else "\n".join(lines)
    return write_text_atomic(path, text)


def clopper_pearson_upper(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """Two-sided Clopper-Pearson upper bound on a probability after k events in n trials.

    The 1 - (1 - confidence) / 2 quantile of Beta(k + 1, n - k); for k = 0 it is
    1 - ((1 - confidence) / 2)^(1 / n); 1 when k = n; NaN when n = 0.
    """
    if n <= 0:
        return math.nan
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    tail = 0.5 * (1.0 - confidence)
    if k == 0:
        return 1.0 - tail ** (1.0 / n)
    if k == n:
        return 1.0
    from scipy.stats import beta

    return float(beta.ppf(1.0 - tail, k + 1, n - k))


def _group_key(row: "Row") -> Cell:
    return (row["scene"], row["plant"], row["predictor"], row["family"])


def summarize(rows: Iterable["Row"]) -> Summary:
    """Per-cell statistics: {(scene, plant, predictor, family): dict}. Failed episodes count
    in `failed` and in no other statistic."""
    groups: Dict[Cell, List["Row"]] = {}
    for row in rows:
        groups.setdefault(_group_key(row), []).append(row)
    out: Summary = {}
    for key, group in groups.items():
        ok = [r for r in group if r["status"] == "ok"]
        n = len(ok)
        k = sum(bool(r["collided"]) for r in ok)

        def col(name, rows=ok):
            return np.array([r[name] for r in rows if r[name] is not None], dtype=float)

        clearance = col("min_true_clearance_m")
        step = {q: col(f"step_ms_{q}") for q in ("p50", "p95", "p99", "max")}
        steps = col("steps")
        out[key] = {
            "episodes": n,
            "failed": len(group) - n,
            "collisions": k,
            "rate": k / n if n else math.nan,
            "upper95": clopper_pearson_upper(k, n),
            "clearance": clearance,
            "mean_intervention": float(np.mean(col("mean_intervention"))) if n else math.nan,
            "intervened_fraction": float(np.mean(col("intervened_fraction"))) if n else math.nan,
            # Far from everything: true clearance > 0.5 m, pooled over the cell's steps.
            "clear_intervened_fraction": (
                float(col("clear_intervened_steps").sum() / col("clear_steps").sum())
                if n and col("clear_steps").sum()
                else math.nan
            ),
            "max_intervention_while_clear": (
                float(np.max(col("max_intervention_while_clear")))
                if len(col("max_intervention_while_clear"))
                else math.nan
            ),
            **pooled_quantiles(ok, "chatter_json", "chatter", (50, 90)),
            **pooled_quantiles(ok, "gap_json", "gap", (50, 95)),
            "infeasible_rate": (
                float(col("infeasible_steps").sum() / steps.sum())
                if n and steps.sum()
                else math.nan
            ),
            # Step-time quantiles over episodes: median episode's p50, worst episode's p99/max.
            "step_ms_p50": float(np.median(step["p50"])) if n else math.nan,
            "step_ms_p95": float(np.median(step["p95"])) if n else math.nan,
            "step_ms_p99": float(np.max(step["p99"])) if n else math.nan,
            "step_ms_max": float(np.max(step["max"])) if n else math.nan,
        }
    return dict(sorted(out.items()))


def pooled_quantiles(
    rows: Iterable["Row"], column: str, name: str, quantiles: Sequence[int]
) -> Dict[str, float]:
    """{name_pQ: the Q-th percentile over the values every row's JSON `column` lists (NaN
    when there are none), name_n: how many}: per-step measures pooled over episodes."""
    values: List[float] = []
    for r in rows:
        text = r.get(column)
        if text:
            values.extend(float(v) for v in json.loads(text) if v is not None)
    out: Dict[str, float] = {f"{name}_n": len(values)}
    for q in quantiles:
        out[f"{name}_p{q}"] = float(np.percentile(values, q)) if values else math.nan
    return out


def _f(value: Optional[float], digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def _pct(value: float) -> str:
    return "n/a" if not math.isfinite(value) else f"{100.0 * value:.2f} %"


def worst_episodes(rows: Iterable["Row"], count: int = WORST) -> List["Row"]:
    """The `count` ok episodes with the least swept clearance (collisions first)."""
    ok = [r for r in rows if r["status"] == "ok" and r["min_true_clearance_m"] is not None]
    return sorted(ok, key=lambda r: (not r["collided"], r["min_true_clearance_m"]))[:count]


def write_replay_config(
    config: "CampaignConfig",
    row: "Row",
    out_dir: PathLike,
    generator: Optional["EpisodeGenerator"] = None,
) -> Tuple[Path, str]:
    """Writes the episode's TeleopConfig as YAML; returns (path, command line to rerun it)."""
    from nerfcbf_drake.campaign.generator import EpisodeGenerator, teleop_config
    from nerfcbf_drake.options import dump_yaml

    generator = generator or EpisodeGenerator(config)
    spec = generator.spec(int(row["episode_id"]))
    run = teleop_config(config, spec)
    directory = Path(out_dir) / REPLAY_DIR
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"episode_{spec.episode_id:06d}.yaml"
    write_text_atomic(path, dump_yaml(run))
    command = (
        f"python -m diagrams.room1_teleop --config {path} --headless "
        f"--out {directory / f'episode_{spec.episode_id:06d}'}"
    )
    return path, command


STOPPED_M = 0.02  # Travelled less than this in the last second: the robot ended stopped.


def predictor_pairs(rows: Sequence["Row"]) -> Dict[Tuple[str, str], List[Tuple["Row", "Row"]]]:
    """{(plant, predictor): [(ground-truth row, that predictor's row)]}: the episodes of one
    campaign that drove the same start and script (scene, plant, family, repetition, start
    and boxes equal) with ground-truth foresight and with another predictor."""
    key = (
        "scene",
        "plant",
        "family",
        "repetition",
        "start_x",
        "start_y",
        "start_yaw",
        "boxes_json",
    )
    truth = {tuple(r[k] for k in key): r for r in rows if r["predictor"] == "ground-truth"}
    out: Dict[Tuple[str, str], List[Tuple["Row", "Row"]]] = {}
    for r in rows:
        twin = truth.get(tuple(r[k] for k in key))
        if r["predictor"] != "ground-truth" and twin is not None:
            out.setdefault((r["plant"], r["predictor"]), []).append((twin, r))
    return dict(sorted(out.items()))


def predictor_pair_lines(ok: Sequence["Row"]) -> List[str]:
    """A section comparing each predictor with ground truth, paired by episode (none when
    the campaign ran one predictor)."""
    pairs = predictor_pairs(ok)
    if not pairs:
        return []
    lines = [
        "## Against ground-truth foresight, paired by episode",
        "",
        "The same start and script with ground-truth foresight and with the map. Chatter and "
        "gap pooled over the pairs' episodes (the gap is measured on ground truth only); "
        "*intervened while clear* pooled over their steps with true clearance > 0.5 m; the "
        "least swept clearance and the mean paired difference of each episode's least "
        "clearance (map − truth).",
        "",
        "| plant | predictor | pairs | chatter p90: truth / map | gap p95: truth | "
        "intervened while clear: truth / map | least clearance (m): truth / map | "
        "mean Δ clearance (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (plant, predictor), group in pairs.items():
        a = [t for t, _ in group]
        b = [m for _, m in group]

        def clear(rows):
            steps = sum(r["clear_steps"] or 0 for r in rows)
            hit = sum(r["clear_intervened_steps"] or 0 for r in rows)
            return hit / steps if steps else math.nan

        ca = np.array([r["min_true_clearance_m"] for r in a], float)
        cb = np.array([r["min_true_clearance_m"] for r in b], float)
        lines.append(
            f"| {plant} | {predictor} | {len(group)} | "
            f"{_f(pooled_quantiles(a, 'chatter_json', 'c', (90,))['c_p90'])} / "
            f"{_f(pooled_quantiles(b, 'chatter_json', 'c', (90,))['c_p90'])} | "
            f"{_f(pooled_quantiles(a, 'gap_json', 'g', (95,))['g_p95'])} | "
            f"{_pct(clear(a))} / {_pct(clear(b))} | {_f(ca.min())} / {_f(cb.min())} | "
            f"{_f(float(np.mean(cb - ca)))} |"
        )
    return lines + [""]


def _ending_lines(ok: List["Row"]) -> List[str]:
    """Per plant and predictor: the boxes met, and how the episodes ended (braked, stopped,
    tracking lost)."""
    if not ok:
        return []
    lines = [
        "## Boxes and how episodes ended",
        "",
        "*Boxes*: mean boxes placed; *in way*: episodes with a box the body on the "
        "nominal path would touch, and the collisions among them. *Ended braked*: the "
        "last step braked (no certified candidate, or a fault); *stopped*: moved less "
        f"than {100 * STOPPED_M:g} cm in the last second; *tracking lost*: episodes with "
        "any step whose tracker health said not ok; *fault steps*: share of steps "
        "braked on a fault (tracking, image, timing).",
        "",
    ]
    header = [
        "plant",
        "predictor",
        "n",
        "boxes",
        "in way (collided)",
        "ended braked",
        "stopped",
        "tracking lost",
        "fault steps",
        "infeasible steps",
    ]
    rows = []
    groups: Dict[Tuple[str, str], List["Row"]] = {}
    for r in ok:
        groups.setdefault((r["plant"], r["predictor"]), []).append(r)
    groups[("all", "all")] = ok
    for (plant, predictor), g in groups.items():
        n = len(g)
        steps = sum(r["steps"] or 0 for r in g)
        in_way = [r for r in g if (r.get("boxes_in_way") or 0) > 0]

        def share(count):
            return f"{count} ({100.0 * count / n:.1f} %)"

        stopped = sum(
            1
            for r in g
            if r.get("last_second_travel_m") is not None and r["last_second_travel_m"] < STOPPED_M
        )
        rows.append(
            [
                plant,
                predictor,
                str(n),
                _f(float(np.mean([r.get("boxes") or 0 for r in g])), 2),
                f"{len(in_way)} ({sum(bool(r['collided']) for r in in_way)})",
                share(sum(bool(r.get("ended_braked")) for r in g)),
                share(stopped),
                share(sum(1 for r in g if (r.get("tracking_lost_steps") or 0) > 0)),
                _pct(sum(r.get("fault_steps") or 0 for r in g) / steps if steps else math.nan),
                _pct(sum(r["infeasible_steps"] or 0 for r in g) / steps if steps else math.nan),
            ]
        )
    lines += markdown_table(header, rows)
    lines.append("")
    return lines


def tracking_lines(config: "CampaignConfig", ok: Sequence["Row"]) -> List[str]:
    """Per robot whose plant tracks its model (the quadrotor, the diff-drive): the low-level
    controller's tracking error over the episodes, beside the bound its d_c was derived
    from; nothing when every robot is its own model."""
    from nerfcbf_drake.campaign.config import resolved_runs

    groups: Dict[str, List["Row"]] = {}
    for r in ok:
        # A robot that tracks its model logs the error per tick (p99 and max); one that is
        # its model records max 0 and no p99.
        if r.get("tracking_error_p99_m") is not None:
            groups.setdefault(r["plant"], []).append(r)
    if not groups:
        return []
    runs = {run.robot: run for run in resolved_runs(config)}
    lines = [
        "## Tracking error of the robots that track their model",
        "",
        "The distance from the true body origin to the top-level model's position at the "
        "logged ticks (`tracking_error_*` columns): *p99* is the 99th percentile over the "
        "episodes of each episode's p99, *max* the largest of any tick; *bound* is the "
        "committed tracking measurement's max for the robot's model and limits, which its "
        "default d_c covers (`docs/robots.md`).",
        "",
    ]
    rows = []
    for plant in _in_order(groups):
        g = groups[plant]
        run = runs.get(plant)
        bound = run.make_robot().tracking_bound_m if run is not None else math.nan
        d_c = run.cbf.d_c if run is not None else None
        rows.append(
            [
                plant,
                run.model if run is not None else "",
                str(len(g)),
                _f(float(np.percentile([r["tracking_error_p99_m"] for r in g], 99))),
                _f(float(max(r["tracking_error_max_m"] for r in g))),
                _f(bound),
                _f(d_c, 2),
            ]
        )
    lines += markdown_table(
        ["robot", "model", "n", "p99 (m)", "max (m)", "bound (m)", "d_c (m)"], rows
    )
    lines.append("")
    return lines


# The clearance figure: small multiples readable at 100 % zoom.
FIGURE_DPI = 100
FIGURE_MAX_WIDTH_IN = 16.0  # 1600 px at FIGURE_DPI.
FIGURE_FONT_PT = 10  # every label at least this, in points at the saved size.
PLANT_ORDER = ("single", "double", "dubins")
PLANT_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown")


def _in_order(values: Iterable[_T], canonical: Sequence[_T] = ()) -> List[_T]:
    """`values` without repeats: those in `canonical` first, in its order, then the rest in
    order of first appearance."""
    seen = list(dict.fromkeys(values))
    return [v for v in canonical if v in seen] + [v for v in seen if v not in canonical]


def clearance_figure(summary: Summary) -> Optional["Figure"]:
    """The swept-path min clearance of every episode as small multiples: one panel per
    (scene, predictor), the nominal families along the x axis and, in each, one box with its
    episodes per plant; the y axis is shared. Returns the matplotlib Figure, or None when no
    cell has an episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from .config import EXTRA_FAMILIES, FAMILIES

    keys = [k for k, s in summary.items() if s["episodes"]]
    if not keys:
        return None
    panels = _in_order([(k[0], k[2]) for k in keys])
    families = _in_order([k[3] for k in keys], FAMILIES + EXTRA_FAMILIES)
    plants = _in_order([k[1] for k in keys], PLANT_ORDER)
    color = {p: PLANT_COLORS[i % len(PLANT_COLORS)] for i, p in enumerate(plants)}

    ncols = 1 if len(panels) == 1 else 2
    nrows = math.ceil(len(panels) / ncols)
    panel_w = min(max(1.2 + 0.32 * len(families) * len(plants), 4.5), 7.6)
    fig_w = min(ncols * panel_w + 0.6, FIGURE_MAX_WIDTH_IN)
    fig_h = 1.2 + 3.0 * nrows
    with plt.rc_context({"font.size": FIGURE_FONT_PT}):
        fig, axes = plt.subplots(
            nrows,
            ncols,
            figsize=(fig_w, fig_h),
            sharey=True,
            squeeze=False,
            dpi=FIGURE_DPI,
        )
        for ax, (scene, predictor) in zip(axes.flat, panels):
            _clearance_panel(ax, summary, scene, predictor, plants, families, color)
        for ax in axes[:, 0]:
            ax.set_ylabel("min clearance (m)")
        for ax in list(axes.flat)[len(panels) :]:
            ax.set_visible(False)
        handles: list = [Patch(color=color[p], alpha=0.6, label=p) for p in plants]
        handles.append(plt.Line2D([], [], color="tab:red", lw=1, label="contact (clearance 0)"))
        legend_rows = 1 if fig_w >= 7.0 else 2
        fig.legend(
            handles=handles,
            loc="lower center",
            ncol=math.ceil(len(handles) / legend_rows),
            frameon=False,
        )
        fig.suptitle("Least true clearance along each episode's swept path")
        fig.tight_layout(rect=(0, (0.1 + 0.25 * legend_rows) / fig_h, 1, 1 - 0.1 / fig_h))
    return fig


def _clearance_panel(
    ax: "Axes",
    summary: Summary,
    scene: str,
    predictor: str,
    plants: Sequence[str],
    families: Sequence[str],
    color: Dict[str, str],
) -> None:
    """One panel of `clearance_figure`: per family, a box and the episodes of each plant."""
    width = 0.8 / len(plants)
    episodes = collisions = 0
    for j, plant in enumerate(plants):
        offset = (j - 0.5 * (len(plants) - 1)) * width
        for i, family in enumerate(families):
            cell = summary.get((scene, plant, predictor, family))
            if not cell or not cell["episodes"]:
                continue
            episodes += cell["episodes"]
            collisions += cell["collisions"]
            data = np.asarray(cell["clearance"], dtype=float)
            if len(data) == 0:
                continue
            x = i + offset
            if len(data) >= 3:
                ax.boxplot(
                    [data],
                    positions=[x],
                    widths=0.8 * width,
                    showfliers=False,
                    patch_artist=True,
                    boxprops={"facecolor": color[plant], "alpha": 0.3},
                    medianprops={"color": color[plant]},
                    whiskerprops={"color": color[plant]},
                    capprops={"color": color[plant]},
                )
            jitter = np.random.default_rng(i * 131 + j).uniform(-0.3, 0.3, len(data))
            ax.scatter(x + jitter * width, data, s=7, alpha=0.6, color=color[plant], lw=0)
    ax.axhline(0.0, color="tab:red", lw=1)
    ax.set_xticks(range(len(families)))
    ax.set_xticklabels(families, rotation=25, ha="right")
    ax.set_xlim(-0.6, len(families) - 0.4)
    ax.set_title(
        f"{scene}, {predictor}: {episodes} episodes, {collisions} collided",
        fontsize=FIGURE_FONT_PT + 1,
    )
    ax.grid(axis="y", alpha=0.3)


def _figures(rows: Sequence["Row"], summary: Summary, out_dir: PathLike) -> List[str]:
    """min-clearance distribution per cell, and the step-time distribution; returns names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names: List[str] = []
    fig = clearance_figure(summary)
    if fig is None:
        return names
    with atomic_writer(Path(out_dir) / "min_clearance.png", "wb") as f:
        fig.savefig(f, format="png", dpi=FIGURE_DPI)
    plt.close(fig)
    names.append("min_clearance.png")

    fig, ax = plt.subplots(figsize=(6.0, 3.5))
    for predictor in sorted({r["predictor"] for r in rows}):
        values = np.sort(
            [r["step_ms_max"] for r in rows if r["status"] == "ok" and r["predictor"] == predictor]
        )
        if len(values):
            ax.step(
                values,
                np.arange(1, len(values) + 1) / len(values),
                where="post",
                label=f"{predictor}: per-episode max",
            )
            p50 = np.sort(
                [
                    r["step_ms_p50"]
                    for r in rows
                    if r["status"] == "ok" and r["predictor"] == predictor
                ]
            )
            ax.step(
                p50,
                np.arange(1, len(p50) + 1) / len(p50),
                where="post",
                ls="--",
                label=f"{predictor}: per-episode median",
            )
    ax.set_xscale("log")
    ax.set_xlabel("filter step time (ms)")
    ax.set_ylabel("fraction of episodes")
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_writer(Path(out_dir) / "step_time.png", "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    names.append("step_time.png")
    return names


def _keeps_the_results_on_a_full_disk(write: _Write) -> _Write:
    """A full disk while `write` writes the report (REPORT.md, figures, replay configs): one
    `OutputError` saying the results are kept and the report is not up to date."""

    @functools.wraps(write)
    def wrapped(config, rows, out_dir, *args, **kwargs):
        out_dir = Path(out_dir)
        with full_disk_says(
            out_dir / REPORT,
            f"{out_dir / 'episodes.jsonl'} and {out_dir / 'results.parquet'} ({len(rows)} "
            "episodes); rerun the same command once there is space to bring the report up "
            "to date (finished episodes are skipped)",
        ):
            return write(config, rows, out_dir, *args, **kwargs)

    return cast(_Write, wrapped)  # The same signature: it passes every argument on.


@_keeps_the_results_on_a_full_disk
def write_report(
    config: "CampaignConfig",
    rows: Sequence["Row"],
    out_dir: PathLike,
    command: str = "",
    wall_seconds: Optional[float] = None,
    html_replays: bool = False,
) -> Path:
    """Writes REPORT.md (and figures) into `out_dir`; returns its path.

    Args:
        config: the `CampaignConfig` (for the rerun command lines).
        rows: the results table as a list of dicts.
        command: the command line that ran the campaign.
        wall_seconds: the campaign's wall time, if known.
        html_replays: also rerun each worst episode with Meshcat and save its HTML replay
            (`replay.write_html_replay`; seconds per episode, a few MB each).
    """
    out_dir = Path(out_dir)
    summary = summarize(rows)
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] != "ok"]
    lines = _intro_lines(config, rows, command, wall_seconds)
    lines += _cell_lines(summary)
    figures = _figures(rows, summary, out_dir)
    for name in figures:
        lines += [f"![{name}]({name})", ""]
    lines += _ending_lines(ok)
    lines += tracking_lines(config, ok)
    lines += predictor_pair_lines(ok)
    lines += _worst_lines(config, rows, out_dir, html_replays)
    lines += _failed_lines(failed)
    lines += _family_lines(config)
    return write_markdown(out_dir / REPORT, lines)


def _intro_lines(
    config: "CampaignConfig",
    rows: Sequence["Row"],
    command: str,
    wall_seconds: Optional[float],
) -> List[str]:
    """The title, the command, the campaign's settings, the collision bound over every ok
    episode, and what the table's columns mean."""
    from nerfcbf_drake.campaign.config import per_robot

    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] != "ok"]
    k_all = sum(bool(r["collided"]) for r in ok)
    lines = ["# Campaign report", ""]
    if command:
        lines += ["Made by:", "", "```bash", command, "```", ""]
    lines.append(
        f"{len(rows)} of {config.episodes} episodes recorded: {len(ok)} ok, "
        f"{len(failed)} failed; {config.episode_seconds:g} s each, controller "
        f"`{config.controller}`, seed {config.seed}, start clearance >= "
        f"{config.start_margin:g} m, top nominal speed {config.speed:g} m/s, "
        f"d_c = {per_robot(config, lambda r: r.cbf.d_c)} m, alpha = {config.run.cbf.alpha:g}, "
        f"beta = {per_robot(config, lambda r: r.cbf.beta)}, "
        f"rig `{per_robot(config, lambda r: r.rig)}`, depth noise "
        f"`{config.run.depth_noise.preset}`, "
        + (
            f"boxes {config.boxes[0]}-{config.boxes[1]} per episode put in after "
            "mapping (the NeRF map is the one built before them: stale)."
            if config.boxes
            else "no boxes."
        )
        + (f" Wall time {wall_seconds:.0f} s." if wall_seconds else "")
    )
    lines += [
        "",
        f"**All ok episodes: {k_all} collisions in {len(ok)}; 95 % upper bound on the "
        f"collision probability {_pct(clopper_pearson_upper(k_all, len(ok)))}.**",
        "",
        "A *collision* is the swept-path one (`nerfcbf_drake/evaluation/collision.py`): the "
        "robot's collision body touched the mesh (a planar robot's 5 cm sphere swept along "
        "the straight path between consecutive logged states; a robot that tracks its model, "
        "the quadrotor or the diff-drive, its collision spheres at the true body's pose swept "
        "along its 100 Hz path). Clearances are ground truth (exact distance to the mesh "
        "minus the body's radius). The bound is the two-sided 95 % Clopper-Pearson upper limit, "
        "`beta.ppf(0.975, k + 1, n - k)` (k = 0: 1 - 0.025^(1/n)). *Intervened* is the "
        "mean over episodes of the fraction of steps where the filter changed the "
        "nominal; *clear* steps have a true clearance > 0.5 m (pooled over the cell's "
        "steps). *Chatter* is ‖u_t − u_t−1‖ over consecutive intervened steps with the "
        "nominal unchanged, *gap* the optimality gap (‖u − u0‖ − the least certified on a "
        "dense grid) / ‖u0‖ at the steps measured (`run.gap_steps`, ground truth), both "
        "pooled over the cell's episodes. Step times: the median episode's p50 and p95, "
        "the worst episode's p99 and max.",
        "",
    ]
    return lines


# The campaign report's table: one row per (scene, plant, predictor, family).
CELL_HEADER = (
    "scene",
    "plant",
    "predictor",
    "family",
    "n",
    "collisions",
    "95 % upper",
    "min clearance (m): min / p5 / median",
    "mean ‖u−u0‖",
    "intervened",
    "intervened while clear",
    "max ‖u−u0‖ while clear",
    "chatter p50 / p90 (pairs)",
    "gap p50 / p95 (steps)",
    "infeasible rate",
    "step ms p50 / p95 / p99 / max",
    "failed",
)


def _cell_lines(summary: Summary) -> List[str]:
    """The per-cell table (`CELL_HEADER`) of `summarize`'s statistics."""
    cells = []
    for (scene, plant, predictor, family), s in summary.items():
        c = s["clearance"]
        dist = (
            " / ".join(_f(v) for v in (c.min(), np.percentile(c, 5), np.median(c)))
            if len(c)
            else "n/a"
        )
        cells.append(
            [
                scene,
                plant,
                predictor,
                family,
                str(s["episodes"]),
                str(s["collisions"]),
                _pct(s["upper95"]),
                dist,
                _f(s["mean_intervention"]),
                _pct(s["intervened_fraction"]),
                _pct(s["clear_intervened_fraction"]),
                _f(s["max_intervention_while_clear"]),
                f"{_f(s['chatter_p50'])} / {_f(s['chatter_p90'])} ({s['chatter_n']})",
                f"{_f(s['gap_p50'])} / {_f(s['gap_p95'])} ({s['gap_n']})",
                _pct(s["infeasible_rate"]),
                " / ".join(_f(s[f"step_ms_{q}"], 1) for q in ("p50", "p95", "p99", "max")),
                str(s["failed"]),
            ]
        )
    return markdown_table(CELL_HEADER, cells) + [""]


def _worst_lines(
    config: "CampaignConfig", rows: Sequence["Row"], out_dir: Path, html_replays: bool
) -> List[str]:
    """The worst episodes, each with the command that reruns it (its replay config written
    beside the report) and, with `html_replays`, its Meshcat replay."""
    lines = [
        "## The worst episodes",
        "",
        "Least swept clearance first (collisions before near misses). Each reruns alone "
        "with its command (the YAML is the episode's full `TeleopConfig`).",
        "",
    ]
    if config.controller == "nerf-navigation":
        lines += [
            "NeRF-Navigation's own settings (`nerf_nav`: "
            f"{config.nerf_nav.first_iterations}/{config.nerf_nav.replan_iterations} "
            "iterations here) are not part of a `TeleopConfig`: `room1_teleop` reruns "
            "these episodes with the default `NerfNavConfig`, not exactly.",
            "",
        ]
    from nerfcbf_drake.campaign.generator import EpisodeGenerator

    generator = EpisodeGenerator(config)
    for row in worst_episodes(rows):
        _, command_line = write_replay_config(config, row, out_dir, generator)
        replay = ""
        if html_replays:
            from nerfcbf_drake.campaign.replay import write_html_replay

            name = f"{REPLAY_DIR}/episode_{int(row['episode_id']):06d}.html"
            write_html_replay(config, generator.spec(int(row["episode_id"])), out_dir / name)
            replay = f" [Meshcat replay]({name})"
        verdict = (
            f"**collided** at t = {_f(row['first_collision_t'], 1)} s"
            if row["collided"]
            else "no collision"
        )
        boxes = (
            f", {row['boxes']} boxes ({row.get('boxes_in_way') or 0} in the way)"
            if row.get("boxes")
            else ""
        )
        lines += [
            f"- episode {row['episode_id']} ({row['scene']}, {row['plant']}, "
            f"{row['predictor']}, {row['family']}): {verdict}, min clearance "
            f"{_f(row['min_true_clearance_m'])} m, start "
            f"({_f(row['start_x'], 2)}, {_f(row['start_y'], 2)}, {_f(row['start_z'], 2)}, yaw "
            f"{_f(row['start_yaw'], 2)}){boxes}{replay}",
            "",
            f"  `{command_line}`",
            "",
        ]
    return lines


def _failed_lines(failed: Sequence["Row"]) -> List[str]:
    """The failed episodes with their errors (the first 50); none without failures."""
    if not failed:
        return []
    lines = ["## Failed episodes", ""]
    lines += [
        f"- episode {r['episode_id']} ({r['plant']}, {r['predictor']}, {r['family']}): {r['error']}"
        for r in failed[:50]
    ]
    if len(failed) > 50:
        lines.append(f"- ... and {len(failed) - 50} more (see results.parquet)")
    lines.append("")
    return lines


def _family_lines(config: "CampaignConfig") -> List[str]:
    """What each of the campaign's nominal families does."""
    from nerfcbf_drake.campaign.generator import FAMILY_HELP

    lines = ["## Nominal families", ""]
    lines += [f"- `{name}`: {FAMILY_HELP[name]}" for name in config.families]
    lines.append("")
    return lines
