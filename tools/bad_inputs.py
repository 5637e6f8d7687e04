"""A round of bad inputs through the CLIs, in process: each must exit 2 with one `error:` line,
no traceback, and leave nothing behind; prints a Markdown table of what each said.

    python tools/bad_inputs.py            # from the repository root (~1 min)

The table in docs/options.md ("Bad inputs tried") is this script's output.
"""

import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RUN = ["--headless", "--policy", "forward", "--predictor", "ground-truth", "--duration", "0.2"]


def bomb(levels=9):
    """A list whose item k aliases item k-1 ten times (10^8 leaves once expanded)."""
    items = ['&a0 ["lol"]'] + [
        f"&a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, levels)
    ]
    return "[" + ", ".join(items) + "]"


def cases(tmp):
    """(cli, label, argv, files {name: text}) of every bad input."""
    d = str(tmp / "a_directory")
    teleop = [
        ("--batch-size 1000000000", RUN + ["--batch-size", "1000000000"]),
        ("--batch-size 0", RUN + ["--batch-size", "0"]),
        ("--batch-size 1.5", RUN + ["--batch-size", "1.5"]),
        ("--alpha 0", RUN + ["--alpha", "0"]),
        ("--alpha nan", RUN + ["--alpha", "nan"]),
        ("--beta -1", RUN + ["--beta", "-1"]),
        ("--d-c inf", RUN + ["--d-c", "inf"]),
        ("--seed 4294967296", RUN + ["--seed", "4294967296"]),
        ("--duration -1", RUN[:-1] + ["-1"]),
        ("--realtime-rate inf", RUN + ["--realtime-rate", "inf"]),
        ("--scan-radius -1", RUN + ["--scan-radius", "-1"]),
        ("--frame-drop 1", RUN + ["--frame-drop", "1"]),
        ("--latency-ms 1e12", RUN + ["--latency-ms", "1e12"]),
        ("--start -2 0 -0.4 1e20", RUN + ["--start", "-2", "0", "-0.4", "1e20"]),
        ("--start -2 0 nan 0", RUN + ["--start", "-2", "0", "nan", "0"]),
        ("--depth-noise sonar", RUN + ["--depth-noise", "sonar"]),
        ("--rig back", RUN + ["--rig", "back"]),
        ("--map DIR (predictor nerf)", RUN[:3] + ["--duration", "0.2", "--map", d]),
        ("--config DIR", RUN + ["--config", d]),
        ("--config missing.yaml", RUN + ["--config", str(tmp / "missing.yaml")]),
    ]
    yaml_cases = [
        ("key given twice", "duration: 1\npolicy: forward\nduration: 2\n"),
        ("nested key given twice", "cbf:\n  alpha: 0.5\n  alpha: 0.6\n"),
        ("alias bomb under script", f"policy: scripted\nscript: {bomb()}\n"),
        ("alias bomb under start", f"start: {bomb()}\n"),
        ("alias bomb under an unknown key", f"scrpt: {bomb()}\n"),
        ("recursive alias", "boxes: &b [{center: *b}]\n"),
        ("merge key", "cbf: {<<: {alpha: 0.4}}\n"),
        ("!!python/object tag", "map: !!python/object/apply:os.system [ls]\n"),
        ("seed: 1.5", "seed: 1.5\n"),
        ("cbf.batch_size: 99999", "cbf: {batch_size: 99999}\n"),
        ("limits.max_speed: 0", "limits: {max_speed: 0}\n"),
        ("depth_noise.dropout: 1.5", "depth_noise: {dropout: 1.5}\n"),
        ("a box of size 0", "boxes: [{center: [0, 0, 0], size: [0, 1, 1]}]\n"),
        ("script segment at -1 s", "policy: scripted\nscript: [{start: -1, command: [1, 0, 0]}]\n"),
        ("nerf_nav.first_iterations: -1", "nerf_nav: {first_iterations: -1}\n"),
        ("map_storage: hashed", "map_storage: hashed\n"),
        ("two documents", "duration: 1\n---\nduration: 2\n"),
        ("not a mapping", "- duration\n"),
    ]
    out = [("room1_teleop", label, argv, {}) for label, argv in teleop]
    for k, (label, text) in enumerate(yaml_cases):
        name = f"run{k}.yaml"
        out.append(("room1_teleop", f"YAML: {label}", RUN + ["--config", name], {name: text}))
    camp = ["--quick", "--out", str(tmp / "c")]
    for label, extra in [
        ("--workers 100000", ["--workers", "100000"]),
        ("--workers -1", ["--workers", "-1"]),
        ("--episodes 0", ["--episodes", "0"]),
        ("--episodes 100000000", ["--episodes", "100000000"]),
        ("--episode-seconds inf", ["--episode-seconds", "inf"]),
        ("--timeout 0", ["--timeout", "0"]),
        ("--boxes 5 2", ["--boxes", "5", "2"]),
        ("--speed 0", ["--speed", "0"]),
        ("--start-margin -1", ["--start-margin", "-1"]),
        ("--families nope", ["--families", "nope"]),
    ]:
        out.append(("campaign", label, camp + extra, {}))
    out.append(
        (
            "campaign",
            "YAML: run key given twice",
            ["--config", "c.yaml", "--out", str(tmp / "c")],
            {"c.yaml": "run:\n  rig: front\n  rig: ring4\n"},
        )
    )
    out.append(
        (
            "campaign",
            "suite: alias bomb under description",
            ["--suite", "s.yaml", "--out", str(tmp / "s")],
            {"s.yaml": f"description: {bomb()}\nparts: [{{name: a}}]\n"},
        )
    )
    out.append(("campaign", "--suite paper --d-c 0.2", ["--suite", "paper", "--d-c", "0.2"], {}))
    for label, argv in [
        ("--minutes -1", ["--minutes", "-1"]),
        ("--minutes 0", ["--minutes", "0"]),
        ("--threads 0", ["--threads", "0"]),
        ("--voxel 0", ["--voxel", "0"]),
    ]:
        out.append(("build_room1_map", label, argv, {}))
    e = ["--out", str(tmp / "e.json")]
    for label, argv in [
        ("--views 0", ["--views", "0"] + e),
        ("--map DIR", ["--map", d] + e),
        ("--tracking-seconds -1", ["--tracking-seconds", "-1"] + e),
    ]:
        out.append(("evaluate_map", label, argv, {}))
    out.append(("paper_experiments", "--seed -1", ["--seed", "-1", "--out", str(tmp / "p")], {}))
    r = ["--out", str(tmp / "c")]  # The replay's --out: must not be made for a refused input.
    for label, argv, files in [
        ("BAG missing", ["missing.mcap"] + r, {}),
        ("BAG not MCAP", ["junk.mcap"] + r, {"junk.mcap": "not an mcap file"}),
        ("BAG a directory, not a rosbag2", [d] + r, {}),
    ]:
        out.append(("replay", label, argv, files))
    for label, argv in [
        ("--source-timeout 0", ["--source-timeout", "0"]),
        ("--duration nan", ["--duration", "nan"]),
        ("--rig back", ["--rig", "back"]),
        ("--robot boat", ["--robot", "boat"]),
    ]:
        out.append(("ros2_filter", label, argv, {}))
    for label, argv in [
        ("--cmd-vel-timeout 0", ["--cmd-vel-timeout", "0"]),
        ("--rig back", ["--rig", "back"]),
        ("--start 100 0 0 0", ["--start", "100", "0", "0", "0"]),
        ("--duration 0", ["--duration", "0"]),
    ]:
        out.append(("room1_sim_robot", label, argv, {}))
    return out


def run_case(cli, argv):
    """(exit status, stderr) of `cli`'s main on argv, in process."""
    import importlib

    main = importlib.import_module(f"diagrams.{cli}").main
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as e:  # argparse's usage errors.
            code = e.code
    return code, err.getvalue()


def main():
    import logging

    logging.disable(logging.WARNING)
    failures = 0
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        os.environ["NERFCBF_CACHE_DIR"] = str(tmp / "cache")
        (tmp / "a_directory").mkdir()
        os.chdir(tmp)
        for cli, label, argv, files in cases(tmp):
            for name, text in files.items():
                (tmp / name).write_text(text)
            start = time.perf_counter()
            code, err = run_case(cli, argv)
            seconds = time.perf_counter() - start
            lines = [line for line in err.splitlines() if line.startswith("error:")]
            ok = code == 2 and len(lines) == 1 and "Traceback" not in err
            ok = ok and not (tmp / "c").exists() and not (tmp / "s").exists()
            failures += not ok
            said = lines[0][len("error: ") :] if lines else err.strip().replace("\n", " / ")
            said = said.replace(str(tmp) + "/", "").replace("|", "\\|")
            rows.append(f"| {cli} | {label} | {code} | {seconds:.1f} | {said} |")
    print("| CLI | input | exit | s | error line |\n|---|---|---|---|---|")
    print("\n".join(rows))
    print(f"\n{len(rows)} bad inputs, {failures} not refused with one line and exit 2")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
