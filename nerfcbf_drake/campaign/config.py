"""What a campaign runs: `CampaignConfig`, loadable from YAML with Drake's `yaml_load_typed`.

Example YAML (every key optional; unknown keys are an error):

    scenes: [models/room1/room1.obj]
    episodes: 300
    dynamics: [single, double, dubins]
    predictors: [ground-truth]
    families: [forward, any, reverse]
    boxes: [1, 3]             # 1 to 3 boxes per episode, put in after mapping (stale map)
    episode_seconds: 8.0
    run:                      # a TeleopConfig: options every episode shares
      cbf: {d_c: 0.1, alpha: 0.5}
"""

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import List

import yaml
from pydrake.common.yaml import yaml_load_typed

from nerfcbf_drake.baselines.nerf_navigation import NerfNavConfig
from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.errors import one_line
from nerfcbf_drake.registry import CONTROLLERS, PREDICTORS
from nerfcbf_drake.robots.dynamics import MODELS
from nerfcbf_drake.safety.cbf import CbfConfig

# The filter's step watchdog in a campaign (ms; `CbfConfig.step_budget_ms`, 2 s in teleop):
# an hour, i.e. never. At 2 s it braked steps of the committed full campaign's ground-truth
# part that ran at load 20-50: 13 of its first 84 episodes differ from a rerun on a quieter
# machine, each only where a step had taken over 2 s (docs/campaigns.md).
CAMPAIGN_STEP_BUDGET_MS = 3.6e6

# Families of nominal commands (see generator.FAMILY_HELP), in report order: the default.
MAX_BOXES = 10  # Boxes per episode at most.
FAMILIES = ("forward", "any", "reverse", "strafe", "spin-and-go", "adversarial", "teleop")
# Families a campaign may name but does not run by default: `paper` is the paper's one
# manoeuvre (perturbed starts facing the wall, straight ahead), for the paper suite;
# `paper-runs` the same manoeuvre with the paper experiments' seeded runs.
EXTRA_FAMILIES = ("paper", "paper-runs")
# Controllers whose settings beyond `run` live in the campaign (`nerf_nav`).
BASELINE_CONTROLLERS = ("nerf-navigation", "density-cbf")


@dataclass
class CampaignConfig:
    """A campaign: the cells (scene x plant x predictor x family) and how each episode runs."""

    scenes: List[str] = field(default_factory=list)  # scene files; empty: the shipped Room1.
    episodes: int = 210  # in total, dealt round-robin over the cells.
    dynamics: List[str] = field(default_factory=lambda: ["single", "double", "dubins"])
    predictors: List[str] = field(default_factory=lambda: ["ground-truth"])
    families: List[str] = field(default_factory=lambda: list(FAMILIES))
    controller: str = "visual-cbf"
    seed: int = 0
    episode_seconds: float = 8.0  # simulated seconds per episode.
    timeout_s: float = 300.0  # wall seconds an episode may take before it counts as failed.
    start_margin: float = 0.3  # meters of true clearance a start pose has at least.
    # meters: starts lie within this planar distance of the scene's default start (a big
    # scene's neighbourhood); 0: anywhere in the reachable free space.
    start_radius: float = 0.0
    speed: float = 1.0  # m/s: the top nominal speed of the scripted families.
    out: str = "out/campaign"
    address: str = ""  # a Ray cluster to join ("auto", "HOST:PORT"); empty: start one here.
    # [min, max] boxes put into the scene per episode after mapping (campaign.boxes): the
    # world changed since the map was built. Empty: no boxes.
    boxes: List[int] = field(default_factory=list)
    # Ray actors (episodes in flight), default one per core; 0: run in this process, no Ray.
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    # Episodes a Ray worker runs before it is replaced by a fresh process (0: never). Drake
    # keeps every diagram built from Python LeafSystems alive (pydrake's reference cycles; see
    # docs/campaigns.md), ~25 MB per 5 s episode, so a long-lived worker grows until the
    # machine runs out of memory; a fresh process frees it. Results do not depend on it.
    worker_episodes: int = 50
    # ... or as soon as its resident memory exceeds this many MB after an episode (0: no
    # limit). A NeRF episode leaks its map's working copy with the diagram (~200 MB measured),
    # so NeRF workers reach this first.
    worker_memory_mb: float = 3000.0
    # Shared by every episode. NeRF mapping runs inline, so an episode never depends on how
    # fast a mapping thread got CPU (the reason the paper experiments map inline too); the
    # filter's wall-clock step watchdog is lifted (CAMPAIGN_STEP_BUDGET_MS) for the same
    # reason: a campaign scores the filter's decisions, its step times are reported.
    run: TeleopConfig = field(
        default_factory=lambda: TeleopConfig(
            mapping="inline", cbf=CbfConfig(step_budget_ms=CAMPAIGN_STEP_BUDGET_MS)
        )
    )
    # NeRF-Navigation's settings (controller nerf-navigation only; part of its identity then).
    nerf_nav: NerfNavConfig = field(default_factory=NerfNavConfig)
    # Keep every episode's per-step log.csv and metrics.json in OUT/episodes/<id>/ (what the
    # paper experiments' figures read; ~100 kB per 10 s episode). Not part of the identity.
    episode_logs: bool = False

    def validate(self):
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if not self.dynamics or not self.predictors or not self.families:
            raise ValueError("dynamics, predictors and families must each name at least one")
        for d in self.dynamics:
            if d not in MODELS:
                raise ValueError(f"unknown dynamics '{d}'; choose one of {sorted(MODELS)}")
        for p in self.predictors:
            PREDICTORS.check(p)
        for f in self.families:
            if f not in FAMILIES + EXTRA_FAMILIES:
                raise ValueError(
                    f"unknown family '{f}'; choose one of {list(FAMILIES + EXTRA_FAMILIES)}"
                )
        for name, values in (
            ("scenes", self.scenes),
            ("dynamics", self.dynamics),
            ("predictors", self.predictors),
            ("families", self.families),
        ):
            if len(set(values)) != len(values):
                raise ValueError(f"{name} lists a value twice: {values}")
        CONTROLLERS.check(self.controller)
        if not (self.episode_seconds > 0 and math.isfinite(self.episode_seconds)):
            raise ValueError(
                f"episode_seconds must be positive and finite, got {self.episode_seconds}"
            )
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {self.timeout_s}")
        if self.start_margin < 0:
            raise ValueError(f"start_margin must be >= 0, got {self.start_margin}")
        if not (self.start_radius >= 0 and math.isfinite(self.start_radius)):
            raise ValueError(
                f"start_radius must be >= 0 and finite (0: the whole reachable "
                f"free space), got {self.start_radius}"
            )
        if not self.speed > 0:
            raise ValueError(f"speed must be positive, got {self.speed}")
        if self.boxes and (
            len(self.boxes) != 2
            or not 1 <= self.boxes[0] <= self.boxes[1]
            or self.boxes[1] > MAX_BOXES
        ):
            raise ValueError(
                f"boxes must be [min, max] with 1 <= min <= max <= {MAX_BOXES} "
                f"(or empty: none), got {self.boxes}"
            )
        if self.run.boxes:
            raise ValueError(
                "run.boxes: a campaign draws each episode's boxes itself; use boxes: [min, max]"
            )
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        if not self.worker_memory_mb >= 0:
            raise ValueError(
                f"worker_memory_mb must be >= 0 (0: no limit), got {self.worker_memory_mb}"
            )
        if self.worker_episodes < 0:
            raise ValueError(
                f"worker_episodes must be >= 0 (0: never replace), got {self.worker_episodes}"
            )
        if not self.out:
            raise ValueError("out must name a directory")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"seed must lie in [0, 2^32), got {self.seed}")
        # The per-episode keys (policy, script, start, ...) are the generator's; the rest of
        # `run` must make a valid run.
        dataclasses.replace(
            self.run, policy="stop", controller=self.controller, duration=self.episode_seconds
        ).validate()
        return self


def load_campaign_config(path=None):
    """Reads a `CampaignConfig` from YAML (defaults for missing keys); None gives the defaults."""
    if path is None:
        return CampaignConfig()
    try:
        return yaml_load_typed(schema=CampaignConfig, filename=str(path), defaults=CampaignConfig())
    except (RuntimeError, yaml.YAMLError) as e:  # Wrong keys or types; broken YAML.
        raise ValueError(f"bad campaign config file {path}: {one_line(e)}") from None
