"""Every error a user can cause: one line `error: ...` naming the thing, exit status 2."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from box_rooms import write_box_room_obj

from diagrams import build_room1_map, campaign, evaluate_map, paper_experiments
from diagrams.room1_teleop import main
from nerfcbf_drake.cache import CACHE_ENV, DEPRECATED_CACHE_ENV
from nerfcbf_drake.nerf.checkpoint import read_payload, save_map
from nerfcbf_drake.nerf.map import NerfMap
from nerfcbf_drake.scenes.scene import load_scene

RUN = ["--headless", "--policy", "forward", "--predictor", "ground-truth", "--duration", "0.2"]
ROOT = os.geteuid() == 0  # Root writes into read-only (mode 0o555) directories anyway.

REPO_ROOT = Path(__file__).resolve().parent.parent


def one_error_line(capsys, *needles):
    """The run's stderr holds exactly one `error:` line, no traceback; returns that line."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    for needle in needles:
        assert str(needle) in lines[0], (needle, lines[0])
    return lines[0]


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch):
    monkeypatch.delenv(DEPRECATED_CACHE_ENV, raising=False)
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))


@pytest.mark.parametrize(
    "flags, needles",
    [
        (["--seed", "-1"], ["seed", "-1"]),
        (["--d-c", "-0.5"], ["cbf.d_c", "-0.5"]),
        (["--d-c", "nan"], ["cbf.d_c", "nan"]),
        (["--d-c", "10"], ["cbf.d_c", "depth_max"]),
        (["--beta", "nan"], ["cbf.beta", "nan"]),
        (["--duration", "0"], ["duration", "0"]),
        (["--duration", "nan"], ["duration", "nan"]),
        (["--realtime-rate", "-1"], ["realtime_rate", "-1"]),
        (["--batch-size", "0"], ["cbf.batch_size", "[1, 10000]", "0"]),
        (["--batch-size", "1000000000"], ["cbf.batch_size", "[1, 10000]", "1000000000"]),
        (["--alpha", "1"], ["cbf.alpha", "(0, 1)", "1"]),
        (["--start", "nan", "0", "0", "0"], ["start[0]", "nan"]),
        (["--start", "-2.1", "-2.6", "-1.2", "0"], ["inside an object", "--allow-unsafe-start"]),
        (["--start", "-2", "2.66", "0", "0"], ["into a surface", "clearance"]),  # In the wall.
        (["--start", "-2", "2.9", "0", "0"], ["outside scene", "room1"]),
        (["--start", "1e300", "0", "0", "0"], ["outside scene", "1e+300"]),
        (["--start", "-2", "0", "-1.5", "0"], ["below the floor"]),
        (["--record", "run.bag"], ["--record", "run.bag", "*.mcap"]),
        (["--record", "no/such/dir/run.mcap"], ["--record", "does not exist"]),
    ],
)
def test_bad_flag_values(capsys, flags, needles):
    assert main(RUN + flags) == 2
    one_error_line(capsys, *needles)


@pytest.mark.parametrize(
    "text, needles",
    [
        ("a: [\n", ["run.yaml", "line 2"]),  # Malformed YAML.
        ("start: 5\n", ["run.yaml", "'start'", "5"]),
        ("speling: 1\n", ["run.yaml", "speling"]),
        ("cbf: 3\n", ["run.yaml", "'cbf'"]),
        ("forward_magnitude: .nan\n", ["forward_magnitude", "nan"]),
        ("limits: {max_speed: .inf}\n", ["limits.max_speed", "inf"]),
        ("cbf: {d_c: .nan}\n", ["cbf.d_c", "nan"]),
        ("policy: scripted\nscript: [{start: 0.0, command: [1.0]}]\n", ["script[0].command", "3"]),
    ],
)
def test_bad_config_files(tmp_path, capsys, text, needles):
    path = tmp_path / "run.yaml"
    path.write_text(text)
    assert main(RUN + ["--config", str(path)]) == 2
    one_error_line(capsys, *needles)


def test_missing_config_file(tmp_path, capsys):
    assert main(RUN + ["--config", str(tmp_path / "nope.yaml")]) == 2
    one_error_line(capsys, "nope.yaml")


def test_bad_out_directories(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert main(RUN + ["--out", str(a_file)]) == 2
    one_error_line(capsys, "--out", str(a_file), "is a file")
    assert main(RUN + ["--out", str(a_file / "run")]) == 2
    one_error_line(capsys, "--out", str(a_file), "is a file")


@pytest.mark.skipif(ROOT, reason="root ignores directory permissions")
def test_read_only_out_directory(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert main(RUN + ["--out", str(ro / "run")]) == 2
        one_error_line(capsys, "--out", "not writable")
    finally:
        ro.chmod(0o755)


@pytest.fixture(scope="module")
def box_map(tmp_path_factory):
    """A (blank, untrained) map checkpoint of a box room: enough to test the file checks."""
    directory = tmp_path_factory.mktemp("box")
    scene = load_scene(write_box_room_obj(directory))
    return save_map(NerfMap.for_scene(scene), directory / "box_map.pt")


def map_config(tmp_path, map_path):
    path = tmp_path / "map.yaml"
    path.write_text(f"map: {map_path}\n")
    return ["--headless", "--policy", "forward", "--duration", "0.2", "--config", str(path)]


@pytest.mark.parametrize(
    "damage, needles",
    [
        ("missing", ["not found"]),
        ("empty", ["corrupt"]),
        ("truncated", ["corrupt"]),
        ("flipped", ["corrupt"]),
        ("beta", ["checksum"]),  # An edited field config.
        ("other scene", ["built for scene 'far_room'", "does not overlap", "room1"]),
    ],
)
def test_map_checkpoint_errors(tmp_path, capsys, box_map, damage, needles):
    path = tmp_path / "map.pt"
    data = box_map.read_bytes()
    if damage == "empty":
        path.write_bytes(b"")
    elif damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "flipped":
        flipped = bytearray(data)
        flipped[len(data) // 2] ^= 0x10
        path.write_bytes(bytes(flipped))
    elif damage == "beta":
        payload = read_payload(box_map)
        payload["field_config"]["beta"] *= 2.0
        torch.save(payload, path)
    elif damage == "other scene":
        # Intact, but built for a room elsewhere than the run's Room1 (a map of an earlier
        # version of Room1 would load with a warning: test_nerf_checkpoint).
        directory = tmp_path / "far"
        far = load_scene(
            write_box_room_obj(
                directory,
                room_lo=(50.0, 50.0, 0.0),
                room_hi=(54.0, 53.0, 2.5),
                boxes=[],
                name="far_room",
            )
        )
        save_map(NerfMap.for_scene(far), path)
    assert main(map_config(tmp_path, path)) == 2
    one_error_line(capsys, "map checkpoint", *needles)


def test_unusable_cache_before_a_map_build(tmp_path, monkeypatch, capsys):
    scene = write_box_room_obj(tmp_path / "scene")  # No map beside it: one would be built.
    blocker = tmp_path / "cache_file"
    blocker.write_text("")
    monkeypatch.setenv(CACHE_ENV, str(blocker))
    assert (
        main(["--headless", "--policy", "forward", "--duration", "0.2", "--scene", str(scene)]) == 2
    )
    one_error_line(capsys, str(blocker), CACHE_ENV)


def test_scene_file_errors(tmp_path, capsys):
    empty = tmp_path / "empty.obj"
    empty.write_text("")
    assert main(RUN + ["--scene", str(empty)]) == 2
    one_error_line(capsys, "empty.obj", "empty")
    assert main(RUN + ["--scene", str(tmp_path / "missing.ply")]) == 2
    one_error_line(capsys, "missing.ply", "not found")


def test_other_clis_report_user_errors_in_one_line(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert build_room1_map.main(["--out", str(a_file / "map.pt")]) == 2
    one_error_line(capsys, str(a_file), "is a file")
    assert build_room1_map.main(["--calibrate-only", "--margin-delta", "2"]) == 2
    one_error_line(capsys, "--margin-delta", "(0, 1)")
    assert build_room1_map.main(["--calibrate-only", "--map", str(tmp_path / "nope.pt")]) == 2
    one_error_line(capsys, "nope.pt", "not found")
    assert build_room1_map.main(["--max-frames", "-3"]) == 2
    one_error_line(capsys, "--max-frames", "-3")
    assert build_room1_map.main(["--memory-gib", "nan"]) == 2
    one_error_line(capsys, "--memory-gib", "nan")
    assert (
        evaluate_map.main(
            ["--map", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "eval.json")]
        )
        == 2
    )
    one_error_line(capsys, "nope.pt", "not found")
    assert evaluate_map.main(["--out", str(a_file / "eval.json")]) == 2
    one_error_line(capsys, str(a_file))
    assert paper_experiments.main(["--out", str(a_file), "--quick"]) == 2
    one_error_line(capsys, str(a_file))
    assert paper_experiments.main(["--seed", "-1", "--out", str(tmp_path / "p")]) == 2
    one_error_line(capsys, "--seed", "-1")
    assert paper_experiments.main(["--workers", "-2", "--out", str(tmp_path / "p")]) == 2
    one_error_line(capsys, "--workers", "-2")
    # An --out holding an earlier run of other settings is refused before anything runs.
    earlier = tmp_path / "earlier" / "suite" / "si-cbf"
    earlier.mkdir(parents=True)
    (earlier / "campaign.json").write_text('{"episodes": 99}')
    assert paper_experiments.main(["--quick", "--out", str(tmp_path / "earlier")]) == 2
    one_error_line(capsys, str(tmp_path / "earlier" / "suite"), "other settings")
    assert not (earlier / "results.parquet").exists()
    assert campaign.main(["--quick", "--out", str(a_file)]) == 2
    one_error_line(capsys, str(a_file), "is a file")
    assert campaign.main(["--quick", "--seed", "-1", "--out", str(tmp_path / "c")]) == 2
    one_error_line(capsys, "seed", "-1")


@pytest.mark.slow
def test_a_user_error_in_a_subprocess_prints_no_traceback(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "diagrams.room1_teleop",
            *RUN,
            "--start",
            "-2",
            "0",
            "-1.5",
            "0",
            "--out",
            str(tmp_path / "run"),
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, CACHE_ENV: str(tmp_path / "cache")},
    )
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "below the floor" in errors[0]
    assert not (tmp_path / "run" / "metrics.json").exists()  # Refused before the run.
