"""TeleopConfig: YAML loading (options.load_yaml), validation, CLI overrides."""

import pytest

from diagrams.room1_teleop import config_from_args, parse_args
from nerfcbf_drake.config import TeleopConfig, load_config


def test_yaml_round_trip(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(
        "dynamics: double\npolicy: forward\nduration: 3.5\n"
        "cbf: {d_c: 0.5, alpha: 0.25}\nlimits: {max_speed: 1.5}\n"
        "start: [1.0, 2.0, 0.5, 3.0]\n"
    )
    config = load_config(path).validate()
    assert (config.robot, config.policy, config.duration) == ("double", "forward", 3.5)
    assert (config.cbf.d_c, config.cbf.alpha, config.cbf.beta) == (0.5, 0.25, None)
    resolved = config.resolved()  # The planar double integrator keeps the paper's beta.
    assert (resolved.cbf.d_c, resolved.cbf.beta, resolved.model) == (0.5, 1.0, "double")
    assert config.limits.max_speed == 1.5 and config.start == [1.0, 2.0, 0.5, 3.0]


def test_unknown_key_is_named(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("dynamcs: double\n")
    with pytest.raises(ValueError, match="dynamcs"):
        load_config(path)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("robot", "hover", "unknown robot 'hover'"),
        ("model", "double3d", "robot 'single' has no top-level model 'double3d'"),
        ("rig", "ring9", "unknown rig 'ring9'"),
        ("policy", "wander", "unknown policy"),
        ("predictor", "oracle", "unknown predictor"),
        ("start", [1.0, 2.0], "start must be"),
        ("duration", 0.0, r"duration must lie in \(0, inf\], got 0"),
        ("map_storage", "hashed", "map_storage must be one of dense, blocks, got 'hashed'"),
    ],
)
def test_bad_values_are_named(field, value, message):
    config = TeleopConfig()
    setattr(config, field, value)
    with pytest.raises(ValueError, match=message):
        config.validate()


def test_scripted_policy_needs_a_script():
    with pytest.raises(ValueError, match="script"):
        TeleopConfig(policy="scripted").validate()


def test_flags_override_the_config_file(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("dynamics: double\ncbf: {d_c: 0.5}\n")
    config = config_from_args(
        parse_args(
            [
                "--config",
                str(path),
                "--d-c",
                "0.9",
                "--headless",
                "--start",
                "1",
                "2",
                "3",
                "0.5",
                "--batch-size",
                "20",
            ]
        )
    )
    assert config.robot == "double" and config.cbf.d_c == 0.9 and config.headless
    assert config.start == [1.0, 2.0, 3.0, 0.5] and config.cbf.batch_size == 20


def test_d_c_range_depends_on_the_barrier():
    # Meters for the visual CBF; a density level (1/m, negative in the paper) for the density CBF.
    from nerfcbf_drake.errors import UserError
    from nerfcbf_drake.safety.cbf import CbfConfig

    TeleopConfig(controller="density-cbf", cbf=CbfConfig(d_c=-30.0)).validate()
    with pytest.raises(UserError, match=r"cbf.d_c must lie in \[0, 10\) m"):
        TeleopConfig(controller="visual-cbf", cbf=CbfConfig(d_c=-30.0)).validate()


def test_map_storages_are_the_renderers():
    """The config names the renderer's storages without importing torch: the same tuple."""
    from nerfcbf_drake.config import MAP_STORAGES
    from nerfcbf_drake.nerf.depth_renderer import STORAGES

    assert MAP_STORAGES == STORAGES
