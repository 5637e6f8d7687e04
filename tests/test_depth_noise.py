"""The depth-sensor model in isolation: noise law, ranges, holes, dropouts, drops and latency."""

import math

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.options import load_yaml
from nerfcbf_drake.sensing.camera import cbf_camera_config
from nerfcbf_drake.sensing.depth_noise import (
    AddDepthSensorModel,
    DepthNoise,
    DepthNoiseConfig,
    DepthSensorModel,
)
from nerfcbf_drake.timing import CONTROL_PERIOD_S, PLANT_OFFSET_S

CAMERA = cbf_camera_config()


def wall(z):
    return np.full(CAMERA.shape, z, np.float32)


def frames(noise, image, n, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([noise.corrupt(image, rng) for _ in range(n)])


class TickImage(LeafSystem):
    """An image whose every pixel reads 1 + 0.1 k, k = the tick of the plant's current pose (the
    plant steps at PLANT_OFFSET_S), like a robot backing away 10 cm per tick."""

    def __init__(self):
        super().__init__()
        self.DeclareAbstractOutputPort(
            "depth",
            lambda: AbstractValue.Make(ImageDepth32F(CAMERA.width, CAMERA.height)),
            self._calc,
        )

    @staticmethod
    def tick(t):
        return 0 if t < PLANT_OFFSET_S else int(math.floor((t - PLANT_OFFSET_S) / 0.1 + 1e-9)) + 1

    def _calc(self, context, output):
        output.get_mutable_value().mutable_data[:, :, 0] = 1.0 + 0.1 * self.tick(context.get_time())


def run_model(config, ticks, seed=0):
    """Delivered (frame value, frame_time) at each tick's filter read (t_k + 1 ms)."""
    builder = DiagramBuilder()
    source = builder.AddSystem(TickImage())
    model = AddDepthSensorModel(builder, source.get_output_port(), config, CAMERA, seed=seed)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.Initialize()
    out = []
    for k in range(ticks):
        simulator.AdvanceTo(k * CONTROL_PERIOD_S + 0.001)
        context = model.GetMyContextFromRoot(simulator.get_context())
        image = np.asarray(model.GetOutputPort("depth_image").Eval(context).data)[:, :, 0]
        out.append((image.copy(), model.GetOutputPort("frame_time").Eval(context)[0]))
    return model, out


def test_ports_and_sizes():
    model = DepthSensorModel(DepthNoiseConfig(preset="d435"), CAMERA)
    assert model.get_input_port(0).get_name() == "depth_image"
    assert [model.get_output_port(i).get_name() for i in range(2)] == ["depth_image", "frame_time"]
    context = model.CreateDefaultContext()
    image = ImageDepth32F(CAMERA.width, CAMERA.height)
    image.mutable_data[:, :, 0] = 2.0
    model.get_input_port(0).FixValue(context, image)
    simulator = Simulator(model, context)
    simulator.Initialize()
    out = model.GetOutputPort("depth_image").Eval(simulator.get_context())
    assert (out.height(), out.width()) == CAMERA.shape
    assert model.GetOutputPort("frame_time").Eval(simulator.get_context())[0] == 0.0
    assert 1.9 < np.median(np.asarray(out.data)) < 2.1


@pytest.mark.parametrize(
    "preset,z", [("d435", 1.0), ("d435", 3.0), ("kinect-v1", 1.0), ("kinect-v1", 3.0)]
)
def test_axial_sigma_on_a_flat_wall(preset, z):
    noise = DepthNoise(DepthNoiseConfig(preset=preset, dropout=0.0), CAMERA)
    out = frames(noise, wall(z), 5)
    measured = out[out > 0].astype(np.float64)
    assert measured.size > 0.99 * out.size
    np.testing.assert_allclose(measured.mean(), z, atol=0.2 * float(noise.sigma(z)))
    np.testing.assert_allclose(measured.std(), float(noise.sigma(z)), rtol=0.10)


def test_sigma_laws_match_the_published_numbers():
    d435 = DepthNoise(DepthNoiseConfig(preset="d435"), CAMERA)
    # f_px = 60 * 848 / 120 = 424: RMS = z^2 * 0.08 / (424 * 0.05).
    np.testing.assert_allclose(d435.f_px, 424.0)
    np.testing.assert_allclose(d435.sigma(np.array([1.0, 3.0])), [0.003774, 0.033962], rtol=1e-3)
    np.testing.assert_allclose(d435.min_range, 424.0 * 0.05 / 126)
    kinect = DepthNoise(DepthNoiseConfig(preset="kinect-v1"), CAMERA)
    np.testing.assert_allclose(kinect.sigma(np.array([0.4, 2.4])), [0.0012, 0.0012 + 0.0076])


@pytest.mark.parametrize("preset,near,far", [("d435", 0.16, 10.5), ("kinect-v1", 0.45, 4.5)])
def test_out_of_range_reads_zero(preset, near, far):
    noise = DepthNoise(DepthNoiseConfig(preset=preset), CAMERA)
    for z in (near, far, np.inf, 0.0):
        assert np.all(frames(noise, wall(z), 2) == 0.0), z
    inside = frames(noise, wall(noise.min_range + 0.05), 2)
    assert (inside > 0).mean() > 0.97
    assert not np.any(np.isnan(inside)) and not np.any(np.isinf(inside))


@pytest.mark.parametrize("p", [0.01, 0.2])
def test_dropout_fraction(p):
    noise = DepthNoise(DepthNoiseConfig(preset="d435", dropout=p), CAMERA)
    out = frames(noise, wall(2.0), 20)
    n = out.size
    # Binomial: 4 standard deviations.
    assert abs((out == 0).mean() - p) < 4 * math.sqrt(p * (1 - p) / n)


def test_edge_holes_and_flying_pixels_at_a_step_edge():
    image = wall(1.0)
    image[:, 60:] = 2.0  # the far side starts at column 60.
    noise = DepthNoise(DepthNoiseConfig(preset="d435", lateral_sigma_px=0.0), CAMERA)
    out = frames(noise, image, 20)
    holes = (out == 0).mean(axis=(0, 1))
    # Far side next to the edge: edge_hole_prob (0.5) plus dropouts; away from it: dropouts.
    assert 0.4 < holes[60] < 0.6
    assert holes[:58].mean() < 0.02 and holes[62:].mean() < 0.02
    flying = (out > 1.05) & (out < 1.9)
    assert flying[:, :, 59:61].mean() > 0.05
    assert not np.any(flying[:, :, :58]) and not np.any(flying[:, :, 62:])


def test_lateral_jitter_moves_edge_pixels_only():
    image = wall(1.0)
    image[:, 60:] = 2.0
    noise = DepthNoise(
        DepthNoiseConfig(
            preset="d435",
            lateral_sigma_px=7.0,
            edge_hole_prob=0.0,
            flying_pixel_prob=0.0,
            dropout=0.0,
        ),
        CAMERA,
    )
    assert noise.lateral_sigma == pytest.approx(7.0 * 120 / 848)
    out = frames(noise, image, 10)
    swapped = (np.abs(out - 2.0) < 0.1)[:, :, :60].mean(axis=(0, 1))
    assert swapped[59] > 0.05  # beside the edge, some pixels read the other side
    assert swapped[:50].max() == 0.0  # far from it, none


def test_reproducible_per_seed_and_tick():
    model = DepthSensorModel(DepthNoiseConfig(preset="kinect-v1"), CAMERA, seed=7)
    a, _ = model.frame(wall(2.0), 5)
    b, _ = model.frame(wall(2.0), 5)
    c, _ = model.frame(wall(2.0), 6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    other, _ = DepthSensorModel(DepthNoiseConfig(preset="kinect-v1"), CAMERA, seed=8).frame(
        wall(2.0), 5
    )
    assert not np.array_equal(a, other)


def test_latency_holds_an_older_frame():
    # 150 ms rounds up to two periods: at tick k the frame of tick k - 2.
    config = DepthNoiseConfig(latency_ms=150.0)
    model, out = run_model(config, 6)
    assert model.latency_ticks == 2
    for k, (image, frame_time) in enumerate(out):
        if k < 2:
            assert frame_time == -math.inf and np.all(image == 0.0)  # nothing delivered yet
        else:
            np.testing.assert_allclose(frame_time, (k - 2) * CONTROL_PERIOD_S)
            np.testing.assert_allclose(image, 1.0 + 0.1 * (k - 2), rtol=1e-6)


def test_no_latency_delivers_the_current_pose():
    # Any latency at all is a whole period (rounded up).
    _, late = run_model(DepthNoiseConfig(latency_ms=1.0), 2)
    assert late[0][1] == -math.inf and late[1][1] == 0.0
    _, punctual = run_model(DepthNoiseConfig(preset="none", frame_drop=1e-9), 4)
    for k, (image, frame_time) in enumerate(punctual):
        np.testing.assert_allclose(frame_time, k * CONTROL_PERIOD_S)
        np.testing.assert_allclose(image, 1.0 + 0.1 * k, rtol=1e-6)


def test_frame_drop_keeps_the_last_delivered_frame():
    config = DepthNoiseConfig(frame_drop=0.4)
    model, out = run_model(config, 30, seed=1)
    dropped = [model.frame(wall(1.0), k)[1] for k in range(30)]
    assert 4 <= sum(dropped) <= 20
    last = -math.inf
    for k, (image, frame_time) in enumerate(out):
        if not dropped[k]:
            last = k * CONTROL_PERIOD_S
        np.testing.assert_allclose(frame_time, last)
        if math.isfinite(last):
            np.testing.assert_allclose(image, 1.0 + last, rtol=1e-6)
    many = [model.frame(wall(1.0), k)[1] for k in range(2000)]
    assert abs(np.mean(many) - 0.4) < 4 * math.sqrt(0.24 / 2000)


def test_config_yaml_presets_and_validation():
    config = load_yaml(DepthNoiseConfig, text="{preset: d435, frame_drop: 0.1, dropout: 0.05}")
    resolved = config.resolved()
    assert (resolved.frame_drop, resolved.dropout, resolved.subpixel) == (0.1, 0.05, 0.08)
    assert DepthNoiseConfig().is_identity and not config.is_identity
    assert config.zero_is_no_data and not DepthNoiseConfig(latency_ms=50.0).zero_is_no_data
    assert DepthNoiseConfig(dropout=0.1).zero_is_no_data  # "none" with dropouts is real
    assert not DepthNoiseConfig(latency_ms=50.0).is_identity
    with pytest.raises(ValueError, match="depth_noise.preset"):
        DepthNoiseConfig(preset="kinect-v2").validate()
    with pytest.raises(ValueError, match="depth_noise.frame_drop"):
        DepthNoiseConfig(frame_drop=1.0).validate()
    with pytest.raises(ValueError, match="depth_noise.latency_ms"):
        DepthNoiseConfig(latency_ms=-5.0).validate()
    with pytest.raises(ValueError, match="max_frame_age_s"):
        DepthNoiseConfig(latency_ms=300.0).validate()  # 3 periods old > 0.25 s
    with pytest.raises(ValueError, match="max_range_m"):
        DepthNoiseConfig(preset="kinect-v1", max_range_m=0.3).validate()


def test_default_inserts_nothing():
    builder = DiagramBuilder()
    source = builder.AddSystem(TickImage())
    assert (
        AddDepthSensorModel(builder, source.get_output_port(), DepthNoiseConfig(), CAMERA) is None
    )
    assert builder.GetSystems() == [source]


def test_perfect_sensor_passes_the_image_bit_identically():
    image = wall(2.0)
    image[0, :5] = [0.0, np.inf, 0.5, 9.99, 0.011]
    noise = DepthNoise(DepthNoiseConfig(preset="none"), CAMERA)
    np.testing.assert_array_equal(frames(noise, image, 1)[0], image)
