"""Ground truth and run logs: how safe the robot really was, never fed back to control.

  * `GroundTruthEvaluator` reads the true depth image (Drake's render of the real room) and the
    true plant state, and reports the true minimum depth and the true Euclidean clearance from
    the robot's body to the room mesh.
  * `StepLogger` records one row per control step (after the filter has decided, before the
    robot moves) and turns the rows into `metrics.json` and `log.csv`.

No run is lost: `StepLogger.stream_to` writes each row to disk as it is recorded (flushed), so
a run that crashes or is killed keeps its steps; `write_run_outputs` then renames the stream to
`log.csv` and writes `metrics.json` atomically (temporary file + rename), with the run's
`status` and never a NaN or inf (JSON has none: they are written as null). A full disk loses
no more than it must: the streamed log is cut back to whole rows, metrics.json is written into
space held back for it, and the `OutputError` names what was kept. Numbers in log.csv
are the shortest text that reads back to the same float64 (`%.6g` had 1 m resolution at
10^6 m from the origin).

A run *collided* when the body sphere swept along the straight path between consecutive logged
states touches the mesh (`collision.swept_check`), not only when a logged state does: a fast
robot can tunnel through a thin wall between two ticks. A robot whose plant is not its model
(the quadrotor, the diff-drive base) moves between the ticks on its own: its true collision
body (spheres at the body's full pose) is swept along the body poses a `BodyTrajectory`
samples at 100 Hz (`collision.swept_body_check`), and its log adds the true body pose
(`body_x` ... `body_yaw`, with roll and pitch) and the tracking error per step.
"""

import csv
import io
import json
import logging
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Tuple

import numpy as np
import numpy.typing as npt
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.errors import OutputError, is_disk_full
from nerfcbf_drake.evaluation.collision import scene_distance, swept_body_check, swept_check
from nerfcbf_drake.evaluation.intervention import (
    chatter_summary,
    command_chatter,
    command_names_of,
)
from nerfcbf_drake.outputs import PathLike, SpaceReserve, atomic_writer
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.safety.barrier import min_depth
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES, depth_image_to_array
from nerfcbf_drake.scenes.mesh_distance import MeshDistance
from nerfcbf_drake.scenes.scene import Scene
from nerfcbf_drake.slam.health import SLAM_HEALTH_NAMES
from nerfcbf_drake.timing import (
    CONTROL_PERIOD_S,
    FILTER_OFFSET_S,
    FILTER_TIMING_NAMES,
    LOOP_TIMING_NAMES,
    PLANT_OFFSET_S,
    SLAM_TIMING_NAMES,
    loop_timing,
    loop_timing_summary,
)

if TYPE_CHECKING:
    from nerfcbf_drake.robots.robot import CollisionBody

# A tracked robot's true path: sample times (N,), body poses X_WB (N, 4, 4), and its collision
# spheres as (centre in the body frame, radius).
ScoredBody = Tuple[np.ndarray, np.ndarray, list]

TRUTH_NAMES = ("true_min_depth", "true_clearance")
# A tracked robot's extra log.csv columns: its true body pose at the tick and the distance
# from its body origin to the top-level model's position.
BODY_NAMES = ("body_x", "body_y", "body_z", "body_roll", "body_pitch", "body_yaw")
TRACKING_NAME = "tracking_error"
BODY_SAMPLE_PERIOD_S = 0.01  # The true body's sampling for ground-truth scoring (100 Hz).
PARTIAL_SUFFIX = ".partial"  # log.csv.partial: the rows streamed so far, renamed at the end.
# Space held for metrics.json while the log streams (`stream_run_outputs`).
RESERVE = ".metrics.json.reserve"
FAR_DEPTH_M = 0.5  # meters; "far" by the front camera's true min depth (the old measure).
FAR_CLEARANCE_M = 0.5  # meters; "far from everything" by the true clearance of the body.

_log = logging.getLogger(__name__)


# log.csv columns that time the step on this machine (wall clock), not the episode: a rerun,
# the same episode elsewhere or on a Ray worker differs in these and in nothing else.
LOG_TIMING_COLUMNS = ("compute_ms", *LOOP_TIMING_NAMES)


class GroundTruthEvaluator(LeafSystem):
    """Outputs `truth` = [true min depth (m), true clearance (m)] for the current state.

    Args:
        scene: the `scene.Scene` (its triangles give the true clearance).
        depth_max: the sensor's far range; +inf pixels count as this far.
        state_size: size of the plant state (the first three entries are the position).
        body_radius: the robot body's radius; clearance is distance to the mesh minus this.
    """

    def __init__(
        self,
        scene: Scene,
        depth_max: float,
        state_size: int,
        body_radius: float = BODY_RADIUS,
        collision: Optional["CollisionBody"] = None,
    ) -> None:
        super().__init__()
        self.set_name("ground_truth_evaluator")
        self.mesh_distance = scene_distance(scene)  # Shared by every run of `scene`.
        self._depth_max = depth_max
        self._body_radius = body_radius
        # A `robot.CollisionBody`: the clearance of its spheres at input `body_pose` (the
        # true body), instead of a sphere of body_radius about the state's position.
        self._collision = collision
        self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F()))
        self.DeclareVectorInputPort("state", state_size)
        if collision is not None:
            self.DeclareAbstractInputPort("body_pose", AbstractValue.Make(RigidTransform()))
        self.DeclareVectorOutputPort("truth", len(TRUTH_NAMES), self._calc)

    def clearance(self, position: npt.ArrayLike) -> float:
        """The body's true clearance (m) at `position` (its first three entries)."""
        return float(
            self.mesh_distance.distance(np.asarray(position)[None, :3])[0] - self._body_radius
        )

    def _calc(self, context, output):
        depth = depth_image_to_array(self.get_input_port(0).Eval(context))
        x = self.get_input_port(1).Eval(context)
        # The true image has no NaN pixels; any NaN would be a renderer fault, so count it as 0.
        true_min = float(min_depth(np.nan_to_num(depth, nan=0.0), self._depth_max)[0])
        if self._collision is None:
            clearance = self.clearance(x[:3])
        else:
            X_WB = self.GetInputPort("body_pose").Eval(context).GetAsMatrix4()
            clearance = float(self._collision.clearance(self.mesh_distance.distance, X_WB)[0])
        output.SetFromVector([true_min, clearance])


class BodyTrajectory(LeafSystem):
    """Samples input `body_pose` (the true body, X_WB) every `period` seconds into `poses`
    ((N, 4, 4)) and `times`: the continuous trajectory ground truth scores (a watcher)."""

    def __init__(self, period: float = BODY_SAMPLE_PERIOD_S) -> None:
        super().__init__()
        self.set_name("body_trajectory")
        self.times: list[float] = []
        self.poses: list[np.ndarray] = []
        self.DeclareAbstractInputPort("body_pose", AbstractValue.Make(RigidTransform()))
        self.DeclarePeriodicPublishEvent(period, 0.0, self._sample)

    def _sample(self, context):
        self.times.append(context.get_time())
        self.poses.append(self.get_input_port(0).Eval(context).GetAsMatrix4())

    def array(self) -> np.ndarray:
        """(N, 4, 4) the sampled poses."""
        return np.array(self.poses) if self.poses else np.zeros((0, 4, 4))


class StepLogger(LeafSystem):
    """Records a row per control step: state, nominal and filtered command, diagnostics, truth.

    The rows live in `self.rows` (a plain list: logging is a side effect, not system state);
    after `stream_to(path)` each row is also written to `path` as it is recorded.
    """

    def __init__(
        self, model: PlanarModel, period: float = CONTROL_PERIOD_S, tracked: bool = False
    ) -> None:
        super().__init__()
        self.set_name("step_logger")
        self.model = model
        self.period = period
        self.tracked = tracked  # Inputs `body_pose`, `tracking_error` (a tracked robot).
        self.rows: list[np.ndarray] = []
        self._stream: Optional[_RowStream] = None  # While streaming rows to disk.
        self.DeclareVectorInputPort("state", model.state_size)
        self.DeclareVectorInputPort("nominal_command", model.command_size)
        self.DeclareVectorInputPort("command", model.command_size)
        self.DeclareVectorInputPort("diagnostics", len(DIAGNOSTIC_NAMES))
        self.DeclareVectorInputPort("truth", len(TRUTH_NAMES))
        self.DeclareVectorInputPort("state_estimate", model.state_size)
        # SLAM's tracking health and map staleness (`slam_*` columns; NaN when unconnected).
        self._health_port = self.DeclareVectorInputPort("slam_health", len(SLAM_HEALTH_NAMES))
        # The control step's wall-clock parts (`timing.loop_timing`: the `loop_*` columns).
        self._slam_timing_port = self.DeclareVectorInputPort("slam_timing", len(SLAM_TIMING_NAMES))
        self._filter_timing_port = self.DeclareVectorInputPort(
            "filter_timing", len(FILTER_TIMING_NAMES)
        )
        if tracked:
            self._body_port = self.DeclareAbstractInputPort(
                "body_pose", AbstractValue.Make(RigidTransform())
            )
            self._tracking_port = self.DeclareVectorInputPort(TRACKING_NAME, 1)
        # Between the filter's decision and the robot's move.
        offset = 0.5 * (FILTER_OFFSET_S + PLANT_OFFSET_S)
        self.DeclarePeriodicPublishEvent(period, offset, self._record)

    def columns(self) -> list[str]:
        """The log's column names, in order."""
        m = self.model
        return (
            ["t"]
            + list(m.state_names)
            + list(velocity_names(m))
            + (list(BODY_NAMES) + [TRACKING_NAME] if self.tracked else [])
            + [f"nominal_{n}" for n in m.command_names]
            + [f"command_{n}" for n in m.command_names]
            + list(DIAGNOSTIC_NAMES)
            + list(TRUTH_NAMES)
            + [f"est_{n}" for n in m.state_names]
            + [f"slam_{n}" for n in SLAM_HEALTH_NAMES]
            + list(LOOP_TIMING_NAMES)
        )

    def _optional(self, port, context):
        return np.asarray(port.Eval(context)) if port.HasValue(context) else None

    def _record(self, context):
        t = round(round(context.get_time() / self.period) * self.period, 9)  # 0.3, not 0.30..04.
        values = [np.atleast_1d(self.get_input_port(i).Eval(context)) for i in range(6)]
        values.append(
            np.asarray(self._health_port.Eval(context))
            if self._health_port.HasValue(context)
            else np.full(len(SLAM_HEALTH_NAMES), np.nan)
        )
        values.append(
            loop_timing(
                self._optional(self._slam_timing_port, context),
                self._optional(self._filter_timing_port, context),
            )
        )
        # World-frame velocity over the coming step (the state's own for the double integrator).
        velocity = self.model.applied_velocity_world(values[0], values[2])[0]
        body = []
        if self.tracked:
            X_WB = self._body_port.Eval(context)
            rpy = RollPitchYaw(X_WB.rotation()).vector()
            body = [X_WB.translation(), rpy, np.atleast_1d(self._tracking_port.Eval(context))]
        self.rows.append(np.concatenate([[t], values[0], velocity] + body + values[1:]))
        if self._stream is not None:
            self._stream.append([self.rows[-1]])

    def stream_to(self, path: PathLike) -> None:
        """Writes the header and the rows so far to `path`, then each new row as it comes.

        Raises:
            OSError: `path` cannot be created or its first rows written (a full disk).
        """
        self.close_stream()
        stream = _RowStream(path, self.columns())
        try:
            stream.append(self.rows)
        except OSError:
            stream.close()
            raise
        if stream.error is not None:
            stream.close()
            raise stream.error
        self._stream = stream

    @property
    def stream_path(self) -> Optional[Path]:
        """The file the rows stream to (None when not streaming)."""
        return self._stream.path if self._stream is not None else None

    @property
    def stream_error(self) -> Optional[OSError]:
        """The OSError that stopped the stream (a full disk), or None: the stream then holds
        the first `stream_rows` rows, whole, and the rest are in `rows` only."""
        return self._stream.error if self._stream is not None else None

    @property
    def stream_rows(self) -> int:
        """The rows on disk in the stream (0 when not streaming)."""
        return self._stream.rows if self._stream is not None else 0

    def close_stream(self) -> None:
        """Closes the stream (the rows stay in memory)."""
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def table(self) -> dict[str, np.ndarray]:
        """All rows as a dict column name -> array."""
        data = np.array(self.rows) if self.rows else np.zeros((0, len(self.columns())))
        return {name: data[:, i] for i, name in enumerate(self.columns())}

    def write_csv(self, path: PathLike) -> None:
        """Writes all rows to `path` atomically (a temporary file renamed over it)."""
        with atomic_writer(path) as f:
            writer = csv.writer(f)
            writer.writerow(self.columns())
            writer.writerows(format_row(row) for row in self.rows)


def read_log(path: PathLike) -> dict[str, np.ndarray]:
    """A log.csv written by `StepLogger` as a dict column name -> float64 array, the values
    exactly as logged (`format_row` writes floats that read back to the same float64)."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        data = np.array([[float(v) for v in row] for row in reader], dtype=np.float64)
    data = data.reshape(-1, len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


class _RowStream:
    """CSV rows appended to a file, each written through to the OS at once (kill-safe). A write
    that fails (a full disk) is cut back to the last whole row, so the file stays valid CSV,
    and stops the stream: `error` holds it, `rows` counts the rows on disk."""

    def __init__(self, path: PathLike, columns: Iterable[str]) -> None:
        self.path = Path(path)
        self.error: Optional[OSError] = None
        self.rows = 0
        self._file = open(self.path, "wb", buffering=0)
        self._size = 0
        try:
            self._write(_csv_line(columns))
        except OSError:
            self.close()
            raise

    def _write(self, data):
        view = memoryview(data)
        while view:
            view = view[self._file.write(view) :]
        self._size += len(data)

    def append(self, rows):
        if self.error is not None:
            return
        for row in rows:
            try:
                self._write(_csv_line(format_row(row)))
            except OSError as e:
                self.error = e
                os.ftruncate(self._file.fileno(), self._size)  # Back to whole rows.
                _log.warning(
                    "could not write to %s (%s): it keeps the first %d steps; the others are "
                    "in memory until the run's outputs are written",
                    self.path,
                    e.strerror or e,
                    self.rows,
                )
                return
            self.rows += 1

    def close(self):
        self._file.close()


def _csv_line(cells):
    buffer = io.StringIO()
    csv.writer(buffer).writerow(cells)
    return buffer.getvalue().encode()


def format_row(row: Iterable[float]) -> list[str]:
    """CSV cells: the shortest text that reads back to the same float64 ('nan', 'inf' too)."""
    return [repr(float(v)) for v in row]


def json_safe(value: Any) -> Any:
    """`value` with every NaN or infinite float replaced by None (JSON has no NaN or inf)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_json(path: PathLike, data: Any) -> None:
    """Writes `data` as strict JSON (non-finite numbers as null), atomically."""
    with atomic_writer(path) as f:
        json.dump(json_safe(data), f, indent=2, sort_keys=True, allow_nan=False)
        f.write("\n")


def velocity_names(model: PlanarModel) -> tuple[str, ...]:
    """log.csv's columns of the world velocity over the coming step (3 for a 3-D model)."""
    return ("vel_x", "vel_y", "vel_z") if model.can_climb else ("vel_x", "vel_y")


def compute_metrics(
    table: Mapping[str, np.ndarray],
    mesh_distance: MeshDistance,
    far_depth: float = FAR_DEPTH_M,
    body_radius: float = BODY_RADIUS,
    far_clearance: float = FAR_CLEARANCE_M,
    body: Optional[ScoredBody] = None,
) -> dict[str, Any]:
    """Summary metrics of a run from `StepLogger.table()`.

    Args:
        table: the logged columns.
        mesh_distance: the scene's `MeshDistance` (e.g. `GroundTruthEvaluator.mesh_distance`),
            for the swept-path collision check.
        far_depth: the front camera's true min depth (m) beyond which a step counts as
            `*_while_far` (the old measure: a robot reversing towards a wall counts as far).
        body_radius: the body sphere's radius, meters.
        far_clearance: true clearance (m) beyond which the robot counts as clear of everything
            (`*_while_clear`, `clear_*`).
        body: (times (N,), X_WB (N, 4, 4), spheres [(centre, radius)]): a tracked robot's
            true body poses sampled between the ticks (`BodyTrajectory`) and its collision
            spheres, swept instead of the sphere of `body_radius` along the logged states.
    """
    steps = len(table["t"])
    if steps == 0:
        raise ValueError("the run logged no control steps")
    if body is not None and len(body[0]):
        times, poses, spheres = body
        swept = swept_body_check(mesh_distance, poses, spheres)
        first_t = float(times[swept.first_collision_index]) if swept.collided else math.nan
    else:
        swept = swept_check(
            mesh_distance, np.stack([table[k] for k in ("x", "y", "z")], axis=1), body_radius
        )
        first_t = float(table["t"][swept.first_collision_index]) if swept.collided else math.nan
    tracking = {}
    if TRACKING_NAME in table:
        tracking["tracking_error_max_m"] = float(np.max(table[TRACKING_NAME]))
        tracking["tracking_error_p99_m"] = float(np.percentile(table[TRACKING_NAME], 99))
    intervention = table["intervention"]
    step_ms = table["compute_ms"]
    far = table["true_min_depth"] > far_depth
    clear = np.asarray(table["true_clearance"], float) > far_clearance
    intervened = np.asarray(table["intervened"], float) > 0.5
    position_error = np.linalg.norm(
        np.stack([table[f"est_{k}"] - table[k] for k in ("x", "y", "z")], axis=1), axis=1
    )
    return {
        # The control step from sensing to command and its parts (`timing.loop_timing`).
        **loop_timing_summary(table),
        # Swept path: the body between consecutive logged states (see `collision`).
        "collided": swept.collided,
        "min_true_clearance_m": swept.min_clearance,
        "first_collision_t": first_t if swept.collided else None,
        "tick_min_true_clearance_m": swept.tick_min_clearance,
        "min_true_depth_m": float(np.min(table["true_min_depth"])),
        "final_true_depth_m": float(table["true_min_depth"][-1]),
        "final_true_clearance_m": float(table["true_clearance"][-1]),
        "max_intervention": float(np.max(intervention)),
        "mean_intervention": float(np.mean(intervention)),
        "max_intervention_while_far": float(np.max(intervention[far])) if np.any(far) else 0.0,
        "far_depth_m": far_depth,
        "max_intervention_while_clear": (
            float(np.max(intervention[clear])) if np.any(clear) else 0.0
        ),
        "clear_steps": int(np.sum(clear)),
        "clear_intervened_steps": int(np.sum(intervened & clear)),
        "far_clearance_m": far_clearance,
        **chatter_summary(command_chatter(table, command_names_of(table))),
        "intervened_steps": int(np.sum(table["intervened"] > 0.5)),
        "infeasible_steps": int(np.sum(table["infeasible"] > 0.5)),
        # Steps that braked on a fault (state, nominal, image, predictor, time budget).
        "fault_steps": int(np.sum(table["fault"] > 0.5)) if "fault" in table else 0,
        "steps": steps,
        "step_ms_median": float(np.median(step_ms)),
        "step_ms_p95": float(np.percentile(step_ms, 95)),
        "max_candidates": int(np.max(table["candidates"])),
        # Zero when the filter is handed the true state (ground-truth foresight).
        "tracking_ate_rmse_m": float(np.sqrt(np.mean(position_error**2))),
        "tracking_max_error_m": float(np.max(position_error)),
        **tracking,
    }


def stream_run_outputs(out_dir: PathLike, logger: StepLogger) -> None:
    """Starts a run's outputs in `out_dir`: space for metrics.json is held back (`RESERVE`)
    and the logger streams its rows to log.csv.partial from now on.

    Raises:
        OutputError: the disk is too full to start the log (nothing has run yet).
    """
    out_dir = Path(out_dir)
    SpaceReserve(out_dir / RESERVE)
    path = out_dir / ("log.csv" + PARTIAL_SUFFIX)
    try:
        logger.stream_to(path)
    except OSError as e:
        (out_dir / RESERVE).unlink(missing_ok=True)
        path.unlink(missing_ok=True)
        if is_disk_full(e):
            raise OutputError(
                f"no space left on device writing {path}; the run was not started"
            ) from None
        raise


def write_run_outputs(
    out_dir: PathLike,
    logger: StepLogger,
    mesh_distance: MeshDistance,
    extra: Optional[Mapping[str, Any]] = None,
    body: Optional[ScoredBody] = None,
) -> dict[str, Any]:
    """Writes `log.csv` and `metrics.json` into `out_dir`; returns the metrics dict.

    A run that logged no step still gets a metrics.json (`steps` 0, plus `extra`, e.g. its
    status). When every row reached the streamed `log.csv.partial`, it becomes log.csv by a
    rename (no space needed); otherwise log.csv is written from the rows in memory and the
    partial file removed. metrics.json is written last, into the space `stream_run_outputs`
    held back, so it is written even when the log filled the disk. `body`: as
    `compute_metrics`'s.

    Raises:
        OutputError: a full disk: log.csv could not be written (log.csv.partial is kept,
            whole rows only, and metrics.json says so: `log_file`, `log_steps`) or
            metrics.json could not; the message names the path and what was kept.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stream, streamed, stream_error = logger.stream_path, logger.stream_rows, logger.stream_error
    logger.close_stream()
    steps = len(logger.rows)
    log_path = out_dir / "log.csv"
    failed = []  # (path, error) of the writes a full disk stopped.
    kept_log = f"{log_path} ({steps} steps)"
    if stream is not None and stream_error is None and streamed == steps and stream.is_file():
        os.replace(stream, log_path)
    else:
        try:
            logger.write_csv(log_path)
        except OSError as e:
            if not is_disk_full(e):
                raise
            failed.append((log_path, e))
            kept_log = (
                f"{stream} (the first {streamed} of {steps} steps)"
                if stream is not None
                else f"no log (the {steps} steps are lost)"
            )
        else:
            if stream is not None and stream.name.endswith(PARTIAL_SUFFIX):
                stream.unlink(missing_ok=True)
    metrics: dict[str, Any] = (
        compute_metrics(logger.table(), mesh_distance, body=body) if logger.rows else {"steps": 0}
    )
    metrics.update(extra or {})
    if failed and stream is not None:
        metrics.update(log_file=stream.name, log_steps=streamed)
    (out_dir / RESERVE).unlink(missing_ok=True)  # Its space is metrics.json's.
    metrics_path = out_dir / "metrics.json"
    try:
        write_json(metrics_path, metrics)
        kept = [str(metrics_path), kept_log]
    except OSError as e:
        if not is_disk_full(e):
            raise
        failed.append((metrics_path, e))
        kept = [kept_log]
    if failed:
        status = f"; the run was {metrics['status']}" if "status" in metrics else ""
        raise OutputError(
            f"no space left on device writing {', '.join(str(p) for p, _ in failed)}; kept "
            + " and ".join(kept)
            + status
        )
    return metrics
