"""Batched dynamics models: numbers, saturation, braking, bad input."""

import numpy as np
import pytest

from nerfcbf_drake.robots.dynamics import PlantLimits, make_model

DT = 0.1


def test_single_integrator_straight_and_strafe():
    m = make_model("single")
    x0 = np.array([1.0, 2.0, 0.5, np.pi / 2])
    x1 = m.step(x0, [1.0, 0.0, 0.0], DT)[0]
    np.testing.assert_allclose(x1, [1.0, 2.1, 0.5, np.pi / 2], atol=1e-12)
    x1 = m.step(x0, [0.0, 1.0, 0.0], DT)[0]  # Left of +y is -x.
    np.testing.assert_allclose(x1, [0.9, 2.0, 0.5, np.pi / 2], atol=1e-12)


def test_single_integrator_arc_is_exact():
    m = make_model("single")
    # Constant forward speed and yaw rate trace a circle of radius v / w.
    v, w = 1.0, 1.5
    x = np.zeros(4)
    for _ in range(10):
        x = m.step(x, [v, 0.0, w], DT)[0]
    yaw = w * 10 * DT
    np.testing.assert_allclose(x[:2], [np.sin(yaw) * v / w, (1 - np.cos(yaw)) * v / w], atol=1e-12)
    np.testing.assert_allclose(x[3], yaw)


def test_speed_and_yaw_rate_saturate():
    m = make_model("single", PlantLimits(max_speed=0.5, max_yaw_rate=0.1))
    x1 = m.step(np.zeros(4), [3.0, 4.0, 7.0], DT)[0]
    np.testing.assert_allclose(np.hypot(x1[0], x1[1]), 0.05, rtol=1e-3)
    np.testing.assert_allclose(x1[3], 0.01)


def test_double_integrator_constant_acceleration():
    m = make_model("double")
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(10):
        x = m.step(x, [1.0, 0.0, 0.0], DT)[0]
    np.testing.assert_allclose(x[0], 0.5, atol=1e-12)  # 1/2 a t^2 at t = 1 s.
    np.testing.assert_allclose(x[4:6], [1.0, 0.0], atol=1e-12)
    assert m.state_size == 6 and m.command_size == 3


def test_double_integrator_velocity_is_world_frame_and_brake_stops():
    m = make_model("double", PlantLimits(max_acceleration=100.0))
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.8, -0.3])
    x_turned = m.step(x, [0.0, 0.0, 1.0], DT)[0]
    np.testing.assert_allclose(x_turned[4:6], [0.8, -0.3])  # Turning keeps momentum.
    x[3] = 0.7
    u = m.brake_command(x, DT)
    np.testing.assert_allclose(m.step(x, u, DT)[0][4:6], [0.0, 0.0], atol=1e-12)


def test_double_integrator_brake_respects_acceleration_limit():
    m = make_model("double", PlantLimits(max_acceleration=1.0))
    u = m.brake_command(np.array([0, 0, 0, 0, 2.0, 0.0]), DT)
    np.testing.assert_allclose(u, [-1.0, 0.0, 0.0])


def test_dubins_car():
    m = make_model("dubins")
    x1 = m.step(np.array([0.0, 0.0, 1.0, np.pi]), [0.5, 0.0], DT)[0]
    np.testing.assert_allclose(x1, [-0.05, 0.0, 1.0, np.pi], atol=1e-12)
    assert m.command_size == 2


def test_batched_step_broadcasts_one_state():
    m = make_model("single")
    commands = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    out = m.step(np.zeros(4), commands, DT)
    assert out.shape == (3, 4)
    np.testing.assert_allclose(out[:, :2], [[0.1, 0], [0, 0.1], [0, 0]], atol=1e-12)


def test_bad_input_is_named():
    m = make_model("single")
    with pytest.raises(ValueError, match="command must have 3"):
        m.step(np.zeros(4), [1.0, 0.0], DT)
    with pytest.raises(ValueError, match="NaN"):
        m.step(np.zeros(4), [np.nan, 0.0, 0.0], DT)
    with pytest.raises(ValueError, match="unknown dynamics"):
        make_model("quadrotor")
    with pytest.raises(ValueError, match="max_speed"):
        PlantLimits(max_speed=-1).validate()


def test_applied_velocity_is_world_frame():
    yaw = np.pi / 2
    single, dubins, double = make_model("single"), make_model("dubins"), make_model("double")
    np.testing.assert_allclose(
        single.applied_velocity_world([0, 0, 0, yaw], [1.0, 0.5, 0.3]), [[-0.5, 1.0]], atol=1e-12
    )
    np.testing.assert_allclose(
        dubins.applied_velocity_world([0, 0, 0, yaw], [1.0, 0.3]), [[0.0, 1.0]], atol=1e-12
    )
    np.testing.assert_allclose(
        double.applied_velocity_world([0, 0, 0, yaw, 0.2, -0.1], [1.0, 0, 0]), [[0.2, -0.1]]
    )


def test_capabilities_are_properties_of_the_model():
    # What the filter, the policies and the baselines read instead of the model's name.
    caps = {
        name: (make_model(name).has_velocity_state, make_model(name).can_strafe)
        for name in ("single", "double", "dubins")
    }
    assert caps == {"single": (False, True), "double": (True, True), "dubins": (False, False)}
    for name in caps:
        m = make_model(name)
        assert m.has_velocity_state == ("vx" in m.state_names)
        assert m.can_strafe == any(c.endswith("_left") for c in m.command_names)
