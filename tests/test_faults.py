"""Runtime faults: a full disk loses nothing it need not, interrupts end every CLI with 130
(SIGINT) or 143 (SIGTERM) after its outputs, Ray faults (an address where no cluster answers,
SIGTERM to a campaign with workers, more workers than episodes or cores) end cleanly and a
private Ray listens on loopback only."""

import errno
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_campaign import _config, fake_row, write_room_with_block
from test_run_outputs import read_log, strict_json

from diagrams import campaign as campaign_cli
from diagrams.room1_teleop import main as teleop_main
from nerfcbf_drake.campaign import results, runner
from nerfcbf_drake.campaign.generator import EpisodeGenerator
from nerfcbf_drake.campaign.results import JOURNAL, TABLE, ResultStore, load_rows, read_results
from nerfcbf_drake.campaign.runner import run_campaign, worker_count
from nerfcbf_drake.errors import (
    OutputError,
    Terminated,
    UserError,
    cli_main,
    is_disk_full,
)
from nerfcbf_drake.evaluation import metrics
from nerfcbf_drake.evaluation.metrics import PARTIAL_SUFFIX, RESERVE, StepLogger
from nerfcbf_drake.outputs import atomic_writer

RUN = ["--headless", "--policy", "forward", "--predictor", "ground-truth"]
REPO_ROOT = Path(__file__).resolve().parent.parent
ENV = {
    **os.environ,
    "PYTHONPATH": os.pathsep.join(
        [str(REPO_ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    ),
}


def default_sigint():
    """In a child: Ctrl-C's default action back (a test run in the background starts its
    children with SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def enospc():
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def one_error_line(err, *needles):
    """`err` (a run's stderr) holds exactly one `error:` line and no traceback; returns it."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    for needle in needles:
        assert str(needle) in lines[0], (needle, lines[0])
    return lines[0]


@pytest.fixture
def block_room(tmp_path):
    return str(write_room_with_block(tmp_path / "block_room.obj"))


@pytest.fixture
def tiny_fs(tmp_path):
    """mount(kib) -> a directory on a tmpfs of that size: a real full disk. Skips where this
    user may not mount (not root, or a container without the capability)."""
    mounted = []

    def mount(kib):
        if os.geteuid() != 0 or shutil.which("mount") is None:
            pytest.skip("mounting a tmpfs needs root")
        directory = tmp_path / f"tmpfs_{kib}k"
        directory.mkdir()
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={kib}k", "tmpfs", str(directory)],
            capture_output=True,
            text=True,
        )
        if done.returncode != 0:
            message = done.stderr.lower()
            if any(s in message for s in ("permission", "not permitted", "only root")):
                pytest.skip(f"may not mount a tmpfs here: {done.stderr.strip()}")
            pytest.fail(f"mount failed: {done.stderr.strip()}")
        mounted.append(directory)
        return directory

    yield mount
    for directory in mounted:
        subprocess.run(["umount", str(directory)], check=False)


# ------------------------------------------------------------------------------------------
# Exit codes and interrupts (errors.cli_main, episode.run_episode).


def test_cli_main_maps_each_ending_to_its_exit_status(capsys):
    def ending(outcome):
        @cli_main
        def main(argv=None):
            if isinstance(outcome, BaseException):
                raise outcome
            return outcome

        return main()

    assert ending(None) == 0
    assert ending(3) == 3
    assert ending(UserError("bad key 'x' in a.yaml")) == 2
    assert one_error_line(capsys.readouterr().err, "bad key 'x' in a.yaml")
    assert ending(OutputError("no space left on device writing out/x; kept out/y")) == 1
    one_error_line(capsys.readouterr().err, "out/x", "kept out/y")
    full = OSError(errno.ENOSPC, "No space left on device", "/data/out/report.md")
    assert ending(full) == 1
    one_error_line(capsys.readouterr().err, "no space left on device", "/data/out/report.md")
    assert ending(KeyboardInterrupt()) == 130
    assert "interrupted by SIGINT" in capsys.readouterr().err
    assert ending(Terminated()) == 143
    assert "interrupted by SIGTERM" in capsys.readouterr().err
    with pytest.raises(PermissionError):  # Not a full disk: a bug keeps its traceback.
        ending(PermissionError(errno.EACCES, "Permission denied"))


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_real_signal_ends_a_cli_with_its_status_and_restores_the_handler(signum, code, capsys):
    before = signal.getsignal(signum)
    reached = []

    @cli_main
    def main(argv=None):
        os.kill(os.getpid(), signum)
        time.sleep(5.0)  # The handler raises here.
        reached.append("after the signal")

    start = time.perf_counter()
    assert main() == code
    assert time.perf_counter() - start < 4.0 and not reached
    assert f"interrupted by {signal.Signals(signum).name}" in capsys.readouterr().err
    assert signal.getsignal(signum) is before


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_signal_rewrapped_as_a_plain_keyboard_interrupt_keeps_its_name(signum, code, capsys):
    """Ray's `ray.get` / `ray.wait` catch the handler's exception and raise a plain
    KeyboardInterrupt: a SIGTERM that lands there still exits 143 and says SIGTERM (a loaded
    machine's 2-worker campaign exited 130, 'interrupted by SIGINT')."""

    @cli_main
    def main(argv=None):
        try:
            os.kill(os.getpid(), signum)
            time.sleep(5.0)
        except KeyboardInterrupt:
            raise KeyboardInterrupt from None  # What Ray's check_signals does.

    assert main() == code
    assert f"interrupted by {signal.Signals(signum).name}" in capsys.readouterr().err

    @cli_main
    def plain(argv=None):  # A later run's own Ctrl-C is not taken for the old signal.
        raise KeyboardInterrupt

    assert plain() == 130


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_within_code_that_swallows_interrupts_is_held_until_it_ends(signum, code):
    """trimesh's imports catch BaseException: a Ctrl-C or SIGTERM during them was lost (a
    campaign signalled while it loaded its first scene ran to the end and exited 0)."""
    from nerfcbf_drake.errors import signals_deferred

    swallowed, reached = [], []

    @cli_main
    def main(argv=None):
        with signals_deferred():
            try:
                os.kill(os.getpid(), signum)
                time.sleep(0.3)
            except BaseException:  # noqa: BLE001 -- what trimesh does.
                swallowed.append(True)
            reached.append("the end of the block")
        reached.append("after the block")

    assert main() == code
    assert swallowed == [] and reached == ["the end of the block"]


def test_an_ignored_sighup_stays_ignored(monkeypatch):
    """Under `nohup` SIGHUP is ignored: a CLI must not turn it back into an interrupt."""
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:

        @cli_main
        def main(argv=None):
            os.kill(os.getpid(), signal.SIGHUP)
            time.sleep(0.2)
            return 0

        assert main() == 0
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, previous)


def test_is_disk_full_reads_errno_and_pyarrows_text():
    assert is_disk_full(enospc())
    assert is_disk_full(OSError(errno.EDQUOT, "Disk quota exceeded"))
    assert is_disk_full(
        OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")
    )
    assert not is_disk_full(OSError(errno.EACCES, "Permission denied"))
    assert not is_disk_full(ValueError("No space left on device"))


def test_an_interrupted_episode_raises_after_writing_its_outputs(tmp_path, monkeypatch):
    """SIGTERM (or Ctrl-C) at the 4th logged step: the 3 steps before are written, metrics.json
    says interrupted by SIGTERM, and the interrupt is raised on, so a caller that runs several
    episodes (paper experiments, worst-case runs, a campaign) stops instead of going on."""
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.sim.episode import EpisodeInterrupted, run_episode

    real_record = StepLogger._record

    def record(self, context):
        if len(self.rows) == 3:
            raise Terminated("signal 15")
        real_record(self, context)

    monkeypatch.setattr(StepLogger, "_record", record)
    out = tmp_path / "run"
    config = TeleopConfig(
        headless=True, policy="forward", predictor="ground-truth", duration=5.0, out=str(out)
    )
    with pytest.raises(EpisodeInterrupted) as caught:
        run_episode(config)
    assert caught.value.signal_name == "SIGTERM" and caught.value.exit_code == 143
    assert caught.value.metrics["status"] == "interrupted"
    written = strict_json(out / "metrics.json")
    assert written["status"] == "interrupted" and written["interrupted_by"] == "SIGTERM"
    header, data = read_log(out / "log.csv")
    assert len(data) == written["steps"] == 3
    np.testing.assert_allclose(data[:, header.index("t")], [0.0, 0.1, 0.2], atol=1e-9)
    assert sorted(p.name for p in out.iterdir()) == ["log.csv", "metrics.json"]


# ------------------------------------------------------------------------------------------
# A full disk during a teleop run's outputs.


def disk_fills_after(monkeypatch, rows):
    """The streamed log's writes fail from data row `rows` on, each half written first, as a
    full disk leaves a write."""
    real = metrics._RowStream._write
    calls = {"n": 0}

    def write(self, data):
        calls["n"] += 1
        if calls["n"] > rows + 1:  # The header, then `rows` rows.
            self._file.write(data[: len(data) // 2])
            raise enospc()
        real(self, data)

    monkeypatch.setattr(metrics._RowStream, "_write", write)


def test_a_full_disk_mid_run_keeps_whole_rows_and_metrics(tmp_path, monkeypatch, capsys):
    """The disk fills at the 4th of 5 rows and stays full: log.csv.partial keeps the first 3,
    whole; metrics.json is written (into the space held back) with all 5 steps' metrics and
    says where the log is; one error line names what was kept; exit status 1."""
    disk_fills_after(monkeypatch, 3)

    def full(self, path):
        raise enospc()

    monkeypatch.setattr(StepLogger, "write_csv", full)
    out = tmp_path / "run"
    assert teleop_main(RUN + ["--duration", "0.5", "--out", str(out)]) == 1
    partial = out / ("log.csv" + PARTIAL_SUFFIX)
    one_error_line(
        capsys.readouterr().err,
        f"writing {out / 'log.csv'}",
        f"kept {out / 'metrics.json'} and {partial} (the first 3 of 5 steps)",
        "the run was completed",
    )
    written = strict_json(out / "metrics.json")
    assert written["status"] == "completed" and written["steps"] == 5
    assert written["log_file"] == partial.name and written["log_steps"] == 3
    header, data = read_log(partial)
    assert partial.read_bytes().endswith(b"\n") and data.shape == (3, len(header))
    np.testing.assert_allclose(data[:, header.index("t")], [0.0, 0.1, 0.2], atol=1e-9)
    assert sorted(p.name for p in out.iterdir()) == ["log.csv.partial", "metrics.json"]


def test_a_disk_that_fills_and_frees_again_loses_nothing(tmp_path, monkeypatch, caplog):
    disk_fills_after(monkeypatch, 2)
    out = tmp_path / "run"
    with caplog.at_level(logging.WARNING):
        assert teleop_main(RUN + ["--duration", "0.5", "--out", str(out)]) == 0
    assert caplog.text.count("could not write to") == 1
    assert "it keeps the first 2 steps" in caplog.text
    written = strict_json(out / "metrics.json")
    assert written["steps"] == 5 and "log_file" not in written
    header, data = read_log(out / "log.csv")  # All 5 rows, from memory.
    assert len(data) == 5
    assert sorted(p.name for p in out.iterdir()) == ["log.csv", "metrics.json"]


def test_a_full_disk_at_metrics_json_keeps_the_log(tmp_path, monkeypatch, capsys):
    def full(path, data):
        raise enospc()

    monkeypatch.setattr(metrics, "write_json", full)
    out = tmp_path / "run"
    assert teleop_main(RUN + ["--duration", "0.3", "--out", str(out)]) == 1
    one_error_line(
        capsys.readouterr().err,
        f"writing {out / 'metrics.json'}",
        f"kept {out / 'log.csv'} (3 steps)",
    )
    _, data = read_log(out / "log.csv")  # The stream, renamed: no space needed.
    assert len(data) == 3
    assert sorted(p.name for p in out.iterdir()) == ["log.csv"]


def test_a_disk_full_before_the_run_runs_nothing(tmp_path, monkeypatch, capsys):
    disk_fills_after(monkeypatch, -1)  # Not even the header.
    out = tmp_path / "run"
    assert teleop_main(RUN + ["--duration", "0.3", "--out", str(out)]) == 1
    one_error_line(capsys.readouterr().err, "log.csv.partial", "the run was not started")
    assert list(out.iterdir()) == []


def test_atomic_writer_leaves_nothing_when_a_write_fails(tmp_path):
    path = tmp_path / "report.md"
    path.write_text("the report before")
    with pytest.raises(OSError):
        with atomic_writer(path) as f:
            f.write("half a new report")
            raise enospc()
    assert path.read_text() == "the report before"
    assert [p.name for p in tmp_path.iterdir()] == ["report.md"]


def test_a_real_full_disk_keeps_the_run(tiny_fs, capsys):
    """A 16 KiB tmpfs: 8 KiB held for metrics.json, the log (30 rows, 12 KB) fills the rest."""
    out = tiny_fs(16) / "run"
    assert teleop_main(RUN + ["--duration", "3", "--out", str(out)]) == 1
    line = one_error_line(capsys.readouterr().err, f"writing {out / 'log.csv'}")
    written = strict_json(out / "metrics.json")
    assert written["status"] == "completed" and written["steps"] == 30
    kept = written["log_steps"]
    assert 1 <= kept < 30 and f"(the first {kept} of 30 steps)" in line
    header, data = read_log(out / "log.csv.partial")
    assert data.shape == (kept, len(header))
    np.testing.assert_allclose(data[:, header.index("t")], 0.1 * np.arange(kept), atol=1e-9)
    assert not (out / RESERVE).exists() and not (out / "log.csv").exists()


# ------------------------------------------------------------------------------------------
# A full disk during a campaign.


def journal(out):
    with open(os.path.join(out, JOURNAL), "rb") as f:
        data = f.read()
    assert data == b"" or data.endswith(b"\n")  # Whole lines only.
    return [json.loads(line) for line in data.splitlines()]


def test_a_full_disk_at_the_parquet_writer_keeps_the_journal(tmp_path, block_room, monkeypatch):
    import pyarrow.parquet as pq

    real_write = pq.write_table

    def full(table, where, **kwargs):
        Path(where).write_bytes(b"PAR1 half a table")
        raise OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")

    monkeypatch.setattr(pq, "write_table", full)
    config = _config(tmp_path, episodes=4, scenes=[block_room])
    with pytest.raises(OutputError) as caught:
        run_campaign(config, progress=False, episode_fn=lambda c, s, scenes: fake_row(c, s))
    out = Path(config.out)
    assert f"writing {out / TABLE}" in str(caught.value)
    assert f"kept {out / JOURNAL} (4 episodes" in str(caught.value)
    assert [r["episode_id"] for r in journal(out)] == [0, 1, 2, 3]
    assert sorted(p.name for p in out.iterdir()) == ["campaign.json", JOURNAL]  # No .tmp.
    # Space again: the rerun runs nothing and writes the table.
    monkeypatch.setattr(pq, "write_table", real_write)
    ran = []
    run_campaign(config, progress=False, episode_fn=lambda c, s, scenes: ran.append(s) or {})
    assert ran == [] and [r["episode_id"] for r in read_results(out).to_pylist()] == [0, 1, 2, 3]


def test_a_full_disk_at_the_journal_stops_the_campaign_with_whole_lines(
    tmp_path, block_room, monkeypatch
):
    real_fsync = os.fsync

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(JOURNAL) and full["on"]:
            raise enospc()
        real_fsync(fd)

    full = {"on": False}
    ran = []

    def episode(config, spec, scenes):
        ran.append(spec.episode_id)
        full["on"] = spec.episode_id == 2 and 2 not in ran[:-1]  # Fills in its first run.
        return fake_row(config, spec)

    monkeypatch.setattr(results.os, "fsync", fsync)
    config = _config(tmp_path, episodes=4, scenes=[block_room])
    with pytest.raises(OutputError, match=r"episodes\.jsonl \(episode 2\); kept .*resume"):
        run_campaign(config, progress=False, episode_fn=episode)
    assert ran == [0, 1, 2]  # Stopped: no episode runs whose row could not be kept.
    assert [r["episode_id"] for r in journal(config.out)] == [0, 1]
    assert [r["episode_id"] for r in read_results(config.out).to_pylist()] == [0, 1]
    full["on"] = False  # Space again: the rerun resumes at episode 2.
    run_campaign(config, progress=False, episode_fn=episode)
    assert ran == [0, 1, 2, 2, 3]
    assert [r["episode_id"] for r in journal(config.out)] == [0, 1, 2, 3]


def test_a_torn_journal_line_is_cut_off_before_the_next_is_appended(tmp_path, block_room):
    config = _config(tmp_path, episodes=2, scenes=[block_room])
    generator = EpisodeGenerator(config)
    store = ResultStore(config.out)
    store.add(fake_row(config, generator.spec(0)))
    store.close()
    with open(os.path.join(config.out, JOURNAL), "a") as f:
        f.write('{"episode_id": 1, "stat')  # A kill mid-write.
    store = ResultStore(config.out)
    store.add(fake_row(config, generator.spec(1)))
    store.close()
    assert [r["episode_id"] for r in journal(config.out)] == [0, 1]


def test_journal_lines_that_are_not_rows_are_skipped(tmp_path, caplog):
    (tmp_path / JOURNAL).write_text('[1, 2]\n{"no_id": 1}\n{"episode_id": "3"}\n')
    with caplog.at_level(logging.WARNING):
        assert load_rows(tmp_path) == {}
    assert "3 lines that are not episode rows" in caplog.text


def test_a_table_that_is_not_parquet_is_a_user_error(tmp_path):
    (tmp_path / TABLE).write_text("not a table")
    with pytest.raises(UserError, match=r"results\.parquet is not a campaign results table"):
        read_results(tmp_path)


@pytest.mark.slow
def test_a_full_disk_writing_the_report_says_what_was_kept(tmp_path, block_room, monkeypatch):
    from nerfcbf_drake.campaign import report

    config = _config(tmp_path, episodes=2, scenes=[block_room])
    run_campaign(config, progress=False, episode_fn=lambda c, s, scenes: fake_row(c, s))
    rows = read_results(config.out).to_pylist()

    def full(path, text):
        raise enospc()

    monkeypatch.setattr(report, "write_text_atomic", full)
    with pytest.raises(OutputError, match=r"REPORT\.md; kept .*episodes\.jsonl.*\(2 episodes\)"):
        report.write_report(config, rows, config.out)


# ------------------------------------------------------------------------------------------
# --compare of a directory that holds no campaign.


def test_compare_with_an_empty_or_a_suite_directory_is_one_line(tmp_path, block_room, capsys):
    config = _config(tmp_path, episodes=2, scenes=[block_room])
    run_campaign(config, progress=False, episode_fn=lambda c, s, scenes: fake_row(c, s))
    empty = tmp_path / "empty"
    empty.mkdir()
    assert campaign_cli.main(["--compare", config.out, str(empty)]) == 2
    one_error_line(capsys.readouterr().err, f"{empty} is not a campaign or suite directory")
    assert list(empty.iterdir()) == []  # Reading writes nothing.
    assert campaign_cli.main(["--compare", str(empty), config.out]) == 2
    one_error_line(capsys.readouterr().err, f"{empty} is not a campaign")
    suite = tmp_path / "suite"
    shutil.copytree(config.out, suite / "part-a")
    assert campaign_cli.main(["--compare", config.out, str(suite)]) == 2
    one_error_line(capsys.readouterr().err, f"{suite} a suite (its parts: part-a)")
    assert campaign_cli.main(["--compare", config.out, config.out]) == 0


# ------------------------------------------------------------------------------------------
# Ray: addresses, workers, loopback, SIGTERM.


def _closed_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # Closed again: nothing listens there.


def campaign_args(block_room, out, *extra):
    return [
        "--scene",
        block_room,
        "--episode-seconds",
        "1",
        "--families",
        "forward",
        "--dynamics",
        "single",
        "--out",
        str(out),
        "--no-progress",
        *extra,
    ]


def test_an_address_where_nothing_listens_is_one_line_at_once(tmp_path, block_room, capsys):
    port = _closed_port()
    start = time.perf_counter()
    args = campaign_args(block_room, tmp_path / "c", "--episodes", "1", "--workers", "1")
    assert campaign_cli.main(args + ["--address", f"127.0.0.1:{port}"]) == 2
    assert time.perf_counter() - start < 30.0
    one_error_line(capsys.readouterr().err, f"--address 127.0.0.1:{port}: no Ray cluster there")
    assert campaign_cli.main(args + ["--address", "no-port-here"]) == 2
    one_error_line(capsys.readouterr().err, "--address 'no-port-here' is not HOST:PORT")


def test_worker_count_caps_workers_at_episodes_and_cores(tmp_path, caplog):
    config = _config(tmp_path, workers=8)
    with caplog.at_level(logging.WARNING):
        assert worker_count(config, episodes=1, cores=2) == 1
    assert "--workers 8: starting 1 (1 episodes to run, 2 cores)" in caplog.text
    assert worker_count(config, episodes=10, cores=2) == 2
    assert worker_count(config, episodes=10, cores=16) == 8
    assert worker_count(_config(tmp_path, workers=2), episodes=5, cores=2) == 2


def _fake_episode(config, spec, scenes):
    return fake_row(config, spec)


@pytest.fixture
def ray_pickles_this_module():
    """Ray workers cannot import the test modules: ship their functions by value."""
    from ray import cloudpickle

    modules = [sys.modules[__name__], sys.modules["test_campaign"]]
    for module in modules:
        cloudpickle.register_pickle_by_value(module)
    yield
    for module in modules:
        cloudpickle.unregister_pickle_by_value(module)


def _process_tree(root):
    """`root` and every process below it (Linux /proc)."""
    children = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue  # Gone meanwhile.
            children.setdefault(ppid, []).append(int(entry))
    tree, todo = {root}, [root]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in tree:
                tree.add(child)
                todo.append(child)
    return tree


def _listening_sockets(pids):
    """[(ip, port, pid)] of the TCP sockets in LISTEN state that `pids` hold (Linux /proc)."""
    listening = {}  # inode -> (ip, port)
    for name, family in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        with open(f"/proc/net/{name}") as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                if fields[3] != "0A":  # TCP_LISTEN
                    continue
                address, port = fields[1].split(":")
                raw = b"".join(
                    bytes.fromhex(address[i : i + 8])[::-1] for i in range(0, len(address), 8)
                )
                listening[int(fields[9])] = (socket.inet_ntop(family, raw), int(port, 16))
    found = []
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if link.startswith("socket:[") and int(link[8:-1]) in listening:
                found.append((*listening[int(link[8:-1])], pid))
    return found


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="reads Linux /proc")
def test_a_private_ray_listens_on_loopback_only(tmp_path):
    """Every TCP port the campaign's private Ray opens (GCS, raylet, object manager, the
    driver's and the workers' core workers) is bound to the loopback interface."""
    import ray

    config = _config(tmp_path, workers=1)
    # What this process listened on before (a test's Meshcat, say) is not Ray's.
    before = {(ip, port) for ip, port, _ in _listening_sockets(_process_tree(os.getpid()))}
    assert runner._init_ray(config, num_cpus=1)
    try:

        @ray.remote
        def pid():
            return os.getpid()

        worker = ray.get(pid.remote())  # A worker process is up.
        tree = _process_tree(os.getpid())
        assert worker in tree
        listening = [s for s in _listening_sockets(tree) if (s[0], s[1]) not in before]
        assert len({pid for _, _, pid in listening}) >= 3, listening  # GCS, raylet, worker...
        loopback = ("127.0.0.1", "::1", "::ffff:127.0.0.1")
        assert all(ip in loopback for ip, _, _ in listening), listening
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_more_workers_than_episodes_start_one_actor(
    tmp_path, block_room, caplog, ray_pickles_this_module
):
    config = _config(tmp_path, episodes=1, workers=8, scenes=[block_room])
    with caplog.at_level(logging.WARNING, logger="nerfcbf_drake.campaign.runner"):
        run_campaign(config, progress=False, episode_fn=_fake_episode)
    assert "--workers 8: starting 1 (1 episodes to run" in caplog.text
    assert [r["status"] for r in read_results(config.out).to_pylist()] == ["ok"]


@pytest.mark.slow
def test_an_address_that_is_not_ray_gives_up_within_30_s(tmp_path, block_room):
    """Something listens (and says nothing), but it is no Ray GCS: Ray's client would retry
    for over a minute, deaf to signals; the campaign ends with one line, exit 2."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    held = []
    stop = threading.Event()

    def accept():
        server.settimeout(0.5)
        while not stop.is_set():
            try:
                held.append(server.accept()[0])
            except OSError:
                pass

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    port = server.getsockname()[1]
    try:
        start = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "diagrams.campaign"]
            + campaign_args(block_room, tmp_path / "c", "--episodes", "1", "--workers", "1")
            + ["--address", f"127.0.0.1:{port}"],
            cwd=REPO_ROOT,
            env=ENV,
            capture_output=True,
            text=True,
            timeout=90,
            start_new_session=True,
        )
        took = time.perf_counter() - start
    finally:
        stop.set()
        thread.join()
        for s in held:
            s.close()
        server.close()
    assert done.returncode == 2, done.stderr
    one_error_line(done.stderr, f"--address 127.0.0.1:{port}: no Ray cluster answered")
    assert took < 60.0  # 25 s of Ray's, the start of Python and the scene check.


def _group_gone(pgid, within_s):
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.5)
    return False


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_a_campaign_with_workers_stops_it_with_its_report(tmp_path, block_room, signum):
    """SIGTERM ends a 2-worker campaign as SIGINT does: workers stopped, results.parquet and
    REPORT.md hold every episode episodes.jsonl recorded, exit 143 (130), no stack dump; the
    same command resumes it."""
    out = tmp_path / "c"
    command = [sys.executable, "-m", "diagrams.campaign"] + campaign_args(
        block_room, out, "--episodes", "12", "--workers", "2", "--dynamics", "double"
    )
    driver = subprocess.Popen(
        command,
        cwd=REPO_ROOT,
        env=ENV,
        start_new_session=True,
        preexec_fn=default_sigint,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.time() + 300
        while not (out / JOURNAL).is_file() or len(journal(out)) < 2:
            assert driver.poll() is None and time.time() < deadline, driver.communicate()
            time.sleep(0.1)
        driver.send_signal(signum)
        stdout, stderr = driver.communicate(timeout=120)
        assert _group_gone(driver.pid, 30.0), "Ray processes outlived the driver"
    finally:
        try:
            os.killpg(driver.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert driver.returncode == 128 + signum, stderr
    assert "Traceback" not in stderr and "Aborted" not in stderr and "*** " not in stderr
    assert f"interrupted by {signal.Signals(signum).name}" in stderr
    recorded = {r["episode_id"] for r in journal(out)}
    assert 2 <= len(recorded) < 12
    assert {r["episode_id"] for r in read_results(out).to_pylist()} == recorded
    report = (out / "REPORT.md").read_text()
    assert f"{len(recorded)} of 12 episodes recorded" in report


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_campaign_signalled_while_it_starts_stops(tmp_path, block_room, signum):
    """The signal as soon as episodes.jsonl exists, while the in-process worker loads the scene
    (trimesh's imports, which swallowed it): no episode runs on, exit 143 (130)."""
    out = tmp_path / "c"
    code, stderr = _signal_when(
        [sys.executable, "-m", "diagrams.campaign"]
        + campaign_args(block_room, out, "--episodes", "12", "--workers", "0"),
        lambda: (out / JOURNAL).is_file(),
        signum,
        tmp_path,
    )
    assert code == 128 + signum, stderr
    assert "Traceback" not in stderr
    assert len(journal(out)) < 12 and (out / "REPORT.md").is_file()


# ------------------------------------------------------------------------------------------
# The other CLIs stop on a signal with 130 / 143.


def _signal_when(command, ready, signum, tmp_path, timeout_s=300):
    """Runs `command`, sends `signum` once `ready()` holds; returns (returncode, stderr)."""
    proc = subprocess.Popen(
        command,
        cwd=REPO_ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=default_sigint,
    )
    try:
        deadline = time.time() + timeout_s
        while not ready():
            assert proc.poll() is None and time.time() < deadline, proc.communicate()
            time.sleep(0.2)
        proc.send_signal(signum)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode, stderr


@pytest.mark.slow
def test_sigterm_stops_a_map_build_with_143_and_no_half_file(tmp_path, block_room):
    out = tmp_path / "maps" / "room.pt"
    started = time.time()
    code, stderr = _signal_when(
        [sys.executable, "-m", "diagrams.build_room1_map", "--scene", block_room]
        + ["--out", str(out), "--minutes", "5"],
        lambda: time.time() - started > 15.0,
        signal.SIGTERM,
        tmp_path,
    )
    assert code == 143, stderr
    assert "Traceback" not in stderr and "interrupted by SIGTERM" in stderr
    assert not out.exists() and list(out.parent.iterdir()) == []


@pytest.mark.slow
def test_sigint_stops_the_paper_experiments_with_130(tmp_path):
    out = tmp_path / "paper"
    code, stderr = _signal_when(
        [sys.executable, "-m", "diagrams.paper_experiments", "--quick", "--no-progress"]
        + ["--predictor", "ground-truth", "--out", str(out)],
        # The experiments run as a campaign suite: signal once a part has an episode.
        lambda: any(p.stat().st_size > 0 for p in out.glob("suite/*/episodes.jsonl")),
        signal.SIGINT,
        tmp_path,
    )
    assert code == 130, stderr
    assert "Traceback" not in stderr and "interrupted by SIGINT" in stderr
    assert not (out / "REPORT.md").exists()


def test_a_built_map_that_cannot_be_saved_is_kept_in_the_temporary_directory(tmp_path, monkeypatch):
    """Minutes of build are not lost to a full disk at --out: the map goes to the temporary
    directory, and the one error line says where (exit status 1)."""
    import tempfile

    from diagrams import build_room1_map
    from nerfcbf_drake.nerf import build

    full = {tmp_path / "out"}

    def save(nerf_map, target):
        if Path(target).parent in full:
            raise enospc()
        Path(target).write_bytes(b"a map")

    monkeypatch.setattr(build, "save_map", save)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    out = tmp_path / "out" / "room.pt"
    with pytest.raises(OutputError) as caught:
        build_room1_map.save_or_fail(object(), out)
    assert str(caught.value) == (
        f"could not write {out} ([Errno 28] No space left on device); kept the map at "
        f"{tmp_path / 'tmp' / 'room.pt'}"
    )
    assert (tmp_path / "tmp" / "room.pt").read_bytes() == b"a map"
    full.add(tmp_path / "tmp")  # Full there too: nothing is kept, and the line says so.
    with pytest.raises(OutputError, match="the map was not kept"):
        build_room1_map.save_or_fail(object(), out)
    build_room1_map.save_or_fail(object(), tmp_path / "room.pt")  # Space: no error.
    assert (tmp_path / "room.pt").read_bytes() == b"a map"
