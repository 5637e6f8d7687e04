"""The paper's worst cases for a robot that climbs: full speed at a wall, at the floor, at the
ceiling, through the whole loop (`sim.episode.run_episode`), scored by ground truth.

Each case holds one scripted command of the robot's top-level model (for the quadrotor's
`ratelimited3d`: [v_forward, v_left, v_up, yaw_rate]) from the scene's default start for
`duration` seconds: straight ahead at the speed limit into the wall the start faces, straight
down at 1 m/s onto the floor, straight up at 1 m/s into the ceiling. A case passes when the
robot's true collision body never touched the scene along its 100 Hz trajectory and it ended
within d_c + `STOP_BAND_M` of a surface (it stopped short, not far away).
"""

import dataclasses
import math
from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np

from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.sim.policies import ScriptSegment

STOP_BAND_M = 0.15  # The robot stops within d_c + this of the surface it was sent at.
# Case name -> the intent [forward, left, up] of unit speed.
CASES: Dict[str, tuple[float, float, float]] = {
    "wall": (1.0, 0.0, 0.0),
    "floor": (0.0, 0.0, -1.0),
    "ceiling": (0.0, 0.0, 1.0),
}


@dataclass
class WorstCase:
    """One case's outcome (meters, seconds)."""

    name: str
    command: List[float]
    collided: bool
    min_body_clearance_m: float  # Least clearance of the collision body along the path.
    final_distance_m: float  # The body origin's (camera centre's) distance to the scene.
    d_c: float
    tracking_error_max_m: float
    intervened_steps: int
    infeasible_steps: int

    @property
    def passed(self) -> bool:
        return not self.collided and self.final_distance_m <= self.d_c + STOP_BAND_M


def case_command(config: TeleopConfig, name: str, speed: float) -> List[float]:
    """The scripted command of case `name` at `speed` (m/s) in the model's layout; a model
    whose command is an acceleration gets `speed` as m/s^2, as the paper's double integrator."""
    from nerfcbf_drake.sim.policies import body_command

    model = config.make_robot().model
    forward, left, up = (speed * v for v in CASES[name])
    return [float(v) for v in body_command(model, forward, left, 0.0, up)]


def run_case(
    config: TeleopConfig, name: str, speed: float = 1.0, duration: float = 5.0
) -> WorstCase:
    """Runs case `name` (`CASES`) with `config`'s robot, predictor and filter, headless."""
    from nerfcbf_drake.evaluation.collision import scene_distance
    from nerfcbf_drake.sim.episode import run_episode

    command = case_command(config, name, speed)
    run = dataclasses.replace(
        config,
        policy="scripted",
        script=[ScriptSegment(0.0, command)],
        duration=duration,
        headless=True,
    )
    metrics, systems = run_episode(run)
    table = systems.logger.table()
    keys = ("body_x", "body_y", "body_z") if "body_x" in table else ("x", "y", "z")
    final = np.array([[table[k][-1] for k in keys]])
    distance = float(scene_distance(systems.scene).distance(final)[0])
    return WorstCase(
        name=name,
        command=command,
        collided=bool(metrics["collided"]),
        min_body_clearance_m=float(metrics["min_true_clearance_m"]),
        final_distance_m=distance,
        d_c=float(metrics["d_c"]),
        tracking_error_max_m=float(metrics.get("tracking_error_max_m", math.nan)),
        intervened_steps=int(metrics["intervened_steps"]),
        infeasible_steps=int(metrics["infeasible_steps"]),
    )


def run_cases(
    config: TeleopConfig,
    names: Optional[List[str]] = None,
    speed: float = 1.0,
    duration: float = 5.0,
) -> List[WorstCase]:
    """`run_case` for each of `names` (default: every case)."""
    return [run_case(config, n, speed, duration) for n in (names or list(CASES))]
