"""Run configuration of the teleop diagram, loadable from YAML with Drake's `yaml_load_typed`.

Example YAML (every key optional; unknown keys are an error):

    dynamics: double
    policy: forward
    rig: front
    duration: 10.0
    cbf: {d_c: 0.1, alpha: 0.5, beta: 1.0, batch_size: 10}
    limits: {max_speed: 2.0}
    start: [-2.0, 0.0, -0.4, 3.14159]
    depth_noise: {preset: d435, frame_drop: 0.05, latency_ms: 100}

`validate()` and `load_config` raise `errors.UserError` naming the file, key and value: every
number must be finite (only `duration` may be .inf) and in range, before anything is built.
"""

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import List, Optional, Union

import yaml
from pydrake.common.yaml import yaml_load_typed

from nerfcbf_drake.errors import UserError, one_line
from nerfcbf_drake.registry import CONTROLLERS, MAPPING_MODES, POLICIES, PREDICTORS, RIGS
from nerfcbf_drake.robots.dynamics import MODELS, PlantLimits, make_model
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.scenes.boxes import SceneBox
from nerfcbf_drake.sensing.depth_noise import DepthNoiseConfig
from nerfcbf_drake.sensing.rig import make_rig
from nerfcbf_drake.sim.policies import ScriptSegment

SCRIPT_POLICIES = ("scripted", "velocity-script", "key-script")  # They play `script`.
# nerf.fast_render.STORAGES, named here so that a config loads without torch (tested equal).
MAP_STORAGES = ("dense", "blocks")


@dataclass
class TeleopConfig:
    """Everything `diagrams.room1_teleop` needs; the command-line flags override these."""

    dynamics: str = "single"  # single | double | dubins.
    policy: str = "teleop"  # a name in registry.POLICIES.
    # Foresight: the NeRF map with live tracking (the robot's own map and pose), or ground
    # truth (renders the true room at the true state: the reference a map is measured
    # against).
    predictor: str = "nerf"  # a name in registry.PREDICTORS.
    map: str = ""  # NeRF checkpoint; empty: the scene's shipped map, else build and cache one.
    # meters from the start that a map build explores (nerf.scan); 0: min(scene diagonal, 15).
    scan_radius: float = 0.0
    mapping: str = "thread"  # online mapping of the NeRF (registry.MAPPING_MODES).
    # The NeRF map's window follows the robot past the region its build covered (nerf.window);
    # False: it stays, and beyond it the robot sees a wall (unknown space).
    map_window: bool = True
    # What the NeRF renderer and min-depth query read (nerf.fast_render.STORAGES): "dense",
    # the grid snapshot; "blocks", 8^3 blocks near surfaces (nerf.blocks.RenderBlocks: the
    # same depths, less memory where the map is mostly open or unknown space). A map built on
    # first use with "blocks" is a block build (`nerf.build.BuildConfig.storage`: fused,
    # trained and grown online on blocks, colour included), cached apart from the dense one.
    map_storage: str = "dense"
    controller: str = "visual-cbf"  # the safety system (registry.CONTROLLERS).
    # The depth cameras on the body (registry.RIGS): the full rig by default, so reversing and
    # strafing are filtered too; "front" is the paper's single camera (the paper experiments).
    rig: str = "ring4-tall"
    scene: str = ""  # mesh or SDF file; empty: the shipped Room1 stand-in.
    scene_up: str = "z"  # the scene file's up axis: z, or y (rotated into z-up).
    start: List[float] = field(default_factory=list)  # [x, y, z, yaw]; empty: scene default.
    duration: float = math.inf  # seconds of simulated time; inf runs until stopped.
    headless: bool = False  # no Meshcat, no real-time pacing.
    realtime_rate: float = 1.0  # target real-time rate when not headless.
    seed: int = 0
    out: str = ""  # directory for metrics.json and log.csv; empty: write nothing.
    # Start even where the robot's body is not in free space (inside furniture, a wall, outside
    # the room): a warning instead of an error, for experiments that need such starts.
    allow_unsafe_start: bool = False
    forward_magnitude: float = 1.0  # m/s (or m/s^2 for the double integrator).
    script: List[ScriptSegment] = field(default_factory=list)  # for policy "scripted".
    cbf: CbfConfig = field(default_factory=CbfConfig)
    # After a ground-truth run, the optimality gap at up to this many intervened steps (the
    # filter's change against the least certified one on a dense command grid,
    # evaluation.optimality; about 1000-1500 predictions a step); 0: not measured.
    gap_steps: int = 0
    limits: PlantLimits = field(default_factory=PlantLimits)
    # The CBF camera's depth as a real sensor delivers it (depth_noise; default: Drake's render).
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    # Boxes added to the scene (the world changed since the map was built: the map is stale
    # there; nerfcbf_drake.scenes.boxes). Empty: the scene as its file describes it.
    boxes: List[SceneBox] = field(default_factory=list)

    def validate(self):
        """Returns self; raises `UserError` naming the key and the value that is wrong."""
        try:
            self._validate()
        except UserError:
            raise
        except ValueError as e:  # The nested configs' and registries' checks.
            raise UserError(one_line(e)) from None
        return self

    def _validate(self):
        if self.dynamics not in MODELS:
            raise ValueError(f"unknown dynamics '{self.dynamics}'; choose one of {sorted(MODELS)}")
        POLICIES.check(self.policy)
        PREDICTORS.check(self.predictor)
        CONTROLLERS.check(self.controller)
        MAPPING_MODES.check(self.mapping)
        RIGS.check(self.rig)
        if self.start and len(self.start) != 4:
            raise ValueError(f"start must be [x, y, z, yaw], got {self.start}")
        if not self.duration > 0:
            raise ValueError(f"duration must be positive, got {self.duration}")
        if self.policy in SCRIPT_POLICIES and not self.script:
            raise UserError(f"policy '{self.policy}' needs a non-empty 'script' list in the config")
        # A script holds plant commands, but velocity and key scripts hold [forward, left, yaw].
        three = self.policy in ("velocity-script", "key-script")
        command_size = 3 if three else make_model(self.dynamics).command_size
        for i, segment in enumerate(self.script):
            if len(segment.command) != command_size:
                raise UserError(
                    f"script[{i}].command has {len(segment.command)} entries; "
                    + (
                        f"policy '{self.policy}' segments have 3 [forward, left, yaw]"
                        if three
                        else f"'{self.dynamics}' commands have {command_size}"
                    )
                )
        for key, value in _numbers(self):
            if not (math.isfinite(value) or (key == "duration" and value == math.inf)):
                raise UserError(f"{key} must be a finite number, got {value}")
        depth_max = make_rig(self.rig).depth_max  # The nearest far range of its cameras.
        # d_c is meters of clearance for the visual barrier (and NeRF-Navigation's diagnostic
        # h); the density CBF's d_c is a density level in 1/m, negative in the paper (-20..-40).
        if self.controller != "density-cbf" and not 0.0 <= self.cbf.d_c < depth_max:
            raise UserError(
                f"cbf.d_c must lie in [0, {depth_max:g}) m (depth_max of rig "
                f"'{self.rig}'), got {self.cbf.d_c}"
            )
        if self.cbf.beta < 0.0:
            raise UserError(f"cbf.beta must be non-negative, got {self.cbf.beta}")
        if not 0 <= self.seed < 2**32:
            raise UserError(f"seed must lie in [0, 2^32), got {self.seed}")
        if self.gap_steps < 0:
            raise UserError(f"gap_steps must be >= 0 (0: off), got {self.gap_steps}")
        if self.scan_radius < 0.0:
            raise UserError(f"scan_radius must be >= 0 (0: the default), got {self.scan_radius}")
        if self.map_storage not in MAP_STORAGES:
            raise UserError(
                f"map_storage must be one of {', '.join(MAP_STORAGES)}, got {self.map_storage!r}"
            )
        if self.realtime_rate < 0.0:
            raise UserError(f"realtime_rate must be non-negative, got {self.realtime_rate}")
        for key in ("cbf", "limits"):
            try:
                getattr(self, key).validate()
            except ValueError as e:
                raise UserError(f"{key}: {one_line(e)}") from None
        self.depth_noise.validate()  # Its messages name depth_noise.<key>.
        for i, box in enumerate(self.boxes):
            box.validate(f"boxes[{i}]")


def _numbers(config, prefix=""):
    """(dotted key, value) of every number in a dataclass config, nested ones included."""
    for f in dataclasses.fields(config):
        value, key = getattr(config, f.name), prefix + f.name
        items = list(enumerate(value)) if isinstance(value, list) else [(None, value)]
        for i, item in items:
            item_key = key if i is None else f"{key}[{i}]"
            if dataclasses.is_dataclass(item):
                yield from _numbers(item, item_key + ".")
            elif isinstance(item, (int, float)) and not isinstance(item, bool):
                yield item_key, item
            elif isinstance(item, list):
                yield from (
                    (f"{item_key}[{j}]", v)
                    for j, v in enumerate(item)
                    if isinstance(v, (int, float)) and not isinstance(v, bool)
                )


def load_config(path: Optional[Union[str, os.PathLike]] = None) -> TeleopConfig:
    """Reads a `TeleopConfig` from YAML (defaults for missing keys); None gives the defaults."""
    if path is None:
        return TeleopConfig()
    try:
        return yaml_load_typed(schema=TeleopConfig, filename=str(path), defaults=TeleopConfig())
    except Exception as e:  # yaml, Drake's loader and type conversions raise many types.
        raise UserError(f"bad config file {path}: {_explain(path, e)}") from None


def _explain(path, error):
    """One line on what is wrong in a config file: the offending key when one can be found."""
    if isinstance(error, AssertionError):  # Drake's loader asserts on a wrong node type.
        what = "wrong type of value for this key"
    elif isinstance(error, (RuntimeError, OSError)):
        what = one_line(error)
    else:
        what = f"{type(error).__name__}: {one_line(error)}"

    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except Exception:
        return what  # Unreadable, or not YAML: the loader's message says where.
    if not isinstance(data, dict):
        return what
    for key, value in data.items():
        try:
            yaml_load_typed(
                schema=TeleopConfig, data=yaml.safe_dump({key: value}), defaults=TeleopConfig()
            )
        except Exception:
            return f"key '{key}' (value {value!r}): {what}"
    return what
