"""The filter's reading of a real sensor: holes, too-near pixels and stale frames."""

import math

import numpy as np
import pytest
from conftest import ConstantDepthPredictor, WallPredictor
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.robots.dynamics import SingleIntegratorModel
from nerfcbf_drake.safety.barrier import min_depth
from nerfcbf_drake.safety.cbf import CbfConfig, VisualCbf
from nerfcbf_drake.sensing.camera import cbf_camera_config
from nerfcbf_drake.sensing.depth_noise import DepthNoise, DepthNoiseConfig
from nerfcbf_drake.sensing.depth_validity import (
    STATUS_NAMES,
    DepthPixelRules,
    DepthValidity,
    near_depth,
)

CAMERA = cbf_camera_config()
D435 = DepthNoise(DepthNoiseConfig(preset="d435"), CAMERA)
MIN_RANGE = D435.min_range  # 0.168 m
NEAR = near_depth(MIN_RANGE, d_c=0.1, alpha=0.5, margin=0.05)


def rules():
    return DepthPixelRules(CAMERA.shape, MIN_RANGE, NEAR)


def feed(pixel_rules, frame):
    image, no_data, too_near = pixel_rules.interpret(frame)
    pixel_rules.remember(frame)
    return image, no_data, too_near


def test_near_depth_covers_one_certified_step():
    # From depth d the CBF certifies at least d_c + alpha (d - d_c): below MinZ only from
    # d < 0.1 + (0.168 - 0.1) / 0.5 = 0.236 m.
    np.testing.assert_allclose(NEAR, 0.1 + (MIN_RANGE - 0.1) / 0.5 + 0.05)
    assert near_depth(0.05, 0.1, 0.5, 0.05) == pytest.approx(0.10)  # MinZ inside d_c


def test_isolated_hole_is_not_an_obstacle():
    r = rules()
    frame = np.full(CAMERA.shape, 1.5, np.float32)
    feed(r, frame)
    holed = frame.copy()
    holed[30, 40] = 0.0
    holed[10:12, 5:7] = 0.0
    image, no_data, too_near = feed(r, holed)
    assert np.isnan(image[30, 40]) and np.all(np.isnan(image[10:12, 5:7]))
    np.testing.assert_allclose(no_data, 5 / frame.size)
    assert too_near == 0.0
    np.testing.assert_allclose(min_depth(image, CAMERA.depth_max)[0], 1.5)
    # A hole in a never-seen pixel is no data too.
    fresh = rules()
    assert np.isnan(fresh.interpret(holed)[0][30, 40])


def test_obstacle_approached_below_min_range_still_counts_as_near():
    """A wall approached at the CBF's pace: 0.5, 0.3, 0.2 m (valid), then 0.15 and 0.12 m,
    nearer than the D435's MinZ: the sensor reads 0 everywhere and the filter still sees it as
    an obstacle at 0 (too near), never as free space or an unusable image."""
    r = rules()
    rng = np.random.default_rng(0)
    seen = []
    for z in (0.5, 0.3, 0.2, 0.15, 0.12):
        sensed = D435.corrupt(np.full(CAMERA.shape, z, np.float32), rng)
        image, no_data, too_near = feed(r, sensed)
        seen.append(min_depth(image, CAMERA.depth_max)[0])
    assert np.all(sensed == 0.0)
    assert seen[2] == pytest.approx(0.2, abs=0.01)  # dropouts in a seen surface: its depth
    assert seen[3:] == [0.0, 0.0]
    assert too_near == 1.0 and no_data == 0.0
    cbf = VisualCbf(SingleIntegratorModel(), WallPredictor(wall_x=0.12), CbfConfig())
    result = cbf.solve(image, np.array([1.0, 0.0, 0.0]), np.zeros(4))
    assert result.h == pytest.approx(0.1)
    assert result.command[0] <= 1e-9  # no forward motion towards the wall 12 cm away


def test_part_of_the_view_gone_too_near_blocks_the_way_a_stale_map_calls_free():
    """A box fills the middle third of the view and comes nearer than MinZ; the rest of the view
    is a wall 2 m away, and the foresight (a stale map) says 2 m everywhere. Read as no data
    (NaN, left out of the minimum) the box would vanish from h: the image says 2 m of room."""
    r = rules()
    before = np.full(CAMERA.shape, 2.0, np.float32)
    before[:, 40:80] = 0.25
    feed(r, before)
    now = before.copy()
    now[:, 40:80] = 0.0
    image, _, too_near = feed(r, now)
    np.testing.assert_allclose(too_near, 1 / 3)
    cbf = VisualCbf(SingleIntegratorModel(), ConstantDepthPredictor(2.0), CbfConfig())
    u0 = np.array([1.0, 0.0, 0.0])
    naive = np.where(now == 0.0, np.nan, now)
    assert cbf.solve(naive, u0, np.zeros(4)).h == pytest.approx(0.1 - 2.0)
    result = cbf.solve(image, u0, np.zeros(4))
    assert result.h == pytest.approx(0.1) and result.min_depth == 0.0
    assert result.intervened  # the nominal (straight at the box) is refused


def test_far_region_that_goes_dark_is_no_data():
    r = rules()
    feed(r, np.full(CAMERA.shape, 3.0, np.float32))
    frame = np.full(CAMERA.shape, 3.0, np.float32)
    frame[:, :30] = 0.0  # no return (e.g. a black surface), last seen 3 m away
    image, no_data, too_near = feed(r, frame)
    assert np.all(np.isnan(image[:, :30])) and too_near == 0.0
    np.testing.assert_allclose(no_data, 0.25)


def test_surface_entering_the_view_too_near_is_caught_by_its_neighbours():
    r = rules()
    feed(r, np.full(CAMERA.shape, 3.0, np.float32))  # memory: far everywhere
    frame = np.full(CAMERA.shape, 3.0, np.float32)
    frame[:, :20] = 0.0  # an edge swept in, too near to measure ...
    frame[:, 20] = 0.2  # ... beside a valid pixel of it at 0.2 m
    image, _, _ = feed(r, frame)
    np.testing.assert_allclose(image[:, 19], 0.2, rtol=1e-6)  # as near as its neighbour
    assert np.all(np.isnan(image[:, :19]))  # one pixel deep only (documented limit)


def test_perfect_sensor_keeps_zero_as_contact():
    r = DepthPixelRules(CAMERA.shape, 0.0, 0.1, zero_is_no_data=False)
    frame = np.full(CAMERA.shape, 2.0, np.float32)
    frame[3, 3] = 0.0
    image, _, _ = r.interpret(frame)
    np.testing.assert_array_equal(image, frame)


def evaluate(system, t, frame, frame_time):
    context = system.CreateDefaultContext()
    context.SetTime(t)
    image = ImageDepth32F(CAMERA.width, CAMERA.height)
    image.mutable_data[:, :, 0] = frame
    system.GetInputPort("depth_image").FixValue(context, image)
    system.GetInputPort("frame_time").FixValue(context, [frame_time])
    out = np.asarray(system.GetOutputPort("depth_image").Eval(context).data)[:, :, 0]
    return out, dict(zip(STATUS_NAMES, system.GetOutputPort("status").Eval(context)))


def test_stale_frame_brakes_and_is_flagged():
    system = DepthValidity(CAMERA, MIN_RANGE, NEAR, max_frame_age_s=0.25)
    frame = np.full(CAMERA.shape, 2.0, np.float32)
    fresh, status = evaluate(system, 1.001, frame, 0.8)  # 201 ms old
    np.testing.assert_allclose(fresh, 2.0)
    assert status["stale"] == 0.0 and status["frame_age_s"] == pytest.approx(0.201)
    stale, status = evaluate(system, 1.101, frame, 0.8)  # 301 ms old
    assert np.all(np.isnan(stale)) and status["stale"] == 1.0
    _, status = evaluate(system, 0.001, frame, -math.inf)  # no frame yet
    assert status["stale"] == 1.0
    # The filter reads the stale image as unusable: it brakes and flags the step.
    model = SingleIntegratorModel()
    cbf = VisualCbf(model, WallPredictor(wall_x=5.0), CbfConfig())
    result = cbf.solve(stale, np.array([1.0, 0.0, 0.0]), np.zeros(4))
    assert result.infeasible and result.fault == "current image is unusable"
    np.testing.assert_allclose(result.command, model.brake_command(np.zeros(4), 0.1))
