"""No run is lost: rows stream to disk, SIGTERM and errors still write metrics.json with a
`status`, the files are strict JSON and full-precision CSV, written atomically."""

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from diagrams.room1_teleop import main
from nerfcbf_drake.evaluation.metrics import (
    PARTIAL_SUFFIX,
    StepLogger,
    format_row,
    json_safe,
    write_json,
)
from nerfcbf_drake.evaluation.metrics import read_log as read_logged_table
from nerfcbf_drake.robots import plants
from nerfcbf_drake.robots.dynamics import make_model

RUN = ["--headless", "--policy", "forward", "--predictor", "ground-truth"]

REPO_ROOT = Path(__file__).resolve().parent.parent


def strict_json(path):
    """Parses `path`, refusing NaN and Infinity (which are not JSON)."""

    def refuse(token):
        raise ValueError(f"{path} holds {token}, which is not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def read_log(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=np.float64)


def test_json_has_no_nan_or_inf(tmp_path):
    data = {
        "a": float("nan"),
        "b": [1.0, float("inf"), -float("inf")],
        "c": np.float64(2.5),
        "d": {"e": np.float32("nan"), "f": np.int64(3), "g": np.bool_(True)},
        "h": np.array([[0.5, np.nan]]),
    }
    assert json_safe(data) == {
        "a": None,
        "b": [1.0, None, None],
        "c": 2.5,
        "d": {"e": None, "f": 3, "g": True},
        "h": [[0.5, None]],
    }
    write_json(tmp_path / "m.json", data)
    assert strict_json(tmp_path / "m.json")["b"] == [1.0, None, None]
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]  # No temporary file left.


def test_csv_cells_round_trip_float64_far_from_the_origin():
    row = np.array([1e6 + 0.123456789, -3.3e-7, np.nan, np.inf, 0.1])
    cells = format_row(row)
    np.testing.assert_array_equal(np.array(cells, dtype=np.float64), row)
    assert cells[0] == "1000000.123456789"  # %.6g would have written 1e+06.


def test_a_written_log_reads_back_as_the_loggers_table_exactly(tmp_path):
    logger = StepLogger(make_model("double"))
    rng = np.random.default_rng(0)
    for _ in range(3):
        logger.rows.append(rng.normal(0.0, 1e3, len(logger.columns())))
    logger.rows[1][2] = np.nan
    logger.rows[2][3] = -np.inf
    logger.write_csv(tmp_path / "log.csv")
    table = read_logged_table(tmp_path / "log.csv")
    assert list(table) == logger.columns()
    for name, column in logger.table().items():
        np.testing.assert_array_equal(table[name], column, err_msg=name)
    empty = StepLogger(make_model("single"))
    empty.write_csv(tmp_path / "empty.csv")
    assert all(len(c) == 0 for c in read_logged_table(tmp_path / "empty.csv").values())


def test_logger_streams_each_row_as_it_is_recorded(tmp_path):
    logger = StepLogger(make_model("single"))
    logger.rows.append(np.arange(len(logger.columns()), dtype=float))
    path = tmp_path / "log.csv.partial"
    logger.stream_to(path)
    header, data = read_log(path)
    assert header == logger.columns() and len(data) == 1  # Earlier rows are written first.
    assert logger.stream_path == path
    logger.close_stream()
    assert logger.stream_path is None


def test_completed_run_status_and_durations(tmp_path):
    out = tmp_path / "run"
    assert main(RUN + ["--duration", "0.5", "--out", str(out)]) == 0
    metrics = strict_json(out / "metrics.json")
    assert metrics["status"] == "completed" and "error" not in metrics
    assert metrics["duration_requested_s"] == 0.5
    assert metrics["duration_reached_s"] == pytest.approx(0.5)
    header, data = read_log(out / "log.csv")
    assert len(data) == metrics["steps"] == 5
    assert not (out / ("log.csv" + PARTIAL_SUFFIX)).exists()
    np.testing.assert_allclose(data[:, header.index("t")], [0.0, 0.1, 0.2, 0.3, 0.4])


def test_an_error_mid_run_still_writes_the_steps_simulated(tmp_path, monkeypatch):
    """A fault outside the filter: the plant's state turns NaN after its 5th step, SceneGraph
    refuses the pose. A genuine bug (not a user error): it is raised, after the outputs."""
    real_step = plants.PlanarRobotPlant._step
    steps = {"n": 0}

    def faulty_step(self, context, discrete_state):
        real_step(self, context, discrete_state)
        steps["n"] += 1
        if steps["n"] >= 5:
            discrete_state.set_value(self._state_index, np.full(self.model.state_size, np.nan))

    monkeypatch.setattr(plants.PlanarRobotPlant, "_step", faulty_step)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="non-finite"):
        main(RUN + ["--duration", "3", "--out", str(out)])
    metrics = strict_json(out / "metrics.json")
    assert metrics["status"] == "error" and "non-finite" in metrics["error"]
    assert metrics["duration_requested_s"] == 3.0
    assert 0.4 < metrics["duration_reached_s"] < 0.7
    header, data = read_log(out / "log.csv")
    assert len(data) == metrics["steps"] == 5  # Every step before the fault.
    assert np.all(np.isfinite(data[:, header.index("x")]))


def start_long_run(out):
    """A headless 600 s run, returned once ~2 s of simulated steps are on disk."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "diagrams.room1_teleop",
            *RUN,
            "--duration",
            "600",
            "--out",
            str(out),
        ],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # A test run started in the background inherits SIGINT ignored: give the child the
        # default back, so the test's SIGINT is a user's Ctrl-C.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    partial = out / ("log.csv" + PARTIAL_SUFFIX)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if partial.is_file() and partial.read_text().count("\n") > 20:
            return proc, partial
        if proc.poll() is not None:
            pytest.fail(f"the run ended early: {proc.communicate()}")
        time.sleep(0.2)
    proc.kill()
    pytest.fail("the run wrote no rows in 120 s")


@pytest.mark.slow
def test_a_killed_run_keeps_the_rows_streamed_so_far(tmp_path):
    proc, partial = start_long_run(tmp_path / "run")
    proc.kill()  # SIGKILL: no handler runs, nothing is flushed at exit.
    proc.communicate(timeout=60)
    header, data = read_log(partial)
    assert len(data) >= 20 and data.shape[1] == len(header)  # Whole rows only.
    np.testing.assert_allclose(data[:, header.index("t")], 0.1 * np.arange(len(data)), atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_stops_the_run_like_ctrl_c_and_keeps_it(tmp_path, signum):
    out = tmp_path / "run"
    proc, partial = start_long_run(out)
    try:
        proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signum, stderr  # 143 SIGTERM, 130 SIGINT.
    assert "Traceback" not in stderr
    metrics = strict_json(out / "metrics.json")
    assert metrics["status"] == "interrupted"
    assert metrics["interrupted_by"] == signal.Signals(signum).name
    assert metrics["duration_requested_s"] == 600.0
    # The signal came once rows t = 0 ... 1.9 s were on disk (`start_long_run`).
    assert 1.9 <= metrics["duration_reached_s"] < 600.0
    header, data = read_log(out / "log.csv")
    assert len(data) == metrics["steps"] >= 20
    np.testing.assert_allclose(np.diff(data[:, header.index("t")]), 0.1, atol=1e-9)
    assert not partial.exists()
    assert '"status": "interrupted"' in stdout  # The summary printed on stdout.
