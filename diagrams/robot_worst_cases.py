"""The paper's worst cases for a robot that climbs, with ground truth: full speed into the wall
the start faces, straight down onto the floor and straight up into the ceiling.

    python -m diagrams.robot_worst_cases                         # the quadrotor, every case
    python -m diagrams.robot_worst_cases --robot quadrotor --model double3d --case floor

Each case runs the whole loop headless (`nerfcbf_drake.experiments.worst_cases`) from the
scene's default start and prints whether the robot's true collision body touched the scene
along its 100 Hz trajectory, its least clearance, and how far from a surface it stopped
(pass: no collision, stopped within d_c + 0.15 m). Exit status 1 when a case fails.
"""

from nerfcbf_drake.errors import ArgumentParser, UserError, cli_main


@cli_main
def main(argv: list[str] | None = None) -> int:
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.experiments.worst_cases import CASES, STOP_BAND_M, run_case
    from nerfcbf_drake.registry import PREDICTORS, ROBOTS

    parser = ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robot", default="quadrotor", choices=ROBOTS)
    parser.add_argument("--model", default="", help="top-level model (default: the robot's)")
    parser.add_argument("--predictor", default="ground-truth", choices=PREDICTORS)
    parser.add_argument("--scene", default="", help="scene (default: Room1)")
    parser.add_argument("--case", action="append", choices=list(CASES), help="(repeatable)")
    parser.add_argument("--speed", type=float, default=1.0, help="m/s (default 1)")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per case")
    args = parser.parse_args(argv)
    if not 0.0 < args.speed <= 100.0 or not 0.0 < args.duration <= 1e4:
        raise UserError(f"--speed must lie in (0, 100], --duration in (0, 1e4], got {args}")
    config = TeleopConfig(
        robot=args.robot, model=args.model, predictor=args.predictor, scene=args.scene
    ).validate()
    # No wall-clock watchdog: a loaded machine must not change the verdict.
    config.cbf.step_budget_ms = 3.6e6
    failed = 0
    for name in args.case or list(CASES):
        case = run_case(config, name, args.speed, args.duration)
        failed += not case.passed
        print(
            f"{name:8s} command {case.command}: {'PASS' if case.passed else 'FAIL'}  "
            f"collided {case.collided}, least body clearance {case.min_body_clearance_m:.3f} m, "
            f"stopped {case.final_distance_m:.3f} m from a surface (d_c {case.d_c:g} + "
            f"{STOP_BAND_M:g} = {case.d_c + STOP_BAND_M:.2f}), tracking error max "
            f"{case.tracking_error_max_m:.3f} m, {case.intervened_steps} steps intervened, "
            f"{case.infeasible_steps} braked",
            flush=True,
        )
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
