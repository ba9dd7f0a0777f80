"""The fixed-step RK4 integrator against scipy's solve_ivp and against RK4's own algebra."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from rover_fdir_env import guidance, integrators, model

CURRENT, SPEED = model.CURRENT, model.SPEED


def moving_state(nominal, pvec, motor_steady, voltage=2.0):
    """The closed-form straight-line steady state at ``voltage`` (no slip-angle kink at rest)."""
    speed, current, _ = motor_steady(nominal, voltage)
    x = np.zeros(model.N_STATES)
    x[CURRENT : CURRENT + 4] = current
    x[SPEED : SPEED + 4] = speed
    x[model.SURGE] = guidance.encoder_ground_speed(speed, pvec)
    return x


def integrate(pvec, x0, voltages, dt, duration):
    x = np.asarray(x0, float)[None, :]
    for _ in range(int(round(duration / dt))):
        x = integrators.rk4_step(x, np.asarray(voltages, float), pvec, dt)
    return x[0]


def test_rk4_agrees_with_solve_ivp_and_is_fourth_order(nominal, pvec, rhs, motor_steady):
    """One second of a turning manoeuvre (3 V left, 1 V right from straight cruise at 2 V)."""
    x0 = moving_state(nominal, pvec, motor_steady)
    voltages = (3.0, 1.0)
    reference = solve_ivp(rhs, (0.0, 1.0), x0, args=(voltages,), rtol=1e-10, atol=1e-12)
    tighter = solve_ivp(
        rhs, (0.0, 1.0), x0, args=(voltages,), method="DOP853", rtol=1e-13, atol=1e-14
    )
    truth = reference.y[:, -1]
    reference_error = np.abs(tighter.y[:, -1] - truth).max()
    assert reference_error < 1e-9
    assert truth[model.YAW] > 0.2  # it really turns

    steps = [0.02, 0.01, 0.005, 0.0025]
    errors = np.array(
        [np.abs(integrate(pvec, x0, voltages, dt, 1.0) - truth).max() for dt in steps]
    )
    assert errors[1] < 1e-6  # at the controller's 10 ms step
    assert errors[-1] > 20 * reference_error  # the reference resolves the finest error
    ratios = errors[:-1] / errors[1:]
    orders = np.log2(ratios)
    print("RK4 errors", errors, "ratios", ratios)
    assert np.all((orders > 3.7) & (orders < 4.5)), orders
    assert 14.0 < ratios[-1] < 19.0  # halving dt divides the error by ~16


def test_rk4_on_the_linear_motor_is_the_fourth_order_taylor_propagator(nominal, pvec):
    """For x' = A x + b V, one RK4 step is x1 = T4(hA) x0 + h S4(hA) b V exactly."""
    p = nominal
    damping = p.viscous_friction + p.base_friction
    a = np.array(
        [
            [-p.resistance / p.inductance, -p.back_emf_constant / p.inductance],
            [p.torque_constant / p.motor_inertia, -damping / p.motor_inertia],
        ]
    )
    b = np.array([1.0 / p.inductance, 0.0])
    h, voltage = 0.01, 2.7
    z = h * a
    eye = np.eye(2)
    t4 = eye + z + z @ z / 2 + z @ z @ z / 6 + z @ z @ z @ z / 24
    s4 = eye + z / 2 + z @ z / 6 + z @ z @ z / 24
    x0 = np.zeros(model.N_STATES)
    x0[CURRENT], x0[SPEED] = 0.4, 1.5
    x0[CURRENT + 1], x0[SPEED + 1] = -0.2, 3.0
    x1 = integrators.rk4_step(x0[None], np.array([voltage, voltage]), pvec, h)[0]
    for motor in (0, 1):
        motor_state = np.array([x0[CURRENT + motor], x0[SPEED + motor]])
        expected = t4 @ motor_state + h * s4 @ b * voltage
        np.testing.assert_allclose([x1[CURRENT + motor], x1[SPEED + motor]], expected, rtol=1e-13)
        # ... which is within RK4's local error, ~(h |lambda|)^5 / 120 = 3e-5 relative, of the
        # exact zero-order-hold propagator.
        m = np.zeros((3, 3))
        m[:2, :2], m[:2, 2] = z, h * b * voltage
        exact = expm(m)[:2, :2] @ motor_state + expm(m)[:2, 2]
        assert 0.0 < np.abs(expected - exact).max() < 1e-4
    # Stability at the controller step: |T4(h lambda)| < 1 for both motor poles.
    assert np.all(np.abs(np.linalg.eigvals(t4)) < 1.0)


def test_rk4_fixed_point_is_the_exact_equilibrium(nominal, pvec, motor_steady):
    speed, current, _ = motor_steady(nominal, 4.0)
    x = integrate(pvec, np.zeros(model.N_STATES), (4.0, 4.0), 0.01, 20.0)
    np.testing.assert_allclose(x[SPEED : SPEED + 4], speed, rtol=1e-12)
    np.testing.assert_allclose(x[CURRENT : CURRENT + 4], current, rtol=1e-12)


def test_local_error_is_fifth_order(nominal, pvec, rhs, motor_steady):
    x0 = moving_state(nominal, pvec, motor_steady)
    x0[model.YAW_RATE] = 0.5
    voltages = (1.0, 3.5)
    errors = []
    for h in (0.01, 0.005):
        exact = solve_ivp(
            rhs, (0.0, h), x0, args=(voltages,), rtol=1e-12, atol=1e-14, method="DOP853"
        ).y[:, -1]
        errors.append(
            np.abs(integrators.rk4_step(x0[None], np.array(voltages), pvec, h)[0] - exact).max()
        )
    # A 2.5 V voltage step on moving motors: local error ~4e-5 rad/s at 10 ms, ratio ~2^5.
    assert errors[0] < 1e-4
    assert 26.0 < errors[0] / errors[1] < 36.0


def test_fault_and_disturbance_arguments_match_solve_ivp(nominal, pvec, rhs, motor_steady):
    """Torque gain/offset and a body load reach the integrator as they reach the model, row by
    row: in a two-rover batch only the first rover carries them."""
    x0 = moving_state(nominal, pvec, motor_steady)
    gain = np.array([[0.1, 0.0, -0.2, 0.0], [0.0, 0.0, 0.0, 0.0]])
    offset = np.array([[0.0, 0.02, 0.0, -0.01], [0.0, 0.0, 0.0, 0.0]])
    load = np.array([[-0.3, 0.1, 0.0, 0.0, 0.0, 0.02], [0.0] * 6])
    voltages = np.array([2.5, 2.0])

    def f(t, x):
        pair = np.stack([x, x])
        return model.state_derivative(pair, voltages, pvec, gain, offset, load)[0]

    faulty_truth = solve_ivp(f, (0.0, 0.5), x0, rtol=1e-10, atol=1e-12).y[:, -1]
    healthy_truth = solve_ivp(rhs, (0.0, 0.5), x0, args=(voltages,), rtol=1e-10, atol=1e-12).y[
        :, -1
    ]
    x = np.stack([x0, x0])
    for _ in range(50):
        x = integrators.rk4_step(
            x, voltages, pvec, 0.01, torque_gain=gain, torque_offset=offset, disturbance=load
        )
    assert np.abs(x[0] - faulty_truth).max() < 1e-7
    assert np.abs(x[1] - healthy_truth).max() < 1e-7
    assert np.abs(faulty_truth - healthy_truth).max() > 1e-3  # the faults and the load do matter


def test_batch_rows_are_independent(pvec):
    rng = np.random.default_rng(7)
    states = np.zeros((6, model.N_STATES))
    states[:, model.SURGE] = rng.uniform(0.1, 0.4, 6)
    states[:, model.YAW] = rng.uniform(-math.pi, math.pi, 6)
    states[:, CURRENT : CURRENT + 4] = rng.uniform(0.0, 0.3, (6, 4))
    volts = rng.uniform(-3, 3, (6, 2))
    batch = integrators.rk4_step(states, volts, pvec, 0.01)
    for k in range(6):
        np.testing.assert_array_equal(
            batch[k], integrators.rk4_step(states[k], volts[k], pvec, 0.01)[0]
        )
    # The input is not modified in place.
    again = integrators.rk4_step(states, volts, pvec, 0.01)
    np.testing.assert_array_equal(batch, again)
    # dt really is the step: two half steps are close to, but not equal to, one full step.
    half = integrators.rk4_step(
        integrators.rk4_step(states, volts, pvec, 0.005), volts, pvec, 0.005
    )
    assert 0.0 < np.abs(half - batch).max() < 1e-3


@pytest.mark.parametrize("dt", [0.01, 0.02])
def test_zero_voltage_at_rest_stays_at_rest(pvec, dt):
    x = np.zeros((1, model.N_STATES))
    x[0, 0], x[0, model.YAW] = 1.0, 0.3
    np.testing.assert_array_equal(integrators.rk4_step(x, np.zeros(2), pvec, dt), x)
