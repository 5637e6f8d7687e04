"""Run configuration of the teleop diagram, loadable from YAML with Drake's `yaml_load_typed`.

Example YAML (every key optional; unknown keys are an error):

    dynamics: double
    policy: forward
    duration: 10.0
    cbf: {d_c: 0.1, alpha: 0.5, beta: 1.0, batch_size: 10}
    limits: {max_speed: 2.0}
    start: [-2.0, 0.0, -0.4, 3.14159]
"""

import math
from dataclasses import dataclass, field
from typing import List

from pydrake.common.yaml import yaml_load_typed

from nerfcbf_drake.cbf import CbfConfig
from nerfcbf_drake.dynamics import MODELS, PlantLimits
from nerfcbf_drake.policies import ScriptSegment

POLICIES = ("teleop", "forward", "scripted", "stop")
PREDICTORS = ("nerf", "ground-truth")
MAPPING_MODES = ("thread", "inline", "off")
# The system between the nominal policy and the plant. All share VisualCbfFilter's ports.
CONTROLLERS = ("visual-cbf", "density-cbf", "nerf-navigation")  # baselines: baselines.py.


@dataclass
class TeleopConfig:
    """Everything `diagrams.room1_teleop` needs; the command-line flags override these."""

    dynamics: str = "single"  # single | double | dubins.
    policy: str = "teleop"  # teleop | forward | scripted | stop.
    # Foresight: the NeRF map with live tracking (the robot's own map and pose), or ground
    # truth (renders the true room at the true state: the reference a map is measured
    # against).
    predictor: str = "nerf"
    map: str = ""  # NeRF checkpoint; empty: the scene's shipped map, else build and cache one.
    mapping: str = "thread"  # online mapping of the NeRF: thread | inline | off.
    controller: str = "visual-cbf"  # the safety system (see CONTROLLERS).
    scene: str = ""  # mesh or SDF file; empty: the shipped Room1 stand-in.
    start: List[float] = field(default_factory=list)  # [x, y, z, yaw]; empty: scene default.
    duration: float = math.inf  # seconds of simulated time; inf runs until stopped.
    headless: bool = False  # no Meshcat, no real-time pacing.
    realtime_rate: float = 1.0  # target real-time rate when not headless.
    seed: int = 0
    out: str = ""  # directory for metrics.json and log.csv; empty: write nothing.
    forward_magnitude: float = 1.0  # m/s (or m/s^2 for the double integrator).
    script: List[ScriptSegment] = field(default_factory=list)  # for policy "scripted".
    cbf: CbfConfig = field(default_factory=CbfConfig)
    limits: PlantLimits = field(default_factory=PlantLimits)

    def validate(self):
        if self.dynamics not in MODELS:
            raise ValueError(f"unknown dynamics '{self.dynamics}'; choose one of {sorted(MODELS)}")
        if self.policy not in POLICIES:
            raise ValueError(f"unknown policy '{self.policy}'; choose one of {list(POLICIES)}")
        if self.predictor not in PREDICTORS:
            raise ValueError(f"unknown predictor '{self.predictor}'; choose one of "
                             f"{list(PREDICTORS)}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller '{self.controller}'; choose one of "
                             f"{list(CONTROLLERS)}")
        if self.mapping not in MAPPING_MODES:
            raise ValueError(f"unknown mapping mode '{self.mapping}'; choose one of "
                             f"{list(MAPPING_MODES)}")
        if self.start and len(self.start) != 4:
            raise ValueError(f"start must be [x, y, z, yaw], got {self.start}")
        if not self.duration > 0:
            raise ValueError(f"duration must be positive, got {self.duration}")
        if self.policy == "scripted" and not self.script:
            raise ValueError("policy 'scripted' needs a non-empty 'script' list in the config")
        self.cbf.validate()
        self.limits.validate()
        return self


def load_config(path=None):
    """Reads a `TeleopConfig` from YAML (defaults for missing keys); None gives the defaults."""
    if path is None:
        return TeleopConfig()
    try:
        return yaml_load_typed(schema=TeleopConfig, filename=str(path), defaults=TeleopConfig())
    except RuntimeError as e:
        raise ValueError(f"bad config file {path}: {e}") from None
