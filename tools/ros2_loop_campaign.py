"""Randomized episodes of the three-process ROS 2 loop, judged by ground truth.

    python tools/ros2_loop_campaign.py --episodes 30 --out out/ros2_loop [--seed 0]

Each episode is one of the campaign's own (`campaign.generator.EpisodeGenerator`: a start in
Room1's connected free space, a family's piecewise-constant velocity script; families whose
commands are velocities: forward, any, reverse, strafe, spin-and-go, adversarial), run as
three processes on loopback with a domain of their own: `diagrams.room1_sim_robot` at the
episode's start, `diagrams.ros2_filter` (ground-truth foresight, the same robot and rig), and
this process publishing the script on `cmd_vel_in` at 10 Hz. The sim robot's `metrics.json`
(its swept path against the mesh) says whether it collided. Prints one line per episode and
a JSON summary (`summary.json` in --out): collisions, their 95 % upper bound, the least
true clearance.
"""

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nerfcbf_drake.campaign.config import CampaignConfig  # noqa: E402
from nerfcbf_drake.campaign.generator import EpisodeGenerator  # noqa: E402
from nerfcbf_drake.campaign.report import clopper_pearson_upper  # noqa: E402
from nerfcbf_drake.ros2 import dds  # noqa: E402
from nerfcbf_drake.ros2 import messages as m  # noqa: E402
from nerfcbf_drake.sim.policies import body_command  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
FAMILIES = ["forward", "any", "reverse", "strafe", "spin-and-go", "adversarial"]


def wait_for(path: Path, words: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and words in path.read_text():
            return
        time.sleep(0.2)
    raise RuntimeError(f"{path.name}: no '{words}' within {timeout_s} s")


def run_episode(spec, config: CampaignConfig, out: Path, domain: int) -> dict:
    """One episode as three processes; the sim robot's metrics.json."""
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONPATH=str(REPO))
    env.pop("CYCLONEDDS_URI", None)
    seconds = config.episode_seconds
    rig = config.run.rig
    common = ["--robot", spec.dynamics, "--rig", rig, "--duration", str(seconds + 60.0)]
    start = ["--start", *[repr(float(v)) for v in spec.start]]
    logs, procs = [], []
    try:
        for name, args in (
            ("robot", ["-m", "diagrams.room1_sim_robot", *common, *start, "--out", str(out)]),
            ("node", ["-m", "diagrams.ros2_filter", "--predictor", "ground-truth", *common]),
        ):
            logs.append(open(out / f"{name}.txt", "w"))
            procs.append(
                subprocess.Popen(
                    [sys.executable, *args],
                    cwd=REPO,
                    env=env,
                    stdout=logs[-1],
                    stderr=subprocess.STDOUT,
                )
            )
        wait_for(out / "robot.txt", "room1_sim_robot: domain", 180)
        wait_for(out / "node.txt", "ros2_filter: domain", 180)
        interface = dds.DdsInterface(domain_id=domain)
        writer = interface.writer("cmd_vel_in", m.TWIST_STAMPED)
        if not writer.wait_for_readers(1, 60):
            raise RuntimeError("the node never subscribed to cmd_vel_in")
        model = _model(spec.dynamics)
        began, sent = time.time(), 0
        while time.time() - began < seconds:
            now = time.time() - began
            row = [r for r in spec.script if r[0] <= now + 1e-9]
            intent = row[-1][1:] if row else [0.0] * (len(spec.script[0]) - 1)
            forward, left, yaw_rate = intent[0], intent[1], intent[-1]
            command = body_command(model, forward, left, yaw_rate)
            writer.write(m.command_to_twist_stamped(command, time.time()))
            sent += 1
            time.sleep(max(0.0, began + sent / 10.0 - time.time()))
        time.sleep(0.5)  # The last commands act; then the robot writes its outputs.
        procs[0].terminate()
        procs[0].wait(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)
        for log in logs:
            log.close()
    return json.loads((out / "metrics.json").read_text())


_MODELS: dict = {}


def _model(robot: str):
    from nerfcbf_drake.config import TeleopConfig

    if robot not in _MODELS:
        _MODELS[robot] = TeleopConfig(robot=robot).validate().resolved().make_robot().model
    return _MODELS[robot]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episode-seconds", type=float, default=5.0)
    p.add_argument("--robot", default="single")
    p.add_argument("--rig", default="ring4-tall")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    config = CampaignConfig(
        scenes=["room1"],
        robots=[args.robot],
        predictors=["ground-truth"],
        families=FAMILIES,
        episodes=args.episodes,
        episode_seconds=args.episode_seconds,
        seed=args.seed,
    )
    config.run = dataclasses.replace(config.run, rig=args.rig)
    generator = EpisodeGenerator(config.validate())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    domain = 180 + os.getpid() % 40
    rows = []
    for i in range(len(generator)):
        spec = generator.spec(i)
        started = time.monotonic()
        metrics = run_episode(spec, config, out / f"episode_{i:03d}", domain)
        row = {
            "episode": i,
            "family": spec.family,
            "start": spec.start,
            "collided": bool(metrics["collided"]),
            "min_true_clearance_m": metrics["min_true_clearance_m"],
            "travelled_m": metrics.get("travelled_m"),
            "fresh_command_steps": metrics.get("fresh_command_steps"),
            "wall_s": time.monotonic() - started,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    collisions = sum(r["collided"] for r in rows)
    summary = {
        "episodes": len(rows),
        "collisions": collisions,
        "upper_95": clopper_pearson_upper(collisions, len(rows)),
        "least_true_clearance_m": min(r["min_true_clearance_m"] for r in rows),
        "median_travelled_m": sorted(r["travelled_m"] or 0.0 for r in rows)[len(rows) // 2],
        "families": sorted({r["family"] for r in rows}),
        "robot": args.robot,
        "rig": args.rig,
        "load": os.getloadavg(),
    }
    (out / "summary.json").write_text(json.dumps({"summary": summary, "rows": rows}, indent=2))
    print(json.dumps(summary, indent=2))
    return 0 if collisions == 0 and not math.isnan(summary["least_true_clearance_m"]) else 1


if __name__ == "__main__":
    sys.exit(main())
