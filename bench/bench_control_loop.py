"""The whole control loop's step times and real-time factor, headless, optionally against an
older commit in the same run.

    python bench/bench_control_loop.py [--duration 10] [--rounds 2] [--cases default,front-nerf]
    python bench/bench_control_loop.py --compare-commit SHA [--rounds 3]

Each case is one `python -m diagrams.room1_teleop --headless ...` episode in a child process
run from a checkout (so the child imports that checkout's package): `default` (the defaults:
rig ring4-tall, NeRF foresight, mapping thread, forward), `default-reverse` (the same,
reversing), `front-nerf` (the paper's front camera, NeRF foresight, forward) and `front-gt`
(front camera, ground-truth foresight, forward), `default-gt` (the robot's default rig,
ground-truth foresight, forward); `--robot` (older name `--dynamics`, which the child is
given since older commits read it too) runs each for several robots in the same run, e.g. the
quadrotor beside the single integrator as the baseline:

    python bench/bench_control_loop.py --cases default-gt --robot single,quadrotor

A case a robot's configuration refuses (NeRF foresight for the quadrotor: the child exits 2
with its one-line error) is skipped with that line, not counted.

Per episode it reads metrics.json and log.csv: the real-time factor, the filter step
(`compute_ms`: what older commits report as their step time), the whole loop from sensing to
command (`loop_total_ms` and its parts, where the checkout logs them) and the child's CPU
seconds (user + system).

`--compare-commit SHA` checks SHA out into a `git worktree` under /tmp (built in place:
`python setup.py build_ext --inplace`; its shipped scenes and maps its own), and runs each
case on both checkouts alternately, `--rounds` times, so that both see the same load; it
reports medians per checkout and the ratio new / old. Timings on a shared machine measure
the wait for a core as much as the work: run it on an idle one and give the load average
with the numbers (printed at the end).
"""

import argparse
import csv
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CASES = {
    "default": ["--policy", "forward"],
    "default-reverse": ["--policy", "forward", "--config", "{reverse}"],
    "front-nerf": ["--policy", "forward", "--rig", "front"],
    "front-gt": ["--policy", "forward", "--rig", "front", "--predictor", "ground-truth"],
    "default-gt": ["--policy", "forward", "--predictor", "ground-truth"],
}
PARTS = ("loop_total_ms", "loop_sensing_ms", "loop_tracking_ms", "loop_handoff_ms")
PARTS += ("loop_foresight_ms", "loop_search_ms")


def checkout(sha):
    """A worktree of `sha` under /tmp with its C kernel built in place; returns its path."""
    path = Path(tempfile.gettempdir()) / f"nerfcbf-bench-{sha[:12]}"
    if not path.exists():
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), sha], check=True
        )
    print(f"worktree {path} (remove it with: git worktree remove --force {path})")
    # `nerfcbf_drake.models` is the top-level models/ mapped by the install, which points at
    # the installed checkout's: a link inside the package makes the child read its own.
    link = path / "nerfcbf_drake" / "models"
    if not link.exists():
        link.symlink_to(Path("..") / "models")
    subprocess.run(
        [sys.executable, "setup.py", "build_ext", "--inplace"],
        cwd=path,
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return path


def run_case(root, case, dynamics, duration, out_dir):
    """One episode from checkout `root`: its metrics, filter and loop step times, CPU s."""
    reverse = out_dir / "reverse.yaml"
    reverse.write_text("forward_magnitude: -1.0\n")
    args = [a.format(reverse=reverse) for a in CASES[case]]
    out = out_dir / f"{case}-{dynamics}-{root.name}-{time.time_ns()}"
    command = [sys.executable, "-m", "diagrams.room1_teleop", "--headless", "--out", str(out)]
    command += ["--duration", str(duration), "--dynamics", dynamics] + args
    env = dict(os.environ, PYTHONPATH=str(root))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    done = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode == 2:  # The configuration refused (errors.cli_main's one line).
        return {"refused": done.stderr.strip().splitlines()[-1]}
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} (in {root}) failed:\n{done.stderr[-2000:]}")
    metrics = json.loads((out / "metrics.json").read_text())
    with open(out / "log.csv") as f:
        rows = list(csv.DictReader(f))
    columns = {k: np.array([float(r[k]) for r in rows]) for k in rows[0] if k in PARTS}
    columns["compute_ms"] = np.array([float(r["compute_ms"]) for r in rows])
    return {
        "rtf": metrics.get("real_time_factor"),
        "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
        "collided": metrics.get("collided"),
        "columns": columns,
    }


def summarize(runs):
    """Medians over a checkout's runs of one case: RTF, CPU s, filter and loop percentiles."""
    out = {
        "rtf": float(np.median([r["rtf"] for r in runs])),
        "cpu_s": float(np.median([r["cpu_s"] for r in runs])),
        "collided": any(r["collided"] for r in runs),
    }
    for name in ("compute_ms",) + PARTS:
        values = [r["columns"][name] for r in runs if name in r["columns"]]
        if not values:
            continue
        v = np.concatenate(values)
        v = v[np.isfinite(v)]
        if v.size:
            for q in (50, 95, 99):
                out[f"{name}_p{q}"] = float(np.percentile(v, q))
            out[f"{name}_max"] = float(v.max())
    return out


def print_table(results, labels):
    keys = ["rtf", "cpu_s", "compute_ms_p50", "compute_ms_p95", "loop_total_ms_p50"]
    keys += ["loop_total_ms_p99", "loop_total_ms_max"]
    keys += [f"{p}_p50" for p in PARTS[1:]]
    for case, by_label in results.items():
        print(f"\n{case}")
        print(f"  {'':22s}" + "".join(f"{label:>14s}" for label in labels))
        for key in keys:
            values = [by_label.get(label, {}).get(key) for label in labels]
            if all(v is None for v in values):
                continue
            cells = "".join(f"{v:14.2f}" if v is not None else f"{'-':>14s}" for v in values)
            ratio = ""
            if len(values) == 2 and None not in values and values[0]:
                ratio = f"   new/old {values[1] / values[0]:.2f}"
            print(f"  {key:22s}{cells}{ratio}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds per episode")
    p.add_argument("--rounds", type=int, default=2, help="episodes per case and checkout")
    p.add_argument("--cases", default="default,front-nerf,front-gt", help=", ".join(CASES))
    p.add_argument(
        "--robot",
        "--dynamics",
        dest="robots",
        default="single",
        help="comma-separated robots, each run beside the others (e.g. single,quadrotor)",
    )
    p.add_argument("--compare-commit", dest="compare", help="an older commit to run beside")
    p.add_argument("--out", help="JSON file for the summaries")
    args = p.parse_args(argv)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        p.error(f"unknown case(s) {unknown}; choose from {sorted(CASES)}")
    roots = {"new": REPO}
    if args.compare:
        roots = {"old": checkout(args.compare), "new": REPO}
    labels = list(roots)
    load_start = os.getloadavg()
    runs = {}
    with tempfile.TemporaryDirectory(prefix="bench_control_loop_") as tmp:
        for _ in range(args.rounds):
            for case in cases:
                for robot in args.robots.split(","):
                    for label, root in roots.items():  # Alternating: both see the same load.
                        key = f"{case} ({robot})"
                        run = run_case(root, case, robot, args.duration, Path(tmp))
                        if "refused" in run:
                            print(f"skipped {key} on {label}: {run['refused']}", flush=True)
                            continue
                        runs.setdefault(key, {}).setdefault(label, []).append(run)
                        print(f"ran {key} on {label}", flush=True)
    results = {case: {lb: summarize(r) for lb, r in by.items()} for case, by in runs.items()}
    print_table(results, labels)
    load_end = os.getloadavg()
    print(f"\nload average (1 min) at start {load_start[0]:.2f}, at end {load_end[0]:.2f}")
    if args.out:
        Path(args.out).write_text(
            json.dumps({"results": results, "load": [load_start, load_end]}, indent=2)
        )


if __name__ == "__main__":
    main()
