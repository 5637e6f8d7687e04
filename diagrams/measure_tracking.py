"""Measures a robot's tracking-error bound over randomized command sequences and writes JSON.

    python -m diagrams.measure_tracking --robot quadrotor --model single3d --episodes 220
    python -m diagrams.measure_tracking --robot diff-drive --max-speed 0.5 --out dd.json
    python -m diagrams.measure_tracking --standard --update-table   # the committed table

Each episode holds random commands within the top-level model's limits for 0.5-2 s at a time
(`--reversals` of them flip a full-limit command instead) and measures the distance from the
true body to the top-level model's state at 100 Hz (`nerfcbf_drake.robots.tracking`). It
prints p50 / p99 / max and the share of controller updates that saturated the actuators;
`--out` writes the results as JSON; `--update-table` records them in the committed table
`nerfcbf_drake/robots/tracking_bounds.json`, which each robot's default d_c is derived from.
"""

import argparse
import json
import sys
from pathlib import Path

from nerfcbf_drake.errors import UserError, cli_main
from nerfcbf_drake.robots import tracking
from nerfcbf_drake.robots.dynamics import PlantLimits
from nerfcbf_drake.robots.robot import ROBOT_NAMES, ROBOT_SPECS, Robot, make_robot

TABLE_PATH = Path(tracking.__file__).with_name(tracking.TABLE_FILE)

# (robot, model, max_speed, max_acceleration): the runs behind the committed table and
# docs/robots.md (yaw-rate limit 2 rad/s throughout).
STANDARD = [
    ("quadrotor", "single3d", 1.0, 3.0),
    ("quadrotor", "single3d", 0.5, 3.0),
    ("quadrotor", "double3d", 1.0, 3.0),
    ("quadrotor", "double3d", 0.5, 3.0),
    ("quadrotor", "ratelimited3d", 1.0, 3.0),
    ("quadrotor", "ratelimited3d", 0.5, 3.0),
    ("quadrotor", "ratelimited3d", 1.0, 1.5),
    ("quadrotor", "ratelimited3d", 1.0, 5.0),
    ("diff-drive", "dubins", 1.0, 1.0),
    ("diff-drive", "dubins", 0.5, 1.0),
    ("diff-drive", "ratelimited-dubins", 1.0, 1.0),
    ("diff-drive", "ratelimited-dubins", 0.5, 1.0),
]


def _robot(name: str, model: str | None, speed, accel, yaw_rate) -> Robot:
    spec = ROBOT_SPECS.get(name)
    if spec is None:
        raise UserError(f"--robot: unknown robot '{name}'; choose one of {list(ROBOT_NAMES)}")
    model_name = spec.default_model if model is None else model
    defaults = spec.models.get(model_name, PlantLimits())
    limits = PlantLimits(
        max_speed=defaults.max_speed if speed is None else speed,
        max_acceleration=defaults.max_acceleration if accel is None else accel,
        max_yaw_rate=defaults.max_yaw_rate if yaw_rate is None else yaw_rate,
    )
    try:
        limits.validate()
    except ValueError as e:
        raise UserError(f"--max-*: {e}") from None
    return make_robot(name, model_name, limits)


def _row(r: tracking.TrackingResult) -> str:
    return (
        f"{r.robot:10s} {r.key:34s} p50 {r.error_p50_m:.3f}  p99 {r.error_p99_m:.3f}  "
        f"max {r.error_max_m:.3f} m  (reversals {r.reversal_error_max_m:.3f}, random "
        f"{r.random_error_max_m:.3f})  saturated {100 * r.saturation_fraction:.2f} %  "
        + "  ".join(f"max {k} {v:.2f}" for k, v in r.diagnostics_max.items())
    )


@cli_main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robot", choices=None, help=f"one of {list(ROBOT_NAMES)}")
    parser.add_argument("--model", help="the top-level model (default: the robot's)")
    parser.add_argument("--max-speed", type=float, help="m/s (default: the model's)")
    parser.add_argument("--max-acceleration", type=float, help="m/s^2 (default: the model's)")
    parser.add_argument("--max-yaw-rate", type=float, help="rad/s (default: the model's)")
    parser.add_argument("--episodes", type=int, default=220)
    parser.add_argument("--reversals", type=int, default=20, help="full-reversal episodes")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per episode")
    parser.add_argument(
        "--segment",
        type=float,
        nargs=2,
        default=[0.5, 2.0],
        metavar=("MIN", "MAX"),
        help="seconds each random command is held (0.1 0.1: a new one every tick)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--standard", action="store_true", help="every run of the table")
    parser.add_argument("--out", type=Path, help="write the results as JSON")
    parser.add_argument(
        "--update-table",
        action="store_true",
        help=f"record the results in {TABLE_PATH.name} (the robots' default d_c)",
    )
    args = parser.parse_args(argv)
    if args.standard == (args.robot is not None):
        raise UserError("give either --robot NAME or --standard")
    protocol = tracking.TrackingProtocol(
        episodes=args.episodes,
        reversal_episodes=args.reversals,
        duration_s=args.duration,
        segment_min_s=args.segment[0],
        segment_max_s=args.segment[1],
        seed=args.seed,
    )
    try:
        protocol.validate()
    except ValueError as e:
        raise UserError(f"--episodes/--reversals/--duration/--segment: {e}") from None
    if args.standard:
        robots = [_robot(r, m, v, a, None) for r, m, v, a in STANDARD]
    else:
        robots = [
            _robot(args.robot, args.model, args.max_speed, args.max_acceleration, args.max_yaw_rate)
        ]
    results = []
    for robot in robots:
        tracker = robot.batched_tracker()
        if tracker is None:
            raise UserError(f"--robot {robot.name}: its plant is its model, tracking is exact")
        result = tracking.measure(robot.name, robot.model, tracker, protocol)
        print(_row(result), flush=True)
        results.append(result)
    if args.out:
        args.out.write_text(json.dumps([r.to_dict() for r in results], indent=2) + "\n")
    if args.update_table:
        table = tracking.TrackingTable.load(TABLE_PATH) if TABLE_PATH.exists() else None
        table = table or tracking.TrackingTable()
        for r in results:
            table.add(r)
        table.save(TABLE_PATH)
        print(f"updated {TABLE_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
