"""Run configuration of the teleop diagram (`TeleopConfig`), loadable from YAML.

Example YAML (every key optional; unknown and repeated keys are an error):

    robot: double         # (or `dynamics: double`, the older name)
    policy: forward
    rig: front
    duration: 10.0
    cbf: {d_c: 0.1, alpha: 0.5, beta: 1.0, batch_size: 10}
    limits: {max_speed: 2.0}
    start: [-2.0, 0.0, -0.4, 3.14159]
    depth_noise: {preset: d435, frame_drop: 0.05, latency_ms: 100}

Each option is declared once, as a field made by `options.option` with its help, choices and
range; the YAML schema, the teleop and campaign flags, the validation and the option tables
(README, docs/options.md) are derived from it. Adding a run option is one field:

    wheel_slip: float = option(
        0.0, help="fraction of a command lost to slip", range="[0, 1)", flag=True
    )

reads `wheel_slip: 0.1` from YAML, takes `--wheel-slip 0.1` in the teleop and the campaign
(`run.wheel_slip`), refuses 1.5 with one line, and shows up in the tables after
`python -m diagrams.options --write`. `validate()` and `load_config` raise `errors.UserError`
naming the file, key and value, before anything is built.
"""

import dataclasses
import math
import os
import typing
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterator, List, Literal, Optional, Tuple, Union

from nerfcbf_drake.baselines.settings import NerfNavConfig
from nerfcbf_drake.errors import UserError, one_line
from nerfcbf_drake.options import check_options, load_yaml, option
from nerfcbf_drake.registry import (
    CONTROLLERS,
    MAPPING_MODES,
    POLICIES,
    PREDICTORS,
    RIGS,
    ROBOTS,
    Registry,
)
from nerfcbf_drake.robots.dynamics import PlantLimits
from nerfcbf_drake.robots.robot import ROBOT_SPECS
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.scenes.boxes import SceneBox
from nerfcbf_drake.scenes.scene import UP_AXES
from nerfcbf_drake.sensing.depth_noise import DepthNoiseConfig
from nerfcbf_drake.sensing.rig import make_rig
from nerfcbf_drake.sim.policies import ScriptSegment, intent_names

SCRIPT_POLICIES = ("scripted", "velocity-script", "key-script")  # They play `script`.
# nerf.depth_renderer.STORAGES, named here so that a config loads without torch (tested equal).
MapStorage = Literal["dense", "blocks"]
MAP_STORAGES = typing.get_args(MapStorage)
MAX_YAW = 1e3  # rad: a start yaw beyond this is a typo, not a heading.
_MODEL_CHOICES = "; ".join(
    f"{spec.name}: {', '.join(spec.models)}"
    for spec in ROBOT_SPECS.values()
    if len(spec.models) > 1
)

if TYPE_CHECKING:
    from nerfcbf_drake.robots.robot import Robot


class _OrEmpty:
    """A registry's names and '' (the option's "default from elsewhere")."""

    def __init__(self, registry: Registry) -> None:
        self._registry = registry

    @property
    def names(self) -> Tuple[str, ...]:
        return self._registry.names

    def __iter__(self) -> Iterator[str]:
        return iter(("",) + self._registry.names)

    def __contains__(self, name: object) -> bool:
        return name == "" or name in self._registry

    def check(self, name: str) -> str:
        return name if name == "" else self._registry.check(name)

    def help_text(self) -> str:
        return self._registry.help_text()


@dataclass
class TeleopConfig:
    """Everything `diagrams.room1_teleop` needs; the command-line flags override these."""

    robot: str = option(
        "single",
        help="the robot: its plant, low-level controller and top-level model (single, double, "
        "dubins: the planar model itself, stepped exactly)",
        choices=ROBOTS,
        flag=True,
        aliases=("dynamics",),
    )
    model: str = option(
        "",
        help="the top-level model the filter reasons with, where the robot has several "
        f"(empty: the robot's default); {_MODEL_CHOICES}",
        flag=True,
    )
    policy: str = option("teleop", help="the nominal command", choices=POLICIES, flag=True)
    # The NeRF map with live tracking (the robot's own map and pose), or ground truth (renders
    # the true room at the true state: the reference a map is measured against).
    predictor: str = option("nerf", help="foresight", choices=PREDICTORS, flag=True)
    map: str = option(
        "",
        help="NeRF map checkpoint (empty: the scene's shipped map, else one built and cached "
        "on first use); one built for an earlier version of the scene loads with a warning",
        flag=True,
    )
    scan_radius: float = option(
        0.0,
        help="meters from the start a map build explores when the scene has no map yet "
        "(0: the scene's diagonal, at most 15 m)",
        range="[0, 1e4]",
        flag=True,
        metavar="M",
    )
    mapping: str = option(
        "thread", help="online mapping of the NeRF", choices=MAPPING_MODES, flag=True
    )
    map_window: bool = option(
        True,
        help="keep the NeRF map's grid where its build put it (default: the map grows past "
        "that region with what the robot sees, a dense map's window moving, a block map's grid "
        "extending; beyond a fixed one the robot sees a wall)",
        flag="--fixed-map-window",
    )
    # "blocks": nerf.blocks.RenderBlocks, the same depths with less memory where the map is
    # mostly open or unknown space; `nerf.build.BuildConfig.storage` for a map built with it.
    map_storage: MapStorage = option(
        "dense",
        help="what the NeRF renderer reads: the dense grid, or 8^3 blocks near surfaces; a map "
        "built on first use with 'blocks' is a block build (SDF and colour on blocks), cached "
        "apart",
        flag=True,
    )
    controller: str = option(
        "visual-cbf",
        help="the safety system between the policy and the plant",
        choices=CONTROLLERS,
        flag=True,
    )
    # The full rig by default, so reversing and strafing are filtered too; "front" is the
    # paper's single camera (the paper experiments).
    rig: str = option(
        "",
        help="depth cameras on the body (empty: the robot's default, ring4-tall, or cube6 for a "
        "robot that climbs)",
        choices=_OrEmpty(RIGS),
        flag=True,
    )
    scene: str = option(
        "",
        help="room file (OBJ, PLY, STL, glTF/GLB, SDF or URDF) or a shipped scene's name: "
        "room1, multiroom, corridor_poles, office (empty: Room1)",
        flag=True,
    )
    scene_up: str = option(
        "z",
        help="the scene file's up axis; y rotates a y-up file into z-up",
        choices=UP_AXES,
        flag=True,
    )
    start: List[float] = option(
        default_factory=list,
        help="start pose [x, y, z, yaw] (m, rad; empty: the scene's, ~2.5 m from a wall, "
        "facing it)",
        flag=True,
        metavar=("X", "Y", "Z", "YAW"),
    )
    duration: float = option(
        math.inf,
        help="seconds of simulated time (.inf: until stopped)",
        range="(0, inf]",
        flag=True,
    )
    headless: bool = option(False, help="no Meshcat, no real-time pacing", flag=True)
    realtime_rate: float = option(
        1.0,
        help="target real-time rate when not headless (0: as fast as it goes)",
        range="[0, 1e3]",
        flag=True,
    )
    meshcat_host: str = option(
        "localhost",
        help="the interface Meshcat listens on; any other than loopback lets everyone who can "
        "reach it on that network open the page and drive the robot",
        flag=True,
    )
    seed: int = option(0, help="seed of the run", range="[0, 4294967296)", flag=True)
    out: str = option(
        "", help="directory for metrics.json and log.csv (empty: write nothing)", flag=True
    )
    record: str = option(
        "",
        help="MCAP file recording each tick as ROS 2 messages: depth per camera, camera info, "
        "odometry, nominal and filtered command, the filter's state (empty: none; "
        "diagrams.room1_teleop, needs the ros2 extra)",
        flag=True,
    )
    allow_unsafe_start: bool = option(
        False,
        help="start even if the start pose is not in free space (inside furniture, a wall, "
        "outside the room): a warning, not an error",
        flag=True,
    )
    forward_magnitude: float = option(
        1.0,
        help="policy forward's command: m/s (m/s^2 for the double integrator)",
        range="[-100, 100]",
    )
    script: List[ScriptSegment] = option(
        default_factory=list,
        help="piecewise-constant commands of the policies scripted, velocity-script and key-script",
    )
    cbf: CbfConfig = option(
        default_factory=lambda: CbfConfig(d_c=None, beta=None),
        help="the barrier and its candidate search (d_c, beta null: the robot's defaults)",
    )
    allow_small_d_c: bool = option(
        False,
        help="accept a cbf.d_c below the robot's body radius plus its measured tracking bound",
        flag=True,
    )
    gap_steps: int = option(
        0,
        help="after a ground-truth run, the optimality gap at up to this many intervened steps "
        "(the filter's change against the least certified one on a dense command grid, "
        "evaluation.optimality; about 1000-1500 predictions a step); 0: not measured",
        range="[0, 100000]",
        flag=True,
    )
    limits: Optional[PlantLimits] = option(
        None,
        help="the top-level model's limits (null: the robot's, those its tracking bound was "
        "measured for; the planar robots': PlantLimits' defaults)",
    )
    depth_noise: DepthNoiseConfig = option(
        default_factory=DepthNoiseConfig,
        help="the CBF camera's depth as a real sensor delivers it (default: Drake's render)",
    )
    # The world changed since the map was built: the map is stale there.
    boxes: List[SceneBox] = option(
        default_factory=list, help="boxes added to the scene (empty: the scene as its file has it)"
    )
    nerf_nav: NerfNavConfig = option(
        default_factory=NerfNavConfig,
        help="NeRF-Navigation's settings (controller nerf-navigation)",
    )

    def validate(self) -> "TeleopConfig":
        """Returns self; raises `UserError` naming the key and the value that is wrong."""
        try:
            self._validate()
        except UserError:
            raise
        except ValueError as e:  # The nested configs' and registries' checks.
            raise UserError(one_line(e)) from None
        return self

    def _validate(self) -> None:
        check_options(self)  # Every option's type, choices and range.
        if self.start and len(self.start) != 4:
            raise ValueError(f"start must be [x, y, z, yaw], got {self.start}")
        if self.start and not abs(self.start[3]) <= MAX_YAW:
            raise UserError(
                f"start yaw must lie in [-{MAX_YAW:g}, {MAX_YAW:g}] rad, got {self.start[3]:g}"
            )
        if self.policy in SCRIPT_POLICIES and not self.script:
            raise UserError(f"policy '{self.policy}' needs a non-empty 'script' list in the config")
        robot = self.make_robot()
        model = robot.model
        if not robot.plant_is_model and self.controller != "visual-cbf":
            raise UserError(
                f"controller '{self.controller}' (a baseline) reasons with the planar models "
                f"only; robot '{self.robot}' needs controller visual-cbf"
            )
        if model.can_climb and self.predictor == "nerf":
            raise UserError(
                f"predictor 'nerf' cannot protect robot '{self.robot}' yet: the maps were "
                "scanned at the planar robots' height (space above and below they never saw "
                "reads as solid) and NeRF SLAM tracks x, y and yaw only; use --predictor "
                "ground-truth (docs/robots.md)"
            )
        # A script holds the model's commands; velocity and key scripts hold the intent
        # [forward, left, yaw] ([forward, left, up, yaw] for a model that climbs).
        intent = self.policy in ("velocity-script", "key-script")
        command_size = len(intent_names(model)) if intent else model.command_size
        for i, segment in enumerate(self.script):
            if len(segment.command) != command_size:
                raise UserError(
                    f"script[{i}].command has {len(segment.command)} entries; "
                    + (
                        f"policy '{self.policy}' segments for model '{model.name}' have "
                        f"{command_size} [{', '.join(intent_names(model))}]"
                        if intent
                        else f"'{model.name}' commands have {command_size} "
                        f"[{', '.join(model.command_names)}]"
                    )
                )
        rig = self.rig_name()
        depth_max = make_rig(rig).depth_max  # The nearest far range of its cameras.
        # d_c is meters of clearance for the visual barrier (and NeRF-Navigation's diagnostic
        # h); the density CBF's d_c is a density level in 1/m, negative in the paper (-20..-40).
        d_c = robot.default_d_c if self.cbf.d_c is None else self.cbf.d_c
        if self.controller != "density-cbf":
            if not 0.0 <= d_c < depth_max:
                raise UserError(
                    f"cbf.d_c must lie in [0, {depth_max:g}) m (depth_max of rig "
                    f"'{rig}'), got {d_c}"
                )
            robot.check_d_c(d_c, self.allow_small_d_c)
        beta = robot.default_beta if self.cbf.beta is None else self.cbf.beta
        checked = {"cbf": dataclasses.replace(self.cbf, d_c=d_c, beta=beta)}
        for key in ("cbf", "limits", "nerf_nav"):  # Their checks across options.
            try:
                value = checked.get(key, getattr(self, key))
                if value is not None:
                    value.validate()
            except ValueError as e:
                raise UserError(f"{key}: {one_line(e)}") from None
        self.depth_noise.validate()  # Its messages name depth_noise.<key>.
        for i, box in enumerate(self.boxes):
            box.validate(f"boxes[{i}]")

    def make_robot(self) -> "Robot":
        """The robot with its top-level model and limits (`robots.robot.make_robot`)."""
        return ROBOTS.create(self.robot, self.model or None, self.limits)

    def rig_name(self) -> str:
        """`rig`, or the robot's default: cube6 (sees up and down) for a model that climbs."""
        if self.rig:
            return self.rig
        return "cube6" if self.make_robot().model.can_climb else "ring4-tall"

    def resolved(self) -> "TeleopConfig":
        """A copy with the robot's defaults written in: the model, its limits, the rig,
        cbf.d_c (`Robot.default_d_c`, from the measured tracking bound) and cbf.beta
        (`Robot.default_beta`). The config itself is not changed."""
        robot = self.make_robot()
        cbf = dataclasses.replace(
            self.cbf,
            d_c=robot.default_d_c if self.cbf.d_c is None else self.cbf.d_c,
            beta=robot.default_beta if self.cbf.beta is None else self.cbf.beta,
        )
        return dataclasses.replace(
            self,
            model=robot.model.name,
            limits=dataclasses.replace(robot.model.limits),
            rig=self.rig_name(),
            cbf=cbf,
        )


def load_config(path: Optional[Union[str, os.PathLike]] = None) -> TeleopConfig:
    """Reads a `TeleopConfig` from YAML (defaults for missing keys); None gives the defaults.

    Raises:
        UserError: one line naming the file, line and key (`options.load_yaml`).
    """
    if path is None:
        return TeleopConfig()
    return load_yaml(TeleopConfig, path)
