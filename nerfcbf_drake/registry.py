"""The named choices of a run (controller, policy, predictor, mapping mode), one registry each.

A `Registry` maps each name a user may write (in the YAML config or on the command line) to a
one-line help text and a factory. The config validation (`config.TeleopConfig.validate`), the
factories (`diagram.make_controller`, `make_policy`, `make_predictor`; `NerfSlam`'s mapping
mode) and the command-line choices all read these objects, so adding a choice is one entry here.

The factories import their systems when called: reading a name list (the config, argparse)
must not load torch, the baselines or the NeRF code.
"""

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Optional, Tuple

from nerfcbf_drake.errors import UserError


@dataclass(frozen=True)
class Choice:
    """One registered name: what it is (help) and how to make it (factory, or None)."""

    name: str
    help: str
    factory: Optional[Callable[..., Any]] = None


class Registry:
    """The names one setting accepts, in registration order.

    Iterating a registry yields its names, and `name in registry` tests membership, so it can
    stand wherever a tuple of names did (argparse `choices`, messages).
    """

    def __init__(self, kind: str):
        self.kind = kind  # What a name chooses ("controller"), for messages.
        self._choices: dict = {}

    def add(self, name: str, help: str, factory: Optional[Callable[..., Any]] = None) -> Choice:
        if name in self._choices:
            raise ValueError(f"{self.kind} '{name}' is registered twice")
        choice = Choice(name, help, factory)
        self._choices[name] = choice
        return choice

    @property
    def names(self) -> Tuple[str, ...]:
        return tuple(self._choices)

    def __iter__(self) -> Iterator[str]:
        return iter(self._choices)

    def __contains__(self, name: object) -> bool:
        return name in self._choices

    def __len__(self) -> int:
        return len(self._choices)

    def check(self, name: str) -> str:
        """Returns `name` if registered, else raises a one-line ValueError listing the choices."""
        if name not in self._choices:
            raise UserError(f"unknown {self.kind} '{name}'; choose one of {list(self.names)}")
        return name

    def get(self, name: str) -> Choice:
        return self._choices[self.check(name)]

    def create(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """Calls the factory registered for `name`."""
        choice = self.get(name)
        if choice.factory is None:
            raise ValueError(f"{self.kind} '{name}' has no factory")
        return choice.factory(*args, **kwargs)

    def help_text(self) -> str:
        """'name: help; name: help' for a command-line flag's help."""
        return "; ".join(f"{c.name}: {c.help}" for c in self._choices.values())


# ------------------------------------------------------------------------------------------
# Controllers: the system between the nominal policy and the plant. Every factory takes
# (config, model, predictor, scene) and returns a `safety.filter.SafetyController` (the ports
# of `VisualCbfFilter`).

CONTROLLERS = Registry("controller")


def _visual_cbf(config, model, predictor, scene):
    from nerfcbf_drake.safety.filter import RigCbfFilter, VisualCbfFilter
    from nerfcbf_drake.sensing.rig import make_rig

    cbf = dataclasses.replace(config.cbf, seed=config.seed)
    rig = make_rig(config.rig)
    if len(rig) == 1 and rig.metric == "z-depth":
        return VisualCbfFilter(model, predictor, cbf)  # The paper's barrier, unchanged.
    return RigCbfFilter(model, predictor, rig, cbf)


def _density_cbf(config, model, predictor, scene):
    from nerfcbf_drake.baselines import make_density_cbf_controller

    return make_density_cbf_controller(config, model, predictor, scene)


def _nerf_navigation(config, model, predictor, scene):
    from nerfcbf_drake.baselines import make_nerf_navigation_controller

    return make_nerf_navigation_controller(config, model, predictor, scene)


CONTROLLERS.add("visual-cbf", "the paper's discrete-time CBF on depth images", _visual_cbf)
CONTROLLERS.add(
    "density-cbf",
    "baseline: a CBF on the map's density at the estimated position (d_c in 1/m)",
    _density_cbf,
)
CONTROLLERS.add(
    "nerf-navigation",
    "baseline: NeRF-Navigation's receding-horizon trajectory optimisation on the density "
    "(settings: nerf_nav)",
    _nerf_navigation,
)

# ------------------------------------------------------------------------------------------
# Nominal policies. Every factory takes (config, model, meshcat) and returns a LeafSystem with
# input `state` and output `command` (see policies.py).

POLICIES = Registry("policy")


def _teleop(config, model, meshcat):
    from nerfcbf_drake.sim.policies import TeleopPolicy

    if meshcat is None:
        raise UserError(
            "policy 'teleop' needs Meshcat; use --policy forward (or scripted) with --headless"
        )
    return TeleopPolicy(model, meshcat)


def _forward(config, model, meshcat):
    from nerfcbf_drake.sim.policies import forward_policy

    return forward_policy(model, config.forward_magnitude)


def _scripted(config, model, meshcat):
    from nerfcbf_drake.sim.policies import ScriptedPolicy

    return ScriptedPolicy(model, config.script)


def _velocity_script(config, model, meshcat):
    from nerfcbf_drake.sim.policies import VelocityScriptPolicy

    return VelocityScriptPolicy(model, config.script)


def _key_script(config, model, meshcat):
    from nerfcbf_drake.sim.policies import KeyScriptPolicy

    return KeyScriptPolicy(model, config.script)


def _stop(config, model, meshcat):
    import numpy as np

    from nerfcbf_drake.sim.policies import ConstantPolicy

    return ConstantPolicy(model, np.zeros(model.command_size), name="stop_policy")


POLICIES.add("teleop", "Meshcat keys and buttons", _teleop)
POLICIES.add("forward", "straight ahead at forward_magnitude (the paper's worst case)", _forward)
POLICIES.add("scripted", "the config's piecewise-constant 'script'", _scripted)
POLICIES.add("stop", "always zero", _stop)
POLICIES.add(
    "velocity-script",
    "the config's 'script' of desired body velocities [forward, "
    "left, yaw_rate], tracked like the teleop keys",
    _velocity_script,
)
POLICIES.add(
    "key-script",
    "the teleop keys pressed and released by the config's 'script' (synthetic teleop)",
    _key_script,
)

# ------------------------------------------------------------------------------------------
# Foresight models. Every factory takes (scene, camera_config, nerf_map=None,
# render_engine=None) and returns a `predictors.ObservationPredictor`; render_engine is the
# scene's loaded meshes (`drake_render.make_scene_render_engine`) for a predictor that renders.

PREDICTORS = Registry("predictor")


def _nerf(scene, camera_config, nerf_map=None, render_engine=None):
    from nerfcbf_drake.nerf import NerfPredictor
    from nerfcbf_drake.thread_budget import current

    if nerf_map is None:
        raise ValueError("predictor 'nerf' needs a NeRF map")
    return NerfPredictor(nerf_map, camera_config, num_threads=current().foresight_threads)


def _ground_truth(scene, camera_config, nerf_map=None, render_engine=None):
    from nerfcbf_drake.safety.predictors import GroundTruthPredictor

    return GroundTruthPredictor(scene, camera_config, render_engine)


PREDICTORS.add("nerf", "the NeRF map with live tracking (the robot's own map and pose)", _nerf)
PREDICTORS.add(
    "ground-truth", "renders the true room at the true state (the reference)", _ground_truth
)

# ------------------------------------------------------------------------------------------
# Camera rigs (`rig.make_rig`): the depth cameras on the body the filter sees through.

RIGS = Registry("rig")


def _rig(name):
    def factory():
        from nerfcbf_drake.sensing.rig import make_rig

        return make_rig(name)

    return factory


RIGS.add(
    "front", "the paper's one forward camera (120x68, ~90x59 deg; z-depth barrier)", _rig("front")
)
RIGS.add(
    "ring4",
    "four of the paper's cameras at 0/90/180/270 deg yaw (range barrier; "
    "vertical view at the seams 21.8 deg)",
    _rig("ring4"),
)
RIGS.add(
    "ring4-tall",
    "four 120x100 cameras (fx 60, ~90x80 deg) at 90 deg steps (range "
    "barrier; the body at d_c fits in every direction)",
    _rig("ring4-tall"),
)
RIGS.add(
    "cube6",
    "six 122x122 cameras (fx 60, ~91x91 deg) on a cube's faces (range barrier; every "
    "direction of the sphere seen: for a robot that climbs)",
    _rig("cube6"),
)

# ------------------------------------------------------------------------------------------
# Robots (`robots.robot.ROBOT_SPECS`): a plant, its low-level controller and the top-level
# model the filter reasons with. Every factory takes (model name or None, limits or None).

ROBOTS = Registry("robot")


def _robot_factory(name):
    def factory(model=None, limits=None):
        from nerfcbf_drake.robots.robot import make_robot

        return make_robot(name, model, limits)

    return factory


def _add_robots() -> None:
    from nerfcbf_drake.robots.robot import ROBOT_SPECS

    for spec in ROBOT_SPECS.values():
        ROBOTS.add(spec.name, spec.description, _robot_factory(spec.name))


_add_robots()

# ------------------------------------------------------------------------------------------
# Online mapping of the NeRF (`slam.system.NerfSlam`'s `mapping`): modes, no factories.

# The names are `slam.modes.MAPPING_MODES` (tests/test_registry.py checks the two agree).
MAPPING_MODES = Registry("mapping mode")
MAPPING_MODES.add("thread", "map refinement on a worker thread (the loop never waits for it)")
MAPPING_MODES.add("inline", "map refinement inside the step (deterministic, slower)")
MAPPING_MODES.add("off", "no online mapping: tracking on the map as loaded")
