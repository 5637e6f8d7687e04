"""registry: one list of names per choice, read by the config, the factories and argparse."""

import numpy as np
import pytest
from conftest import WallPredictor

from diagrams.room1_teleop import parse_args
from nerfcbf_drake.config import SCRIPT_POLICIES, TeleopConfig
from nerfcbf_drake.registry import CONTROLLERS, MAPPING_MODES, POLICIES, PREDICTORS, Registry
from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.safety.filter import VisualCbfFilter
from nerfcbf_drake.sim.diagram import make_controller, make_policy
from nerfcbf_drake.sim.policies import ConstantPolicy, ScriptedPolicy, ScriptSegment
from nerfcbf_drake.slam.system import NerfSlam


def test_registry_basics():
    r = Registry("flavour")
    r.add("plain", "no topping", lambda k: ("plain", k))
    r.add("bare", "no factory")
    assert r.names == ("plain", "bare") and list(r) == ["plain", "bare"] and len(r) == 2
    assert "plain" in r and "sprinkles" not in r
    assert r.create("plain", 3) == ("plain", 3)
    assert r.help_text() == "plain: no topping; bare: no factory"
    with pytest.raises(
        ValueError,
        match=r"unknown flavour 'sprinkles'; choose one of "
        r"\['plain', 'bare'\]",
    ):
        r.check("sprinkles")
    with pytest.raises(ValueError, match="has no factory"):
        r.create("bare")
    with pytest.raises(ValueError, match="registered twice"):
        r.add("plain", "again")


@pytest.mark.parametrize(
    "registry, field",
    [
        (POLICIES, "policy"),
        (PREDICTORS, "predictor"),
        (CONTROLLERS, "controller"),
        (MAPPING_MODES, "mapping"),
    ],
)
def test_config_and_argparse_read_the_registry(registry, field, monkeypatch):
    for name in registry:  # Every registered name validates ...
        config = TeleopConfig(**{field: name})
        if name in SCRIPT_POLICIES:
            config.script = [ScriptSegment(0.0, [1.0, 0.0, 0.0])]
        config.validate()
    with pytest.raises(ValueError, match=f"unknown {registry.kind} 'nope'"):
        TeleopConfig(**{field: "nope"}).validate()  # ... and nothing else does.
    # A name added to the registry is accepted by the config and the command line at once.
    monkeypatch.setattr(registry, "_choices", dict(registry._choices))
    registry.add("added-in-test", "test entry")
    TeleopConfig(**{field: "added-in-test"}).validate()
    assert getattr(parse_args([f"--{field}", "added-in-test"]), field) == "added-in-test"
    with pytest.raises(SystemExit) as exit_info:
        parse_args([f"--{field}", "nope"])
    assert exit_info.value.code == 2


def test_policy_factories():
    model = make_model("single")
    config = TeleopConfig(policy="stop")
    stop = make_policy(config, model, None)
    assert isinstance(stop, ConstantPolicy)
    config.policy, config.forward_magnitude = "forward", 0.7
    forward = make_policy(config, model, None)
    context = forward.CreateDefaultContext()
    forward.get_input_port(0).FixValue(context, np.zeros(model.state_size))
    np.testing.assert_allclose(forward.GetOutputPort("command").Eval(context), [0.7, 0.0, 0.0])
    config.policy, config.script = "scripted", [ScriptSegment(0.0, [0.1, 0.2, 0.3])]
    assert isinstance(make_policy(config, model, None), ScriptedPolicy)
    config.policy = "teleop"
    with pytest.raises(ValueError, match="needs Meshcat"):
        make_policy(config, model, None)


def test_controller_factory_and_mapping_mode():
    model = make_model("single")
    config = TeleopConfig(controller="visual-cbf", seed=7, rig="front")
    controller = make_controller(config, model, WallPredictor(2.0), scene=None)
    assert type(controller) is VisualCbfFilter  # The paper's camera: the paper's filter.
    assert controller.cbf.config.seed == 7 and config.cbf.seed != 7  # The run's seed, a copy.
    from nerfcbf_drake.safety.filter import RigCbfFilter
    from nerfcbf_drake.sensing.rig import make_rig

    rig_config = TeleopConfig(controller="visual-cbf", seed=7)  # The default: the full rig.
    rig_camera = make_rig(rig_config.rig_name()).camera
    controller = make_controller(rig_config, model, WallPredictor(2.0, rig_camera), scene=None)
    assert isinstance(controller, RigCbfFilter) and len(controller.rig) == 4
    with pytest.raises(ValueError, match="unknown mapping mode 'sometimes'"):
        NerfSlam(model, core=None, initial_state=np.zeros(4), mapping="sometimes")


def test_the_mapping_modes_are_the_slam_systems_own():
    from nerfcbf_drake.registry import MAPPING_MODES
    from nerfcbf_drake.slam.modes import MAPPING_MODES as SLAM_MODES

    assert tuple(MAPPING_MODES.names) == SLAM_MODES
