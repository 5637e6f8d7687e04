"""Top-level models for tracked robots: 3-D single and double integrator, rate-limited
velocity, rate-limited Dubins: numbers, saturation, braking, the semigroup property the
reference generator relies on, bad input."""

import numpy as np
import pytest

from nerfcbf_drake.robots.dynamics import PlantLimits, make_model
from nerfcbf_drake.robots.toplevel import TOP_MODELS

DT = 0.1


def model(name, **limits):
    return TOP_MODELS[name](PlantLimits(**limits))


def test_single3d_moves_forward_left_and_up_in_the_body_frame():
    m = model("single3d")
    x0 = np.array([1.0, 2.0, 0.5, np.pi / 2])
    np.testing.assert_allclose(m.step(x0, [1.0, 0, 0, 0], DT)[0], [1.0, 2.1, 0.5, np.pi / 2])
    np.testing.assert_allclose(m.step(x0, [0, 1.0, 0, 0], DT)[0], [0.9, 2.0, 0.5, np.pi / 2])
    np.testing.assert_allclose(m.step(x0, [0, 0, 1.0, 0], DT)[0], [1.0, 2.0, 0.6, np.pi / 2])
    assert m.state_size == 4 and m.command_size == 4 and m.can_climb
    assert not m.has_velocity_state and not m.command_is_acceleration


def test_single3d_arc_matches_the_planar_single_integrator_and_climbs():
    m3, m2 = model("single3d"), make_model("single")
    x = np.zeros(4)
    x2 = np.zeros(4)
    for _ in range(10):
        x = m3.step(x, [0.6, 0.2, 0.3, 1.5], DT)[0]
        x2 = m2.step(x2, [0.6, 0.2, 1.5], DT)[0]
    np.testing.assert_allclose(x[[0, 1, 3]], x2[[0, 1, 3]], atol=1e-12)
    np.testing.assert_allclose(x[2], 0.3, atol=1e-12)


def test_single3d_speed_is_a_3d_norm_and_yaw_rate_saturates():
    m = model("single3d", max_speed=0.5, max_yaw_rate=0.1)
    u = m.clip_command([[3.0, 0.0, 4.0, -7.0]])[0]
    np.testing.assert_allclose(u, [0.3, 0.0, 0.4, -0.1])
    np.testing.assert_allclose(
        m.applied_velocity_world([0, 0, 0, np.pi / 2], [3.0, 0.0, 4.0, 0.0]),
        [[0, 0.3, 0.4]],
        atol=1e-12,
    )
    np.testing.assert_allclose(m.velocity_world(np.zeros((2, 4))), np.zeros((2, 3)))


def test_double3d_constant_acceleration_and_3d_speed_limit():
    m = model("double3d", max_speed=10.0)
    x = np.zeros(7)
    for _ in range(10):
        x = m.step(x, [1.0, 0.0, 0.5, 0.0], DT)[0]
    np.testing.assert_allclose(x[:3], [0.5, 0.0, 0.25], atol=1e-12)  # 1/2 a t^2 at 1 s.
    np.testing.assert_allclose(x[4:7], [1.0, 0.0, 0.5], atol=1e-12)
    slow = model("double3d", max_speed=1.0, max_acceleration=100.0)
    v = slow.step(np.zeros(7), [0.0, 0.0, 50.0, 0.0], DT)[0][4:7]
    np.testing.assert_allclose(v, [0.0, 0.0, 1.0])
    assert m.command_is_acceleration and m.has_velocity_state and m.can_climb


def test_double3d_brake_stops_in_one_step_or_at_the_limit_and_is_finite():
    m = model("double3d", max_acceleration=100.0)
    x = np.array([0.0, 0.0, 1.0, 0.7, 0.8, -0.3, 0.4])
    u = m.brake_command(x, DT)
    np.testing.assert_allclose(m.step(x, u, DT)[0][4:7], 0.0, atol=1e-12)
    weak = model("double3d", max_acceleration=1.0)
    np.testing.assert_allclose(np.linalg.norm(weak.brake_command(x, DT)[:3]), 1.0)
    x[5] = np.nan
    np.testing.assert_allclose(m.brake_command(x, DT), np.zeros(4))


def test_ratelimited3d_slews_the_velocity_at_the_acceleration_limit():
    m = model("ratelimited3d", max_speed=1.0, max_acceleration=3.0)
    x = m.step(np.zeros(7), [1.0, 0.0, 0.0, 0.0], DT)[0]
    np.testing.assert_allclose(x[4:7], [0.3, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(x[0], 0.5 * 3.0 * DT**2, atol=1e-12)
    # From 0.9 m/s forward to 1 m/s up: reached after |dv| / a = 0.448 s (5 steps).
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.9, 0.0, 0.0])
    speeds = []
    for _ in range(5):
        x = m.step(x, [0.0, 0.0, 1.0, 0.0], DT)[0]
        speeds.append(np.linalg.norm(x[4:7]))
    np.testing.assert_allclose(x[4:7], [0.0, 0.0, 1.0], atol=1e-12)
    # The straight line between two velocities in the speed ball stays inside it.
    assert max(speeds) <= 1.0 + 1e-12
    np.testing.assert_allclose(m.brake_command(x, DT), np.zeros(4))
    x = m.step(x, m.brake_command(x, DT), DT)[0]
    np.testing.assert_allclose(x[4:7], [0.0, 0.0, 0.7], atol=1e-12)
    assert not m.command_is_acceleration and m.has_velocity_state


def test_ratelimited_dubins_slews_its_speed_and_cannot_strafe():
    m = model("ratelimited-dubins", max_speed=1.0, max_acceleration=1.0, max_yaw_rate=2.0)
    x = m.step(np.zeros(5), [1.0, 0.0], DT)[0]
    np.testing.assert_allclose(x, [0.005, 0.0, 0.0, 0.0, 0.1], atol=1e-12)
    x = np.array([0.0, 0.0, 0.3, np.pi / 2, 0.5])
    x1 = m.step(x, [-3.0, 9.0], DT)[0]
    np.testing.assert_allclose(x1[4], 0.4)
    np.testing.assert_allclose(x1[3], np.pi / 2 + 0.2)
    np.testing.assert_allclose(m.velocity_world(x), [[0.0, 0.5]], atol=1e-12)
    assert not m.can_strafe and m.has_velocity_state and not m.can_climb


@pytest.mark.parametrize("name", sorted(TOP_MODELS))
def test_two_half_steps_make_one_step_without_turning(name):
    """The reference generator evaluates a model part-way through a period: with no yaw rate
    (the command then holds the same world direction) stepping dt/2 twice is stepping dt (for
    the double integrator, below its speed limit: the clipped trapezoid is not exact)."""
    m = TOP_MODELS[name](PlantLimits(max_speed=10.0, max_acceleration=2.0))
    rng = np.random.default_rng(1)
    x = np.zeros((20, m.state_size))
    x[:, :4] = rng.normal(size=(20, 4))
    if m.has_velocity_state:
        x[:, 4:] = 0.3 * rng.normal(size=(20, m.state_size - 4))
    u = rng.normal(size=(20, m.command_size))
    u[:, -1] = 0.0
    half = m.step(m.step(x, u, DT / 2), u, DT / 2)
    np.testing.assert_allclose(half, m.step(x, u, DT), atol=1e-12)


@pytest.mark.parametrize("name", sorted(TOP_MODELS))
def test_bad_input_is_refused(name):
    m = TOP_MODELS[name]()
    with pytest.raises(ValueError, match="command must have"):
        m.step(np.zeros(m.state_size), np.zeros(m.command_size + 1), DT)
    with pytest.raises(ValueError, match="state must have"):
        m.step(np.zeros(m.state_size + 1), np.zeros(m.command_size), DT)
    with pytest.raises(ValueError, match="NaN"):
        m.step(np.full(m.state_size, np.nan), np.zeros(m.command_size), DT)
