"""The depth-sensor model in the teleop loop: wiring, flags, and closed-loop runs judged by the
true render and the true clearance."""

import math

import numpy as np

from diagrams.room1_teleop import config_from_args, main, parse_args
from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.options import dump_yaml, load_yaml
from nerfcbf_drake.sim.diagram import build_teleop_diagram
from nerfcbf_drake.sim.episode import run_episode


def run(*args):
    # The paper's camera: these runs measure one sensor's model (a rig draws an independent
    # frame-drop stream per camera, and brakes when any camera's frame is stale).
    config = config_from_args(
        parse_args(
            [
                "--headless",
                "--predictor",
                "ground-truth",
                "--policy",
                "forward",
                "--rig",
                "front",
                *args,
            ]
        )
    )
    metrics, systems = run_episode(config)
    return metrics, systems


def system_names(diagram):
    return {s.get_name() for s in diagram.GetSystems()}


def test_default_inserts_no_sensor_model():
    diagram, systems = build_teleop_diagram(
        TeleopConfig(predictor="ground-truth", policy="forward", headless=True)
    )
    assert systems.depth_sensor is None and systems.depth_validity is None
    assert not {"depth_sensor_model", "depth_validity"} & system_names(diagram)


def test_flags_and_yaml_keys(tmp_path):
    config = config_from_args(
        parse_args(["--depth-noise", "kinect-v1", "--frame-drop", "0.1", "--latency-ms", "50"])
    )
    assert (
        config.depth_noise.preset,
        config.depth_noise.frame_drop,
        config.depth_noise.latency_ms,
    ) == ("kinect-v1", 0.1, 50.0)
    path = tmp_path / "run.yaml"
    path.write_text("depth_noise: {preset: d435, max_frame_age_s: 0.5, dropout: 0.02}\n")
    config = config_from_args(parse_args(["--config", str(path), "--latency-ms", "300"]))
    assert config.depth_noise.resolved().dropout == 0.02
    assert config.depth_noise.latency_ms == 300.0
    # A campaign writes each episode's config back as YAML: it must reload the same.
    again = load_yaml(TeleopConfig, text=dump_yaml(config))
    assert again.depth_noise == config.depth_noise and again == config


def test_bad_values_exit_with_a_named_error(capsys):
    assert main(["--headless", "--frame-drop", "1.5", "--duration", "1"]) == 2
    assert "depth_noise.frame_drop" in capsys.readouterr().err
    assert main(["--headless", "--latency-ms", "400", "--duration", "1"]) == 2
    assert "max_frame_age_s" in capsys.readouterr().err


def test_d435_forward_run_does_not_collide():
    """Full speed at the wall with a simulated D435 between the camera and the filter. The
    filter sees 0 (too near) once the wall is nearer than MinZ (0.168 m); the evaluator keeps
    reading the true render."""
    metrics, systems = run("--depth-noise", "d435", "--duration", "5")
    table = systems.logger.table()
    assert metrics["depth_noise"] == "d435" and metrics["steps"] == 50
    assert not metrics["collided"]
    assert metrics["min_true_clearance_m"] > 0.0
    too_near = table["min_depth"] == 0.0
    assert np.any(too_near)  # the wall went below MinZ ...
    assert np.all(table["true_min_depth"][too_near] > 0.1)  # ... while truly still > d_c.
    assert systems.depth_sensor is not None and systems.depth_validity is not None


def test_stale_frames_brake_exactly_when_too_old():
    """Latency one period, half the frames dropped: the filter brakes (fault flagged) at the
    ticks whose newest delivered frame is older than max_frame_age_s (0.25 s), and only then."""
    metrics, systems = run(
        "--latency-ms", "100", "--frame-drop", "0.5", "--duration", "3", "--seed", "3"
    )
    table = systems.logger.table()
    model = systems.depth_sensor
    dropped = [model.frame(np.ones(model.camera.shape, np.float32), k)[1] for k in range(30)]
    expected = []
    for k in range(30):
        delivered = [j for j in range(k) if not dropped[j]]  # latency 1: frames <= k - 1
        age = (k * 0.1 + 0.001 - delivered[-1] * 0.1) if delivered else math.inf
        expected.append(age > 0.25)
    assert 3 <= sum(expected) <= 27  # both kinds of ticks occur
    np.testing.assert_array_equal(table["fault"] == 1.0, expected)
    stale = np.asarray(expected)
    np.testing.assert_allclose(table["command_v_forward"][stale], 0.0)
    assert not metrics["collided"]
