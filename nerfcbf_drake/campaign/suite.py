"""Campaign suites: a named list of campaign parts, run one after another, with one report.

A suite is YAML loaded with `options.load_yaml` (unknown and repeated keys are an error;
`compare_with: NAME` makes the report compare a part with another episode by episode,
`paired_comparison`):

    description: what the suite is for
    parts:
      - name: ground-truth          # OUT/ground-truth/ holds this part's campaign
        description: one line for the report
        scenes: [room1, office]     # any other key is a CampaignConfig key
        episodes: 300
        predictors: [ground-truth]

`run_suite` runs part p into OUT/<p>/ exactly as `campaign.runner.run_campaign` runs a
campaign (so each part resumes on its own: finished episodes are skipped, failed ones rerun,
other settings are refused), writes the part's own REPORT.md and figures there, and rewrites
OUT/REPORT.md, one summary row per part, after every part. Shipped suites are package data in
nerfcbf_drake/campaign/suites/ (`SUITES_DIR`); `load_suite` takes one's name or any file.
"""

import dataclasses
import math
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Tuple, Union

from nerfcbf_drake.campaign.config import CampaignConfig, per_robot, resolved_runs
from nerfcbf_drake.errors import Interrupted, UserError, interrupt_signal, one_line
from nerfcbf_drake.options import load_yaml, option
from nerfcbf_drake.outputs import PathLike, full_disk_says

if TYPE_CHECKING:
    from nerfcbf_drake.campaign.runner import EpisodeFn

SUITES_DIR = Path(__file__).resolve().parent / "suites"
REPORT = "REPORT.md"
QUICK_SECONDS = 3.0  # --quick: episodes at most this long...
# ...and one per cell of each part: a smoke run of every part's settings, not its statistics.
PART_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass
class SuitePart(CampaignConfig):
    """One campaign of a suite: a `CampaignConfig` (its `out` comes from the suite's) and a
    name, the directory under the suite's output it runs into."""

    name: str = option("", help="the part's directory under the suite's output")
    description: str = option("", help="one line for the suite report's settings column")
    # Over the episodes both ran identically (same id, cell, start, seed and boxes).
    compare_with: str = option(
        "", help="another part's name: the suite report compares the two episode by episode"
    )


@dataclass
class SuiteConfig:
    """A suite: its parts, run in order."""

    description: str = option("", help="what the suite is for")
    parts: List[SuitePart] = option(default_factory=list, help="the campaigns, run in order")


# A part and its validated campaign (`part_configs`).
PartConfig = Tuple[SuitePart, CampaignConfig]
# What builds maps in the background (`build_maps`; tests replace it).
MapJob = Callable[[List[CampaignConfig]], None]
# Where the suite's progress lines go.
Log = Callable[[str], object]


def shipped_suites() -> List[str]:
    """Names of the suites shipped with the package."""
    return sorted(p.stem for p in SUITES_DIR.glob("*.yaml"))


def suite_path(name_or_file: Union[str, os.PathLike]) -> Path:
    """The YAML file of a suite given by file name, or by the name of a shipped one."""
    path = Path(name_or_file)
    if path.is_file():
        return path
    shipped = SUITES_DIR / f"{name_or_file}.yaml"
    if shipped.is_file():
        return shipped
    raise UserError(
        f"unknown suite '{name_or_file}': not a file and not a shipped suite "
        f"({', '.join(shipped_suites())})"
    )


def load_suite(name_or_file: Union[str, os.PathLike]) -> SuiteConfig:
    """Reads and validates a suite; a bad file raises `UserError` with one line naming it."""
    path = suite_path(name_or_file)
    suite = load_yaml(SuiteConfig, path, what="suite file")
    try:
        return validate_suite(suite)
    except ValueError as e:
        raise UserError(f"suite file {path}: {one_line(e)}") from None


def validate_suite(suite: SuiteConfig) -> SuiteConfig:
    if not suite.parts:
        raise ValueError("a suite needs at least one part under 'parts'")
    seen = set()
    default_out = CampaignConfig().out
    for k, part in enumerate(suite.parts):
        if not PART_NAME.match(part.name or ""):
            raise ValueError(
                f"part {k}: name '{part.name}' must be non-empty letters, digits, "
                "'.', '_' or '-' (it names the part's directory)"
            )
        if part.name in seen:
            raise ValueError(f"two parts are named '{part.name}'")
        seen.add(part.name)
        if part.compare_with == part.name:
            raise ValueError(f"part '{part.name}': compare_with names the part itself")
        if part.out != default_out:
            raise ValueError(
                f"part '{part.name}': 'out' is not a part key (a part runs into "
                "OUT/<name>/ of the suite's --out)"
            )
        try:
            campaign_config(part, "unused").validate()
        except ValueError as e:
            raise ValueError(f"part '{part.name}': {one_line(e)}") from None
    names = [p.name for p in suite.parts]
    for part in suite.parts:
        if part.compare_with and part.compare_with not in names:
            raise ValueError(
                f"part '{part.name}': compare_with '{part.compare_with}' is not a "
                f"part of the suite ({', '.join(names)})"
            )
    return suite


def campaign_config(
    part: SuitePart,
    out_dir: PathLike,
    workers: Optional[int] = None,
    address: Optional[str] = None,
    quick: bool = False,
) -> CampaignConfig:
    """The `CampaignConfig` of `part` run into `out_dir`/<name> (`workers`, `address` override
    the part's; `quick` keeps one episode per cell of at most QUICK_SECONDS)."""
    values = {f.name: getattr(part, f.name) for f in dataclasses.fields(CampaignConfig)}
    config = CampaignConfig(**values)
    config.out = str(Path(out_dir) / part.name)
    if workers is not None:
        config.workers = workers
    if address is not None:
        config.address = address
    if quick:
        cells = (
            max(len(config.scenes), 1)
            * len(config.robots)
            * len(config.predictors)
            * len(config.families)
        )
        config.episodes = min(config.episodes, cells)
        config.episode_seconds = min(config.episode_seconds, QUICK_SECONDS)
    return config


def part_configs(
    suite: SuiteConfig,
    out_dir: PathLike,
    workers: Optional[int] = None,
    address: Optional[str] = None,
    quick: bool = False,
) -> List[PartConfig]:
    """[(part, CampaignConfig)] of every part, validated."""
    return [
        (part, campaign_config(part, out_dir, workers, address, quick).validate())
        for part in suite.parts
    ]


MAP_LOG = "map_build.log"  # OUT/map_build.log: the background map build's output.


def missing_maps(configs: Sequence[CampaignConfig]) -> List[CampaignConfig]:
    """The NeRF parts among `configs` (CampaignConfigs) with a scene whose map does not exist
    yet (neither `run.map`, nor shipped beside the scene, nor cached): what
    `runner.prepare_maps` would build, for minutes per scene, before the part's first episode."""
    from nerfcbf_drake.campaign.runner import map_sources

    return [
        config
        for config in configs
        if "nerf" in config.predictors
        and any(not source.is_file() for source in map_sources(config).values())
    ]


def build_maps(configs: Sequence[CampaignConfig]) -> None:
    """Builds (and caches) the maps of `configs` one scene after another
    (`runner.prepare_maps`); the background map build's default job."""
    from nerfcbf_drake.campaign.runner import prepare_maps

    for config in configs:
        prepare_maps(config, progress=True)


def _background_build(job: MapJob, configs: List[CampaignConfig], log_path: str) -> None:
    """Runs `job(configs)` in a fresh process with its output (tqdm bars included, which
    write to the file descriptors) in `log_path`; exits non-zero on any error."""
    import sys
    import traceback

    import torch

    # One core for the build, the rest for the workers running beside it: a second torch
    # thread would only take a core from them (and its wall-clock budget buys no more).
    torch.set_num_threads(1)
    with open(log_path, "a", buffering=1) as f:
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
        sys.stdout = sys.stderr = f
        try:
            job(configs)
        except BaseException:  # noqa: BLE001 -- recorded in the log; the suite falls back.
            traceback.print_exc()
            f.flush()
            os._exit(1)
        f.flush()
        os._exit(0)


class BackgroundMaps:
    """Builds the NeRF maps a suite's later parts need while its earlier parts run.

    The NeRF part would otherwise build them itself before its first episode, with the
    workers waiting (17 minutes for the three test scenes of `full` on a fresh machine). The
    build runs in its own process, on one torch thread, at the driver's priority; Ray's
    workers run 15 nice levels below it (Ray's `worker_niceness`), so it gets one core about
    as an idle machine would give it (its wall-clock budget buys about the same refinement)
    and the workers the others. Before a NeRF part, `wait` joins it; a build that failed is
    logged and the part builds what is missing itself (`runner.prepare_maps`), so nothing
    depends on the background build succeeding.
    """

    def __init__(
        self, configs: Sequence[CampaignConfig], log_path: PathLike, job: MapJob = build_maps
    ) -> None:
        import multiprocessing

        self.log_path = Path(log_path)
        self.process = multiprocessing.get_context("spawn").Process(
            target=_background_build,
            args=(job, list(configs), str(self.log_path)),
            name="nerf-map-build",
            daemon=True,
        )
        self.process.start()
        self.started = time.perf_counter()
        self.done = False

    def wait(self, log: Log = print) -> bool:
        """Waits for the build; True if it succeeded."""
        if not self.done:
            if self.process.is_alive():
                log(f"waiting for the background NeRF map build (log: {self.log_path})")
            self.process.join()
            self.done = True
            if self.process.exitcode == 0:
                log(
                    f"background NeRF map build done "
                    f"({time.perf_counter() - self.started:.0f} s after it started)"
                )
            else:
                log(
                    f"background NeRF map build failed (exit code {self.process.exitcode}; "
                    f"see {self.log_path}): the part builds its maps itself"
                )
        return self.process.exitcode == 0

    def stop(self) -> None:
        """Ends the build if it still runs."""
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5.0)


def run_suite(
    suite: SuiteConfig,
    out_dir: PathLike,
    workers: Optional[int] = None,
    address: Optional[str] = None,
    quick: bool = False,
    progress: bool = True,
    command: str = "",
    html_replays: bool = False,
    log: Log = print,
    episode_fn: Optional["EpisodeFn"] = None,
    background_maps: bool = True,
    map_job: MapJob = build_maps,
) -> Path:
    """Runs (or resumes) every part in order; returns OUT/REPORT.md.

    `episode_fn` replaces `runner.run_spec` (tests inject cheap episodes with it).

    Every part's directory is checked (and its campaign.json written) before the first
    episode runs, so a part with other settings than its directory's stops the suite at once.
    An interrupted part (Ctrl-C) stops the suite after writing the reports: KeyboardInterrupt.

    With `background_maps`, the maps that NeRF parts after the first part lack are built in
    the background while the parts before them run (`BackgroundMaps`, output in
    OUT/map_build.log; `map_job` replaces its job in tests).
    """
    from nerfcbf_drake.campaign.runner import check_settings

    out_dir = Path(out_dir)
    configs = part_configs(suite, out_dir, workers, address, quick)
    for _, config in configs:
        Path(config.out).mkdir(parents=True, exist_ok=True)
        check_settings(config, config.out)
    builder = None
    if background_maps and configs and "nerf" not in configs[0][1].predictors:
        # Waited for before the first NeRF part, so no part ever builds a map beside it.
        later = missing_maps([c for _, c in configs])
        if later:
            builder = BackgroundMaps(later, out_dir / MAP_LOG, job=map_job)
            log(
                f"building the NeRF maps of {len(later)} later part(s) in the background "
                f"(log: {out_dir / MAP_LOG})"
            )
    try:
        return _run_parts(
            suite, configs, out_dir, progress, command, html_replays, log, episode_fn, builder
        )
    finally:
        if builder is not None:
            builder.stop()


def _run_parts(
    suite: SuiteConfig,
    configs: Sequence[PartConfig],
    out_dir: Path,
    progress: bool,
    command: str,
    html_replays: bool,
    log: Log,
    episode_fn: Optional["EpisodeFn"],
    builder: Optional[BackgroundMaps],
) -> Path:
    from nerfcbf_drake.campaign.report import write_report
    from nerfcbf_drake.campaign.results import read_results
    from nerfcbf_drake.campaign.runner import run_campaign

    walls: Dict[str, float] = {}
    for part, config in configs:
        if builder is not None and "nerf" in config.predictors:
            builder.wait(log)
        log(f"suite part '{part.name}': {config.episodes} episodes into {config.out}")
        before = {r["episode_id"]: r["finished_at"] for r in read_results(config.out).to_pylist()}
        start = time.perf_counter()
        interrupted = None
        try:
            run_campaign(config, progress=progress, episode_fn=episode_fn)
        except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: the reports, then stop.
            interrupted = e
        rows = read_results(config.out).to_pylist()
        if any(before.get(r["episode_id"]) != r["finished_at"] for r in rows):
            # (A resumed part that ran nothing has no wall time of its own.)
            walls[part.name] = time.perf_counter() - start
        write_report(
            config,
            rows,
            config.out,
            command=f"{command}  # part {part.name}" if command else "",
            wall_seconds=walls.get(part.name),
            html_replays=html_replays,
        )
        write_suite_report(suite, configs, out_dir, command=command, walls=walls)
        if interrupted is not None:
            # The suite stops too, with the reports of what finished; the same signal.
            raise Interrupted(
                f"suite interrupted in part '{part.name}'", interrupt_signal(interrupted)
            )
    return out_dir / REPORT


def settings_text(part: SuitePart, config: CampaignConfig) -> str:
    """The settings column of a part: its description, then what its episodes are."""
    from nerfcbf_drake.campaign.config import FAMILIES

    cbf = config.run.cbf
    scenes = ", ".join(Path(s).stem for s in config.scenes) if config.scenes else "room1"
    families = (
        "all 7 families" if list(config.families) == list(FAMILIES) else "/".join(config.families)
    )
    # The robots whose barrier weighs the velocity (beta): their models carry one.
    velocity = [
        r
        for r, run in zip(config.robots, resolved_runs(config))
        if run.make_robot().model.has_velocity_state
    ]
    text = (
        f"{config.controller}; {'/'.join(config.robots)}; "
        f"{'/'.join(config.predictors)}; {scenes}; {families}; "
        f"{config.episode_seconds:g} s; rig {per_robot(config, lambda r: r.rig)}; "
        f"d_c {per_robot(config, lambda r: r.cbf.d_c)}, α {cbf.alpha:g}"
        + (
            f", β {per_robot(dataclasses.replace(config, robots=velocity), lambda r: r.cbf.beta)}"
            if velocity
            else ""
        )
    )
    if config.controller == "nerf-navigation":
        text += (
            f"; {config.nerf_nav.first_iterations}/{config.nerf_nav.replan_iterations} iterations"
        )
    return f"{part.description}: {text}" if part.description else text


def part_summary(rows: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    """A part's row of the suite report from its results rows (failed episodes apart)."""
    import numpy as np

    from nerfcbf_drake.campaign.report import clopper_pearson_upper

    ok = [r for r in rows if r["status"] == "ok"]
    n, k = len(ok), sum(bool(r["collided"]) for r in ok)

    def col(name):
        return np.array([r[name] for r in ok if r[name] is not None], dtype=float)

    def stat(fn, name):
        values = col(name)
        values = values[np.isfinite(values)]
        return float(fn(values)) if len(values) else math.nan

    return {
        "episodes": n,
        "failed": len(rows) - n,
        "collisions": k,
        "upper95": clopper_pearson_upper(k, n),
        "min_clearance": stat(np.min, "min_true_clearance_m"),
        "median_clearance": stat(np.median, "min_true_clearance_m"),
        "min_depth": stat(np.min, "min_true_depth_m"),
        "mean_intervention": stat(np.mean, "mean_intervention"),
        "intervened_fraction": stat(np.mean, "intervened_fraction"),
        "clear_intervened_fraction": (
            float(col("clear_intervened_steps").sum() / col("clear_steps").sum())
            if n and col("clear_steps").sum()
            else math.nan
        ),
        "infeasible_steps": int(col("infeasible_steps").sum()) if n else 0,
        "step_ms_p50": stat(np.median, "step_ms_p50"),
        "step_ms_max": stat(np.max, "step_ms_max"),
    }


# Episode fields that must agree for two parts' rows to be the same episode run two ways.
PAIR_KEYS = (
    "episode_id",
    "scene",
    "plant",
    "predictor",
    "family",
    "controller",
    "seed",
    "start_x",
    "start_y",
    "start_z",
    "start_yaw",
    "boxes_json",
)
# (results column, report label) of each metric `paired_comparison` compares.
PAIRED_METRICS = (
    ("mean_intervention", "mean ‖u−u0‖"),
    ("intervened_fraction", "intervened (fraction of steps)"),
    ("clear_intervened_fraction", "intervened while clear (> 0.5 m)"),
    ("chatter_p90", "chatter p90"),
    ("gap_p95", "optimality gap p95"),
    ("infeasible_steps", "infeasible steps"),
    ("fault_steps", "fault steps"),
    ("min_true_clearance_m", "min true clearance (m)"),
    ("min_true_depth_m", "min true depth (m)"),
)


def paired_comparison(
    rows_a: Sequence[Mapping[str, Any]], rows_b: Sequence[Mapping[str, Any]]
) -> Dict[str, Any]:
    """Part A against part B over the episodes both ran identically (`PAIR_KEYS` equal, both
    ok): per `PAIRED_METRICS` column the means of A and B and the mean difference A - B with
    its 95 % confidence half-width (normal approximation over the pairs), plus each part's
    collisions on those episodes. Keys: n, collisions_a, collisions_b, metrics {column:
    (mean_a, mean_b, mean_diff, half_width)}."""
    import numpy as np

    def key(r):
        return tuple(r.get(k) for k in PAIR_KEYS)

    b_by_key = {key(r): r for r in rows_b if r["status"] == "ok"}
    pairs = [(a, b_by_key[key(a)]) for a in rows_a if a["status"] == "ok" and key(a) in b_by_key]
    metrics: Dict[str, Tuple[float, ...]] = {}
    out = {
        "n": len(pairs),
        "collisions_a": sum(bool(a["collided"]) for a, _ in pairs),
        "collisions_b": sum(bool(b["collided"]) for _, b in pairs),
        "metrics": metrics,
    }
    for column, _ in PAIRED_METRICS:
        values = np.array(
            [
                (a[column], b[column])
                for a, b in pairs
                if a.get(column) is not None and b.get(column) is not None
            ],
            dtype=float,
        ).reshape(-1, 2)
        values = values[np.all(np.isfinite(values), axis=1)]
        if not len(values):
            metrics[column] = (math.nan,) * 4
            continue
        diff = values[:, 0] - values[:, 1]
        half = 1.96 * float(diff.std(ddof=1)) / math.sqrt(len(diff)) if len(diff) > 1 else math.nan
        metrics[column] = (
            float(values[:, 0].mean()),
            float(values[:, 1].mean()),
            float(diff.mean()),
            half,
        )
    return out


def _comparison_lines(suite: SuiteConfig, configs: Sequence[PartConfig]) -> List[str]:
    """The report's "Paired comparisons" section (empty without `compare_with`)."""
    from nerfcbf_drake.campaign.report import _f, markdown_table
    from nerfcbf_drake.campaign.results import TABLE, read_results

    outs = {part.name: Path(config.out) for part, config in configs}
    lines: List[str] = []
    for part in suite.parts:
        if not part.compare_with:
            continue
        a_dir, b_dir = outs[part.name], outs[part.compare_with]
        if not lines:
            lines += [
                "## Paired comparisons",
                "",
                "Each pair: the same episode (same id, cell, start pose, seed and boxes) "
                "run by both parts; A − B is the mean per-episode difference with its "
                "95 % confidence half-width (normal approximation over the pairs).",
                "",
            ]
        title = f"### {part.name} (A) against {part.compare_with} (B)"
        if not ((a_dir / TABLE).is_file() and (b_dir / TABLE).is_file()):
            lines += [title, "", "Not run yet.", ""]
            continue
        c = paired_comparison(read_results(a_dir).to_pylist(), read_results(b_dir).to_pylist())
        lines += [
            title,
            "",
            f"{c['n']} paired episodes; collisions: A {c['collisions_a']}, B {c['collisions_b']}.",
            "",
        ]
        rows = []
        for column, label in PAIRED_METRICS:
            mean_a, mean_b, diff, half = c["metrics"][column]
            rows.append([label, _f(mean_a), _f(mean_b), f"{_f(diff)} ± {_f(half)}"])
        lines += markdown_table(["metric", "A", "B", "A − B (95 %)"], rows)
        lines.append("")
    return lines


# The suite report's columns, one row per part.
SUITE_HEADER = (
    "part",
    "settings",
    "n",
    "collisions",
    "95 % upper",
    "min clearance (m): min / median",
    "min true depth (m)",
    "mean ‖u−u0‖",
    "intervened",
    "intervened while clear",
    "infeasible steps",
    "step ms p50 / max",
    "failed",
    "wall s (this run)",
    "report",
)


def write_suite_report(
    suite: SuiteConfig,
    configs: Sequence[PartConfig],
    out_dir: PathLike,
    command: str = "",
    walls: Optional[Dict[str, float]] = None,
) -> Path:
    """OUT/REPORT.md: one row per part (parts not run yet say so), with links to each part's
    REPORT.md and figures. Reads each part's results table, so it is right after a resume."""
    from nerfcbf_drake.campaign.report import markdown_table, write_markdown

    out_dir = Path(out_dir)
    walls = walls or {}
    lines = _suite_intro(suite, command)
    rows = [_part_row(part, config, out_dir, walls.get(part.name)) for part, config in configs]
    lines += markdown_table(SUITE_HEADER, rows)
    lines.append("")
    lines += _comparison_lines(suite, configs)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / REPORT
    with full_disk_says(
        path,
        "each part's episodes.jsonl and results.parquet; rerun the same command once there "
        "is space to bring the reports up to date (finished episodes are skipped)",
    ):
        write_markdown(path, lines)
    return path


def _suite_intro(suite: SuiteConfig, command: str) -> List[str]:
    """The suite report's title, description, command and how to read its table."""
    lines = ["# Campaign suite report", ""]
    if suite.description:
        lines += [suite.description.strip(), ""]
    if command:
        lines += ["Made by:", "", "```bash", command, "```", ""]
    lines += [
        "One row per part; each part is a campaign in its own directory with its own "
        "REPORT.md (per cell: scene × plant × predictor × family) and figures. *n* is the "
        "part's ok episodes; *collisions* are swept-path ones, scored by ground truth; the "
        "bound is the two-sided 95 % Clopper-Pearson upper limit on the collision "
        "probability. Clearance and depth are true ones (min over the part's episodes, "
        "then the median episode's). *Intervened* is the mean over episodes of the "
        "fraction of steps the filter changed the nominal; *while clear*: of the steps "
        "with true clearance > 0.5 m, pooled. Step ms: the median episode's p50 and the "
        "worst step. Timings (step ms, wall) depend on the machine's load; nothing else does.",
        "",
    ]
    return lines


def _part_row(
    part: SuitePart, config: CampaignConfig, out_dir: Path, wall: Optional[float]
) -> List[str]:
    """A part's row of the suite report (`SUITE_HEADER`), from its results table."""
    from nerfcbf_drake.campaign.report import _f, _pct
    from nerfcbf_drake.campaign.results import TABLE, read_results

    part_dir = Path(config.out)
    rel = os.path.relpath(part_dir, out_dir)
    settings = settings_text(part, config)
    if not (part_dir / TABLE).is_file():
        return [part.name, settings, "not run yet"] + [""] * (len(SUITE_HEADER) - 3)
    s = part_summary(read_results(part_dir).to_pylist())
    links = f"[REPORT.md]({rel}/{REPORT})"
    for fig in ("min_clearance.png", "step_time.png"):
        if (part_dir / fig).is_file():
            links += f", [{fig}]({rel}/{fig})"
    return [
        part.name,
        settings,
        f"{s['episodes']} of {config.episodes}",
        str(s["collisions"]),
        _pct(s["upper95"]),
        f"{_f(s['min_clearance'])} / {_f(s['median_clearance'])}",
        _f(s["min_depth"]),
        _f(s["mean_intervention"]),
        _pct(s["intervened_fraction"]),
        _pct(s["clear_intervened_fraction"]),
        str(s["infeasible_steps"]),
        f"{_f(s['step_ms_p50'], 1)} / {_f(s['step_ms_max'], 1)}",
        str(s["failed"]),
        f"{wall:.0f}" if wall is not None else "n/a",
        links,
    ]
