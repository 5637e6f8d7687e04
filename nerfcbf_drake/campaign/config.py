"""What a campaign runs: `CampaignConfig`, loadable from YAML (`options.load_yaml`).

Example YAML (every key optional; unknown and repeated keys are an error):

    scenes: [models/room1/room1.obj]
    episodes: 300
    robots: [single, double, dubins]    # (or `dynamics:`, the older name)
    predictors: [ground-truth]
    families: [forward, any, reverse]
    boxes: [1, 3]             # 1 to 3 boxes per episode, put in after mapping (stale map)
    episode_seconds: 8.0
    run:                      # a TeleopConfig: options every episode shares
      cbf: {d_c: 0.1, alpha: 0.5}
"""

import dataclasses
import typing
from dataclasses import dataclass
from typing import List, Literal, Optional

from nerfcbf_drake.baselines.settings import NerfNavConfig
from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.options import check_options, load_yaml, option
from nerfcbf_drake.registry import CONTROLLERS, PREDICTORS, ROBOTS
from nerfcbf_drake.safety.cbf import CbfConfig

# The filter's step watchdog in a campaign (ms; `CbfConfig.step_budget_ms`, 2 s in teleop):
# an hour, i.e. never. At 2 s it braked steps of the committed full campaign's ground-truth
# part that ran at load 20-50: 13 of its first 84 episodes differ from a rerun on a quieter
# machine, each only where a step had taken over 2 s (docs/campaigns.md).
CAMPAIGN_STEP_BUDGET_MS = 3.6e6

MAX_BOXES = 10  # Boxes per episode at most.
MAX_WORKERS = 1024  # Ray actors at most (more than this machine's cores: a warning).
# Families of nominal commands (see generator.FAMILY_HELP), in report order: the default...
DefaultFamily = Literal[
    "forward", "any", "reverse", "strafe", "spin-and-go", "adversarial", "teleop"
]
# ...and those a campaign may name but does not run by default: `paper` is the paper's one
# manoeuvre (perturbed starts facing the wall, straight ahead), for the paper suite;
# `paper-runs` the same manoeuvre with the paper experiments' seeded runs.
ExtraFamily = Literal["paper", "paper-runs"]
# ...and the 3-D families, for robots that climb only (their commands have a vertical part).
ClimbFamily = Literal["climb", "descend", "any-3d", "adversarial-3d"]
Family = Literal[DefaultFamily, ExtraFamily, ClimbFamily]
FAMILIES = typing.get_args(DefaultFamily)
EXTRA_FAMILIES = typing.get_args(ExtraFamily)
CLIMB_FAMILIES = typing.get_args(ClimbFamily)
# Controllers whose settings beyond `run` live in the campaign (`nerf_nav`).
BASELINE_CONTROLLERS = ("nerf-navigation", "density-cbf")
# The run options each episode's spec sets (`generator.teleop_config`), and those a headless
# campaign with starts drawn in free space has no use for: the campaign's command line offers
# every other run option's flag (`run.<key>`).
EPISODE_KEYS = (
    "robot",
    "model",
    "predictor",
    "controller",
    "scene",
    "start",
    "duration",
    "headless",
    "seed",
    "out",
    "policy",
    "script",
    "boxes",
)
NOT_CAMPAIGN_FLAGS = EPISODE_KEYS + (
    "realtime_rate",
    "meshcat_host",
    "allow_unsafe_start",
    "record",
)


def _campaign_run() -> TeleopConfig:
    # NeRF mapping runs inline, so an episode never depends on how fast a mapping thread got
    # CPU (the reason the paper experiments map inline too); the filter's wall-clock step
    # watchdog is lifted (CAMPAIGN_STEP_BUDGET_MS) for the same reason: a campaign scores the
    # filter's decisions, its step times are reported.
    return TeleopConfig(
        mapping="inline",
        cbf=CbfConfig(d_c=None, beta=None, step_budget_ms=CAMPAIGN_STEP_BUDGET_MS),
    )


def _one_per_core() -> int:
    import os

    return os.cpu_count() or 1


@dataclass
class CampaignConfig:
    """A campaign: the cells (scene x plant x predictor x family) and how each episode runs."""

    scenes: List[str] = option(
        default_factory=list,
        help="scene files or shipped scene names (room1, multiroom, corridor_poles, office; "
        "empty: Room1)",
        flag="--scene",
        metavar="PATH",
    )
    episodes: int = option(
        210,
        help="episodes in total, dealt round-robin over the cells",
        range="[1, 10000000]",
        flag=True,
    )
    robots: List[str] = option(
        default_factory=lambda: ["single", "double", "dubins"],
        help="robots, each with its default top-level model (single, double, dubins: the "
        "planar plants)",
        choices=ROBOTS,
        flag="--robot",
        aliases=("dynamics",),
    )
    predictors: List[str] = option(
        default_factory=lambda: ["ground-truth"],
        help="foresight models",
        choices=PREDICTORS,
        flag="--predictor",
    )
    families: List[Family] = option(
        default_factory=lambda: list(FAMILIES),
        help="nominal command families (paper, paper-runs and the 3-D families climb, "
        "descend, any-3d, adversarial-3d of robots that climb: only when named)",
        flag=True,
        metavar="FAMILY",
    )
    controller: str = option("visual-cbf", help="the safety system", choices=CONTROLLERS, flag=True)
    seed: int = option(0, help="seed of the campaign", range="[0, 4294967296)", flag=True)
    episode_seconds: float = option(
        8.0, help="simulated seconds per episode", range="(0, 1e5]", flag=True
    )
    timeout_s: float = option(
        300.0,
        help="wall seconds an episode may take before it counts as failed",
        range="(0, 1e6]",
        flag="--timeout",
    )
    start_margin: float = option(
        0.3, help="true clearance of a start pose at least, m", range="[0, 100]", flag=True
    )
    start_radius: float = option(
        0.0,
        help="starts lie within this planar distance of the scene's default start, m (0: "
        "anywhere in its reachable free space)",
        range="[0, 1e4]",
        flag=True,
    )
    speed: float = option(
        1.0, help="top nominal speed of the scripted families, m/s", range="(0, 100]", flag=True
    )
    out: str = option("out/campaign", help="campaign directory (resumed if it exists)", flag=True)
    address: str = option(
        "", help="Ray cluster to join (auto, HOST:PORT; empty: a private local Ray)", flag=True
    )
    # The world changed since the map was built (campaign.boxes).
    boxes: List[int] = option(
        default_factory=list,
        help="put MIN..MAX boxes into the scene per episode after mapping, one in the robot's "
        "way (the NeRF map is stale there; empty: none)",
        range=f"[1, {MAX_BOXES}]",
        flag=True,
        metavar=("MIN", "MAX"),
    )
    workers: int = option(
        default_factory=_one_per_core,
        help="parallel episodes, Ray actors (0: in this process)",
        range=f"[0, {MAX_WORKERS}]",
        flag=True,
        shown="one per core",
    )
    # Drake keeps every diagram built from Python LeafSystems alive (pydrake's reference
    # cycles; see docs/campaigns.md), ~25 MB per 5 s episode, so a long-lived worker grows
    # until the machine runs out of memory; a fresh process frees it. Results do not depend
    # on it.
    worker_episodes: int = option(
        50,
        help="episodes a Ray worker runs before a fresh process replaces it (0: never)",
        range="[0, 1000000]",
        flag=True,
    )
    # A NeRF episode leaks its map's working copy with the diagram (~200 MB measured), so
    # NeRF workers reach this first.
    worker_memory_mb: float = option(
        3000.0,
        help="replace a Ray worker whose resident memory exceeds this after an episode, MB "
        "(0: no limit)",
        range="[0, 1e7]",
        flag=True,
    )
    run: TeleopConfig = option(
        default_factory=_campaign_run,
        help="run options every episode shares (mapping inline and no step watchdog by default)",
    )
    nerf_nav: NerfNavConfig = option(
        default_factory=NerfNavConfig,
        help="NeRF-Navigation's settings (controller nerf-navigation only; part of its "
        "identity then)",
    )
    episode_logs: bool = option(
        False,
        help="keep every episode's per-step log.csv and metrics.json in OUT/episodes/<id>/ "
        "(what the paper experiments' figures read; ~100 kB per 10 s episode); not part of "
        "the campaign's identity",
    )

    def validate(self) -> "CampaignConfig":
        """Returns self; raises `UserError` naming the key and the value that is wrong."""
        check_options(self)
        if not self.robots or not self.predictors or not self.families:
            raise UserError("robots, predictors and families must each name at least one")
        for name, values in (
            ("scenes", self.scenes),
            ("robots", self.robots),
            ("predictors", self.predictors),
            ("families", self.families),
        ):
            if len(set(values)) != len(values):
                raise UserError(f"{name} lists a value twice: {values}")
        climbing = [f for f in self.families if f in CLIMB_FAMILIES]
        for robot in self.robots:
            can_climb = (
                dataclasses.replace(self.run, robot=robot, model="").make_robot().model.can_climb
            )
            if climbing and not can_climb:
                raise UserError(
                    f"families: {', '.join(climbing)} need a robot that climbs; robot "
                    f"'{robot}' moves at one height (run it in a campaign of its own)"
                )
            if self.boxes and can_climb:
                raise UserError(
                    f"boxes: {self.boxes} span a planar robot's height band on its planar path; "
                    f"robot '{robot}' climbs (a campaign with boxes takes planar robots only)"
                )
        if self.boxes and (len(self.boxes) != 2 or not self.boxes[0] <= self.boxes[1]):
            raise UserError(
                f"boxes must be [min, max] with 1 <= min <= max <= {MAX_BOXES} "
                f"(or empty: none), got {self.boxes}"
            )
        if self.run.boxes:
            raise UserError(
                "run.boxes: a campaign draws each episode's boxes itself; use boxes: [min, max]"
            )
        if self.run.nerf_nav != NerfNavConfig():
            raise UserError(
                "run.nerf_nav: a campaign's NeRF-Navigation settings are its nerf_nav "
                "(part of its identity)"
            )
        if self.run.record:
            raise UserError(
                f"run.record: a campaign records no episode (got {self.run.record!r}); "
                "rerun one with its replay config and room1_teleop --record"
            )
        if not self.out:
            raise UserError("out must name a directory")
        # The per-episode keys (policy, script, start, ...) are the generator's; the rest of
        # `run` must make a valid run.
        dataclasses.replace(
            self.run, policy="stop", controller=self.controller, duration=self.episode_seconds
        ).validate()
        self.nerf_nav.validate()
        return self


def resolved_runs(config: CampaignConfig) -> List[TeleopConfig]:
    """The campaign's `run` with each robot's defaults written in (`TeleopConfig.resolved`),
    one per robot in `robots` order."""
    return [dataclasses.replace(config.run, robot=r, model="").resolved() for r in config.robots]


def per_robot(config: CampaignConfig, value: "typing.Callable[[TeleopConfig], object]") -> str:
    """A run setting as reports word it: one value when every robot resolves it alike, else
    `value (robot) / value (robot)`."""

    def text(v: object) -> str:
        return f"{v:g}" if isinstance(v, float) else str(v)

    values = [text(value(run)) for run in resolved_runs(config)]
    if len(set(values)) == 1:
        return values[0]
    return " / ".join(f"{v} ({r})" for v, r in zip(values, config.robots))


def load_campaign_config(path: Optional[str] = None) -> CampaignConfig:
    """Reads a `CampaignConfig` from YAML (defaults for missing keys); None gives the defaults.

    Raises:
        UserError: one line naming the file, line and key (`options.load_yaml`).
    """
    if path is None:
        return CampaignConfig()
    return load_yaml(CampaignConfig, path, what="campaign config file")
