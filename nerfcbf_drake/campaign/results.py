"""The results of a campaign: one row per episode, a journal and a Parquet table.

Every finished episode (ok or failed) is appended to `episodes.jsonl` at once (one JSON line,
flushed and fsync'ed), so a killed driver loses nothing that finished; `results.parquet` is
rewritten from all rows through a temporary file and an atomic rename, so it is always a
complete table of what had finished when it was written. A full disk stops a write with an
`OutputError` and loses nothing written before: the journal keeps whole lines only. On
resume the journal and the table are merged (the last row of an episode wins; a torn last
journal line is cut off).

The columns (`SCHEMA`) are documented in docs/campaigns.md.
"""

import json
import logging
import math
import os
import socket
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from nerfcbf_drake.errors import OutputError, UserError, is_disk_full, one_line
from nerfcbf_drake.evaluation.intervention import (
    chatter_summary,
    command_chatter,
    command_names_of,
)
from nerfcbf_drake.outputs import PathLike

if TYPE_CHECKING:
    import pyarrow as pa

    from nerfcbf_drake.campaign.generator import EpisodeSpec

JOURNAL = "episodes.jsonl"
TABLE = "results.parquet"

_log = logging.getLogger(__name__)

# (column, pyarrow type name, description); the docs table is generated from this list.
COLUMNS = (
    ("episode_id", "int64", "episode index i in the campaign (0-based)"),
    ("scene", "string", "scene name (the file's stem)"),
    ("scene_path", "string", "scene file ('' for the shipped Room1)"),
    ("plant", "string", "the robot: single, double, dubins, quadrotor or diff-drive"),
    ("predictor", "string", "foresight: ground-truth or nerf"),
    ("family", "string", "nominal family (docs/campaigns.md)"),
    ("controller", "string", "safety system (visual-cbf, ...)"),
    ("repetition", "int64", "repetition of the (scene, plant, predictor, family) cell"),
    ("seed", "int64", "the episode's run seed (CBF candidates, SLAM)"),
    ("start_x", "float64", "start pose x, m"),
    ("start_y", "float64", "start pose y, m"),
    ("start_z", "float64", "start pose z, m"),
    ("start_yaw", "float64", "start yaw, rad"),
    ("boxes", "int64", "boxes put into the scene after mapping (campaign.boxes; 0: none)"),
    (
        "boxes_in_way",
        "int64",
        "of them, in the robot's way (the body on the nominal path would touch them)",
    ),
    ("boxes_json", "string", "the boxes, JSON: [{center, size, yaw, in_way}, ...] ('[]': none)"),
    ("status", "string", "ok, or failed (error says why: exception, timeout, crash)"),
    ("error", "string", "the failure's message ('' when ok)"),
    (
        "collided",
        "bool",
        "swept-path collision (the body sphere along the path between "
        "logged states touched the mesh); null when failed",
    ),
    ("first_collision_t", "float64", "time of the first colliding step, s (NaN if none)"),
    ("min_true_clearance_m", "float64", "least true clearance along the swept path, m"),
    ("tick_min_true_clearance_m", "float64", "least true clearance at the logged ticks, m"),
    ("min_true_depth_m", "float64", "least true min depth of the camera image, m"),
    ("mean_intervention", "float64", "mean ‖u − u0‖ over the steps"),
    ("max_intervention", "float64", "max ‖u − u0‖"),
    (
        "max_intervention_while_far",
        "float64",
        "max ‖u − u0‖ while the front camera's true min depth > 0.5 m",
    ),
    ("intervened_fraction", "float64", "fraction of steps where the filter changed u0"),
    (
        "far_intervened_fraction",
        "float64",
        "fraction of the steps with the front camera's true min depth > 0.5 m "
        "where the filter changed u0 (NaN if none; a robot reversing towards a wall counts)",
    ),
    (
        "clear_intervened_fraction",
        "float64",
        "fraction of the steps with true clearance > 0.5 m where the filter changed u0 "
        "(NaN if none): intervention while far from everything",
    ),
    ("clear_steps", "int64", "steps with true clearance > 0.5 m"),
    ("clear_intervened_steps", "int64", "of them, steps where the filter changed u0"),
    ("max_intervention_while_clear", "float64", "max ‖u − u0‖ while the true clearance > 0.5 m"),
    (
        "chatter_pairs",
        "int64",
        "consecutive step pairs that both intervened with the nominal unchanged",
    ),
    ("chatter_p50", "float64", "‖u_t − u_t−1‖ over those pairs, median (NaN if none)"),
    ("chatter_p90", "float64", "‖u_t − u_t−1‖ over those pairs, 90th percentile"),
    ("chatter_max", "float64", "‖u_t − u_t−1‖ over those pairs, max"),
    ("chatter_json", "string", "the pairs' ‖u_t − u_t−1‖, JSON (pooled by the report)"),
    (
        "gap_steps",
        "int64",
        "steps whose optimality gap was measured (run.gap_steps; ground truth only; 0: off)",
    ),
    (
        "gap_p50",
        "float64",
        "optimality gap (‖u − u0‖ − least certified on the grid) / ‖u0‖, median",
    ),
    ("gap_p95", "float64", "optimality gap, 95th percentile"),
    ("gap_max", "float64", "optimality gap, max"),
    ("gap_json", "string", "the measured steps' gaps, JSON (pooled by the report)"),
    ("infeasible_steps", "int64", "steps where no candidate satisfied the CBF (braked)"),
    (
        "fault_steps",
        "int64",
        "steps braked on a fault (tracking unhealthy, bad image, late frame, ...)",
    ),
    (
        "tracking_lost_steps",
        "int64",
        "steps where the tracker's health said not ok (0 with ground-truth foresight)",
    ),
    ("ended_braked", "bool", "the last step braked (infeasible or a fault)"),
    (
        "last_second_travel_m",
        "float64",
        "true path length of the last 1 s, m (near 0: the robot ended stopped)",
    ),
    ("path_length_m", "float64", "true path length of the whole episode, m"),
    ("end_x", "float64", "true pose x at the last logged step, m"),
    ("end_y", "float64", "true pose y at the last logged step, m"),
    ("end_yaw", "float64", "true yaw at the last logged step, rad"),
    (
        "unverified_steps",
        "int64",
        "steps whose view the tracker could not verify (it reached "
        "space the map never observed; dead reckoning); 0 with "
        "ground-truth foresight",
    ),
    (
        "window_moves",
        "int64",
        "times the NeRF map grew past the grid its build covered (a dense map's window "
        "moved, a block map's grid extended: NerfMap.cover); 0 with ground-truth foresight",
    ),
    ("steps", "int64", "control steps logged"),
    ("step_ms_p50", "float64", "filter step time, median, ms"),
    ("step_ms_p95", "float64", "filter step time, 95th percentile, ms"),
    ("step_ms_p99", "float64", "filter step time, 99th percentile, ms"),
    ("step_ms_max", "float64", "filter step time, max, ms"),
    *(
        (f"{part}_{stat}", "float64", f"{what}, {label}, ms{note}")
        for part, what, note in (
            ("loop_total_ms", "control step from sensing to command", ""),
            ("loop_sensing_ms", "its image reads (renders)", ""),
            ("loop_tracking_ms", "its tracking and health", " (null: ground truth)"),
            ("loop_handoff_ms", "its keyframe hand-off", " (null: ground truth)"),
            ("loop_foresight_ms", "its foresight renders", ""),
            ("loop_search_ms", "its candidate search beside foresight", ""),
        )
        for stat, label in (("p50", "median"), ("p95", "p95"), ("p99", "p99"), ("max", "max"))
    ),
    (
        "mapping_keyframes_fused",
        "int64",
        "keyframes the online map inserted and fused; 0 without online mapping",
    ),
    (
        "mapping_training_steps_per_s",
        "float64",
        "online mapping's refinement steps per wall second of the simulation (null: none)",
    ),
    (
        "tracking_ate_rmse_m",
        "float64",
        "position error of the state estimate, RMSE, m (0 with ground-truth foresight)",
    ),
    ("tracking_max_error_m", "float64", "position error of the state estimate, max, m"),
    (
        "tracking_error_p99_m",
        "float64",
        "the low-level controller's tracking error (true body origin to the top-level "
        "model's position) over the logged ticks, p99, m (null: a robot whose plant is its model)",
    ),
    ("tracking_error_max_m", "float64", "the low-level controller's tracking error, max, m"),
    ("sim_seconds", "float64", "simulated seconds"),
    ("sim_wall_seconds", "float64", "wall seconds of the simulation alone"),
    ("wall_seconds", "float64", "wall seconds of the episode (build, simulate, score)"),
    ("worker", "string", "host:pid that ran the episode"),
    ("finished_at", "float64", "when the driver recorded the row, Unix seconds"),
)
# The control step's wall-clock columns (`timing.loop_timing_summary`'s keys).
LOOP_COLUMNS = tuple(name for name, _, _ in COLUMNS if name.startswith("loop_"))
FAR_DEPTH_M = 0.5  # As evaluation.FAR_DEPTH_M: far by the front camera's true min depth.
FAR_CLEARANCE_M = 0.5  # As evaluation.FAR_CLEARANCE_M: far by the true clearance.
LAST_SECOND_S = 1.0  # The window of `last_second_travel_m`.
# One results row: column name -> value (None: not recorded).
Row = dict[str, Any]


def schema() -> "pa.Schema":
    """The results table's pyarrow schema (`COLUMNS`)."""
    import pyarrow as pa

    types = {
        "int64": pa.int64(),
        "float64": pa.float64(),
        "string": pa.string(),
        "bool": pa.bool_(),
    }
    return pa.schema([(name, types[kind]) for name, kind, _ in COLUMNS])


def worker_name() -> str:
    """This process as host:pid (the `worker` column)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _base_row(spec: "EpisodeSpec") -> Row:
    return {
        "episode_id": spec.episode_id,
        "scene": spec.scene_name,
        "scene_path": spec.scene,
        "plant": spec.dynamics,
        "predictor": spec.predictor,
        "family": spec.family,
        "repetition": spec.repetition,
        "seed": spec.seed,
        "start_x": spec.start[0],
        "start_y": spec.start[1],
        "start_z": spec.start[2],
        "start_yaw": spec.start[3],
        "boxes": len(spec.boxes),
        "boxes_in_way": sum(bool(b.get("in_way")) for b in spec.boxes),
        "boxes_json": json.dumps(spec.boxes),
        "worker": worker_name(),
    }


def failed_row(
    spec: "EpisodeSpec", controller: str, error: object, wall_seconds: float = math.nan
) -> Row:
    """The row of an episode that did not finish."""
    row: Row = {name: None for name, _, _ in COLUMNS}
    row.update(_base_row(spec))
    row.update(
        controller=controller, status="failed", error=str(error)[:2000], wall_seconds=wall_seconds
    )
    return row


def episode_row(
    spec: "EpisodeSpec",
    controller: str,
    metrics: Mapping[str, Any],
    table: Mapping[str, np.ndarray],
    wall_seconds: float,
) -> Row:
    """The row of a finished episode from `run_episode`'s metrics and the logged table."""
    row: Row = {name: None for name, _, _ in COLUMNS}
    row.update(_base_row(spec))
    t_hit = metrics.get("first_collision_t")
    row.update(
        controller=controller,
        status="ok",
        error="",
        collided=bool(metrics["collided"]),
        first_collision_t=math.nan if t_hit is None else float(t_hit),
        min_true_clearance_m=metrics["min_true_clearance_m"],
        tick_min_true_clearance_m=metrics["tick_min_true_clearance_m"],
        min_true_depth_m=metrics["min_true_depth_m"],
        mean_intervention=metrics["mean_intervention"],
        max_intervention=metrics["max_intervention"],
        max_intervention_while_far=metrics["max_intervention_while_far"],
    )
    row.update(_intervention_columns(metrics, table))
    row.update(_run_columns(metrics, table))
    row.update(_cost_columns(metrics, table, wall_seconds))
    return row


def _intervention_columns(metrics: Mapping[str, Any], table: Mapping[str, np.ndarray]) -> Row:
    """How often and how much the filter intervened (near and clear of surfaces), its
    chatter and its optimality gap."""
    intervened = np.asarray(table["intervened"], float) > 0.5
    far = np.asarray(table["true_min_depth"], float) > FAR_DEPTH_M
    clear = np.asarray(table["true_clearance"], float) > FAR_CLEARANCE_M
    chatter = command_chatter(table, command_names_of(table))
    gaps = metrics.get("gap_values") or []
    return dict(
        intervened_fraction=float(intervened.mean()),
        far_intervened_fraction=float(intervened[far].mean()) if far.any() else math.nan,
        clear_intervened_fraction=float(intervened[clear].mean()) if clear.any() else math.nan,
        clear_steps=int(clear.sum()),
        clear_intervened_steps=int((intervened & clear).sum()),
        max_intervention_while_clear=(
            float(np.max(np.asarray(table["intervention"], float)[clear])) if clear.any() else 0.0
        ),
        **chatter_summary(chatter),
        chatter_json=json.dumps([round(float(v), 5) for v in chatter]),
        gap_steps=int(metrics.get("gap_steps", 0)),
        gap_p50=metrics.get("gap_p50", math.nan),
        gap_p95=metrics.get("gap_p95", math.nan),
        gap_max=metrics.get("gap_max", math.nan),
        gap_json=json.dumps(gaps),
    )


def _run_columns(metrics: Mapping[str, Any], table: Mapping[str, np.ndarray]) -> Row:
    """How the run went: infeasible and fault steps, tracking losses, how it ended, where it
    went, and the map's unverified steps and window moves."""
    infeasible = np.asarray(table["infeasible"], float) > 0.5
    fault = (
        np.asarray(table["fault"], float) > 0.5
        if "fault" in table
        else np.zeros(len(infeasible), bool)
    )
    health = np.asarray(table.get("slam_tracking_ok", np.full(len(infeasible), np.nan)), float)
    t = np.asarray(table["t"], float)
    xyz = np.stack([np.asarray(table[k], float) for k in ("x", "y", "z")], axis=1)
    last = t >= t[-1] - LAST_SECOND_S - 1e-9
    return dict(
        infeasible_steps=int(metrics["infeasible_steps"]),
        steps=int(metrics["steps"]),
        fault_steps=int(fault.sum()),
        tracking_lost_steps=int(np.sum(health < 0.5)),
        ended_braked=bool(infeasible[-1] or fault[-1]),
        last_second_travel_m=float(np.linalg.norm(np.diff(xyz[last], axis=0), axis=1).sum()),
        path_length_m=float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum()),
        end_x=float(xyz[-1, 0]),
        end_y=float(xyz[-1, 1]),
        end_yaw=float(np.asarray(table["yaw"], float)[-1]),
        unverified_steps=int(
            np.sum(np.asarray(table.get("slam_unverified", np.zeros(len(infeasible))), float) > 0.5)
        ),
        window_moves=int(
            np.nan_to_num(
                np.nanmax(
                    np.r_[0.0, np.asarray(table.get("slam_window_moves", np.zeros(1)), float)]
                )
            )
        ),
    )


def _cost_columns(
    metrics: Mapping[str, Any], table: Mapping[str, np.ndarray], wall_seconds: float
) -> Row:
    """What the run cost: the control step's times and parts, the mapping's work, the
    estimate's error, the simulated and wall seconds."""
    step_ms = np.asarray(table["compute_ms"], float)
    return dict(
        step_ms_p50=float(np.percentile(step_ms, 50)),
        step_ms_p95=float(np.percentile(step_ms, 95)),
        step_ms_p99=float(np.percentile(step_ms, 99)),
        step_ms_max=float(step_ms.max()),
        **{k: _or_nan(metrics.get(k)) for k in LOOP_COLUMNS},
        mapping_keyframes_fused=int(metrics.get("mapping_keyframes_fused") or 0),
        mapping_training_steps_per_s=_or_nan(metrics.get("mapping_training_steps_per_s")),
        tracking_ate_rmse_m=metrics["tracking_ate_rmse_m"],
        tracking_max_error_m=metrics["tracking_max_error_m"],
        # Only a robot that tracks its model has them (null otherwise, as in older runs).
        tracking_error_p99_m=metrics.get("tracking_error_p99_m"),
        tracking_error_max_m=metrics.get("tracking_error_max_m"),
        sim_seconds=metrics["sim_seconds"],
        sim_wall_seconds=metrics["wall_seconds"],
        wall_seconds=wall_seconds,
    )


def _or_nan(value: Optional[float]) -> float:
    return math.nan if value is None else float(value)


def _clean(value):
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    return value


class ResultStore:
    """The rows of one campaign directory: journal + table (see the module docstring).

    A write that a full disk stops raises `OutputError` naming the file and what is kept: a
    journal line is cut back off (the journal keeps whole lines only), a table's temporary
    file is removed (results.parquet stays the last one written)."""

    def __init__(self, out_dir: PathLike) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.rows = load_rows(self.out_dir)
        journal = self.out_dir / JOURNAL
        self._journal = open(journal, "ab", buffering=0)
        size = os.fstat(self._journal.fileno()).st_size
        if size:
            with open(journal, "rb") as f:
                f.seek(size - 1)
                torn = f.read(1) != b"\n"
            if torn:  # A kill mid-write: cut the torn line off, so the next one starts clean.
                with open(journal, "rb") as f:
                    data = f.read()
                os.ftruncate(self._journal.fileno(), data.rfind(b"\n") + 1)

    def finished(self) -> set[int]:
        """Episode ids whose last row is ok (a resumed campaign skips them)."""
        return {i for i, row in self.rows.items() if row.get("status") == "ok"}

    def add(self, row: Mapping[str, Any]) -> None:
        """Journals `row` (flushed and fsync'ed) and keeps it; `OutputError` on a full disk."""
        row = {k: _clean(v) for k, v in row.items()}
        row["finished_at"] = time.time()
        line = (json.dumps(row) + "\n").encode()
        fd = self._journal.fileno()
        size = os.fstat(fd).st_size
        try:
            view = memoryview(line)
            while view:
                view = view[self._journal.write(view) :]
            os.fsync(fd)
        except OSError as e:
            os.ftruncate(fd, size)  # Whole lines only.
            if is_disk_full(e):
                raise OutputError(
                    f"no space left on device writing {self.out_dir / JOURNAL} (episode "
                    f"{row['episode_id']}); kept {self.out_dir / JOURNAL} with every episode "
                    "before it; rerun the same command to resume once there is space"
                ) from None
            raise
        self.rows[int(row["episode_id"])] = row  # Journaled: the table may hold it.

    def write_table(self) -> Path:
        """Rewrites results.parquet atomically from every row; returns its path."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        names = [name for name, _, _ in COLUMNS]
        ordered = [self.rows[i] for i in sorted(self.rows)]
        columns = {n: [row.get(n) for row in ordered] for n in names}
        table = pa.table(columns, schema=schema())
        path = self.out_dir / TABLE
        tmp = path.with_name(f".{TABLE}.{os.getpid()}.tmp")
        try:
            pq.write_table(table, tmp)
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            if is_disk_full(e):
                raise OutputError(
                    f"no space left on device writing {path}; kept {self.out_dir / JOURNAL} "
                    f"({len(self.rows)} episodes; {path} is the table written before)"
                ) from None
            raise
        return path

    def close(self) -> None:
        """Closes the journal."""
        self._journal.close()


def load_rows(out_dir: PathLike) -> dict[int, Row]:
    """{episode id: row} of a campaign directory, read only: the table's rows, then the
    journal's (the last row of an episode wins; a torn journal line is skipped)."""
    out_dir = Path(out_dir)
    rows: dict[int, Row] = {}
    table = out_dir / TABLE
    if table.is_file():
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            for row in pq.read_table(table).to_pylist():
                rows[int(row["episode_id"])] = row
        except (pa.ArrowException, KeyError, TypeError, ValueError) as e:
            raise UserError(
                f"{table} is not a campaign results table ({one_line(e)}); move it away and "
                f"it is rebuilt from {JOURNAL}"
            ) from None
    journal = out_dir / JOURNAL
    if journal.is_file():
        skipped = 0
        with open(journal, "rb") as f:
            for line in f:
                try:
                    row = json.loads(line)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    row = None  # A line torn by a kill mid-write.
                if not (isinstance(row, dict) and type(row.get("episode_id")) is int):
                    skipped += line.strip() != b""
                    continue
                rows[row["episode_id"]] = row
        if skipped:
            _log.warning("%s: %d lines that are not episode rows were skipped", journal, skipped)
    return rows


def read_results(out_dir: PathLike) -> "pa.Table":
    """The results table of a campaign directory as a pyarrow Table (journal rows merged);
    reads only."""
    import pyarrow as pa

    rows = load_rows(out_dir)
    names = [name for name, _, _ in COLUMNS]
    ordered = [rows[i] for i in sorted(rows)]
    return pa.table({n: [row.get(n) for row in ordered] for n in names}, schema=schema())


# Columns that depend on the machine's load or the run, not on the episode.
TIMING_COLUMNS = (
    "step_ms_p50",
    "step_ms_p95",
    "step_ms_p99",
    "step_ms_max",
    *LOOP_COLUMNS,
    "mapping_training_steps_per_s",
    "sim_wall_seconds",
    "wall_seconds",
    "worker",
    "finished_at",
)


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def compare(
    a_rows: Iterable[Mapping[str, Any]],
    b_rows: Iterable[Mapping[str, Any]],
    ignore: Sequence[str] = TIMING_COLUMNS,
    common_only: bool = False,
) -> list[tuple[int, Optional[str], Any, Any]]:
    """Differences between two campaigns' results, episode by episode, timings aside.

    Args:
        a_rows, b_rows: results rows (dicts, as `read_results(dir).to_pylist()`).
        ignore: columns not compared.
        common_only: compare only the episodes both hold (episode i of a campaign is the same
            whatever its episode count), else an episode in one only is a difference.

    Returns:
        [(episode_id, column, a value, b value)]: empty when every compared value is equal
        (floats exactly; NaN equals NaN). A missing episode has column None.
    """
    a = {int(r["episode_id"]): r for r in a_rows}
    b = {int(r["episode_id"]): r for r in b_rows}
    out: list[tuple[int, Optional[str], Any, Any]] = []
    if not common_only:
        out += [(i, None, "present", "missing") for i in sorted(set(a) - set(b))]
        out += [(i, None, "missing", "present") for i in sorted(set(b) - set(a))]
    # A column one run predates is not compared (`compare_dirs` notes it).
    unrecorded = unrecorded_columns(a.values(), b.values())
    columns = [n for n, _, _ in COLUMNS if n not in ignore and n not in unrecorded]
    for i in sorted(set(a) & set(b)):
        out += [
            (i, c, a[i].get(c), b[i].get(c)) for c in columns if not _same(a[i].get(c), b[i].get(c))
        ]
    return out


def unrecorded_columns(
    a_rows: Iterable[Mapping[str, Any]], b_rows: Iterable[Mapping[str, Any]]
) -> dict[str, str]:
    """{column: "A" or "B"}: the columns one run recorded in none of its rows while the other
    did in some (a run written before the column was added to the table), which `compare`
    leaves out."""
    a_rows, b_rows = list(a_rows), list(b_rows)

    def recorded(rows: list[Mapping[str, Any]], name: str) -> bool:
        return any(row.get(name) is not None for row in rows)

    out: dict[str, str] = {}
    for name, _, _ in COLUMNS:
        in_a, in_b = recorded(a_rows, name), recorded(b_rows, name)
        if in_a != in_b and a_rows and b_rows:
            out[name] = "B" if in_a else "A"
    return out


NOTE = "note: "  # compare_dirs' lines that are not differences start with this.


def compare_dirs(a_dir: PathLike, b_dir: PathLike, common_only: bool = False) -> list[str]:
    """`compare` of two campaign directories, or of two suite directories part by part
    (subdirectories holding a results table); returns one line per difference, and a line
    starting with `NOTE` per part where one run records columns the other predates. With
    `common_only`, only the parts and episodes both hold are compared."""
    a_dir, b_dir = Path(a_dir), Path(b_dir)
    for d in (a_dir, b_dir):
        if not d.is_dir():
            raise FileNotFoundError(f"{d} is not a directory")

    def campaigns(d: Path) -> dict[str, Path]:
        if (d / TABLE).is_file() or (d / JOURNAL).is_file():
            return {".": d}
        return {
            p.name: p
            for p in sorted(d.iterdir())
            if (p / TABLE).is_file() or (p / JOURNAL).is_file()
        }

    a_parts, b_parts = campaigns(a_dir), campaigns(b_dir)
    for d, parts in ((a_dir, a_parts), (b_dir, b_parts)):
        if not parts:
            raise UserError(
                f"{d} is not a campaign or suite directory (no {TABLE} or {JOURNAL} in it "
                "or in its subdirectories)"
            )
    if ("." in a_parts) != ("." in b_parts):
        (campaign, _), (suite, parts) = sorted(
            ((a_dir, a_parts), (b_dir, b_parts)), key=lambda d: "." not in d[1]
        )
        raise UserError(
            f"{campaign} is a campaign and {suite} a suite (its parts: "
            f"{', '.join(sorted(parts))}): compare the campaign with one part's directory"
        )
    lines = (
        []
        if common_only
        else (
            [f"part {name}: only in {a_dir}" for name in sorted(set(a_parts) - set(b_parts))]
            + [f"part {name}: only in {b_dir}" for name in sorted(set(b_parts) - set(a_parts))]
        )
    )
    for name in sorted(set(a_parts) & set(b_parts)):
        a_rows = read_results(a_parts[name]).to_pylist()
        b_rows = read_results(b_parts[name]).to_pylist()
        differences = compare(a_rows, b_rows, common_only=common_only)
        missing = unrecorded_columns(a_rows, b_rows)
        for side in ("A", "B"):
            names = sorted(c for c, s in missing.items() if s == side)
            if names:
                lines.append(
                    f"{NOTE}part {name}: {side} records no {', '.join(names)} (a run older than "
                    "these columns): not compared"
                )
        lines += [
            f"part {name}: episode {i}: "
            + (f"{va} in A, {vb} in B" if c is None else f"{c}: {va!r} vs {vb!r}")
            for i, c, va, vb in differences
        ]
    return lines
