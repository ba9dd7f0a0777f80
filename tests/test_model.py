"""The rover model (paper eqs 9-22) against independent references.

References: python-control's transfer function of one motor, closed-form steady states of the
motor and of the rover's force balance, ``scipy.integrate.solve_ivp`` at rtol 1e-10, numerically
differentiated trajectories and ``scipy.differentiate.jacobian``.  Nothing here compares the
model with itself.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy.differentiate import jacobian
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, minimize_scalar

from rover_fdir_env import Disturbance, guidance, integrators, model, simulate
from rover_fdir_env.parameters import RoverParameters

IVP = {"method": "RK45", "rtol": 1e-10, "atol": 1e-12}
SPEED, CURRENT = model.SPEED, model.CURRENT


def motor_transfer_functions(p: RoverParameters):
    """Voltage -> speed and voltage -> current of one unloaded motor (eqs 16-17)."""
    s = control.tf("s")
    damping = p.viscous_friction + p.base_friction
    denominator = (p.inductance * s + p.resistance) * (p.motor_inertia * s + damping) + (
        p.torque_constant * p.back_emf_constant
    )
    return p.torque_constant / denominator, (p.motor_inertia * s + damping) / denominator


def rk4_run(pvec, x0, voltages, n_steps, dt=0.01):
    states = [np.asarray(x0, float)]
    x = np.asarray(x0, float)[None, :]
    for _ in range(n_steps):
        x = integrators.rk4_step(x, np.asarray(voltages, float), pvec, dt)
        states.append(x[0])
    return np.array(states)


# --------------------------------------------------------------------------- motor dynamics


@pytest.mark.parametrize(("left", "right"), [(2.0, 2.0), (3.0, -1.5)])
def test_motor_step_response_matches_python_control(nominal, rhs, left, right):
    speed_tf, current_tf = motor_transfer_functions(nominal)
    t = np.linspace(0.0, 2.0, 201)
    sol = solve_ivp(
        rhs, (0.0, 2.0), np.zeros(model.N_STATES), args=((left, right),), t_eval=t, **IVP
    )
    assert sol.success
    for motor, voltage in enumerate((left, left, right, right)):
        speed_ref = control.step_response(voltage * speed_tf, t).outputs
        current_ref = control.step_response(voltage * current_tf, t).outputs
        np.testing.assert_allclose(sol.y[SPEED + motor], speed_ref, rtol=0, atol=1e-8)
        np.testing.assert_allclose(sol.y[CURRENT + motor], current_ref, rtol=0, atol=1e-8)


def test_motor_step_response_rk4_at_controller_step(nominal, pvec):
    """The fixed-step model at dt = 10 ms follows the transfer function to RK4 accuracy."""
    speed_tf, _ = motor_transfer_functions(nominal)
    states = rk4_run(pvec, np.zeros(model.N_STATES), (2.0, 2.0), 300)
    reference = control.step_response(2.0 * speed_tf, np.arange(301) * 0.01).outputs
    error = np.abs(states[:, SPEED] - reference).max()
    assert error < 2e-4  # of a 4.3 rad/s response
    assert error > 0.0  # RK4 is not exact: the comparison is live


def test_motor_poles_and_time_constants(nominal, pvec):
    speed_tf, _ = motor_transfer_functions(nominal)
    poles = np.sort(control.poles(speed_tf).real)
    np.testing.assert_allclose(poles, [-31.77, -10.23], atol=0.01)  # spec: about -32 and -10
    assert nominal.inductance / nominal.resistance == pytest.approx(0.025)  # 25 ms

    # The model's own linearisation (at a moving, turning state) has the same motor poles, and
    # its body block gives the spec's surge and yaw time constants.
    x = np.zeros(model.N_STATES)
    x[model.SURGE], x[model.YAW_RATE] = 0.05, 0.1
    x[CURRENT : CURRENT + 4], x[SPEED : SPEED + 4] = 0.1, 3.0

    def f(z):
        flat = z.reshape(model.N_STATES, -1).T
        out = model.state_derivative(flat, np.array([2.0, 2.0]), pvec)
        return out.T.reshape(z.shape)

    res = jacobian(f, x)
    J = res.df
    motor_rows = [CURRENT + m for m in range(4)] + [SPEED + m for m in range(4)]
    block = J[np.ix_(motor_rows, motor_rows)]
    eig = np.sort(np.linalg.eigvals(block).real)
    np.testing.assert_allclose(eig, np.repeat(poles, 4), rtol=1e-6)
    # Unloaded motors: nothing of the rigid body enters the motor equations.
    body = [i for i in range(model.N_STATES) if i not in motor_rows]
    assert np.abs(J[np.ix_(motor_rows, body)]).max() < 1e-9
    assert -1.0 / J[model.SURGE, model.SURGE] == pytest.approx(0.46, abs=0.01)
    assert -1.0 / J[model.YAW_RATE, model.YAW_RATE] == pytest.approx(0.071, abs=0.001)


# ------------------------------------------------------------------------------ steady states


def force_balance_speed(p: RoverParameters, torque: float) -> float:
    """Solve 4 tau / Rw = m g sigma_x u + 1/2 rho Cd Ax u |u| for u (closed form, signed)."""
    force = 4.0 * torque / p.wheel_radius
    friction = p.mass * p.gravity * p.friction_surge
    drag = 0.5 * p.air_density * p.drag_coefficient * p.area_x
    speed = (-friction + math.sqrt(friction**2 + 4.0 * drag * abs(force))) / (2.0 * drag)
    return math.copysign(speed, force)


@pytest.mark.parametrize("voltage", [2.0, 6.0, -3.0])
def test_straight_steady_state_matches_closed_form(nominal, pvec, rhs, motor_steady, voltage):
    speed, current, torque = motor_steady(nominal, voltage)
    sol = solve_ivp(rhs, (0.0, 15.0), np.zeros(model.N_STATES), args=((voltage, voltage),), **IVP)
    x = sol.y[:, -1]
    np.testing.assert_allclose(x[SPEED : SPEED + 4], speed, rtol=1e-8)
    np.testing.assert_allclose(x[CURRENT : CURRENT + 4], current, rtol=1e-8)
    assert model.motor_torque(x[CURRENT], pvec) == pytest.approx(torque, rel=1e-8)
    surge = force_balance_speed(nominal, torque)
    assert x[model.SURGE] == pytest.approx(surge, rel=1e-8)
    assert guidance.encoder_ground_speed(speed, pvec) == pytest.approx(surge, rel=1e-12)
    assert x[model.SWAY] == 0.0 and x[model.YAW_RATE] == 0.0


def test_spec_sanity_figures_at_two_volts(nominal, pvec, motor_steady):
    speed, current, torque = motor_steady(nominal, 2.0)
    assert speed == pytest.approx(4.3, abs=0.01)
    assert torque == pytest.approx(0.025, abs=0.0005)
    assert guidance.encoder_ground_speed(speed, pvec) == pytest.approx(0.34, abs=0.005)
    assert speed / 2.0 == pytest.approx(2.15, abs=0.01)  # rad/s per volt, paper Fig. 9d


def test_encoder_ground_speed_is_odd_and_zero_at_rest(pvec):
    assert guidance.encoder_ground_speed(0.0, pvec) == 0.0
    for omega in (0.5, 4.0, 12.0):
        forward = guidance.encoder_ground_speed(omega, pvec)
        reverse = guidance.encoder_ground_speed(-omega, pvec)
        assert forward > 0.0 > reverse
        # Signed efficiency: reverse current makes a little more torque, so reverse is faster.
        assert abs(reverse) > forward


# ---------------------------------------------------------------------------------- torque


def test_max_motor_torque(nominal, pvec):
    res = minimize_scalar(
        lambda i: -model.motor_torque(i, pvec),
        bounds=(0.0, 5.0),
        method="bounded",
        options={"xatol": 1e-10},
    )
    assert res.x == pytest.approx(2.26, abs=0.005)
    assert -res.fun == pytest.approx(0.237, abs=0.0005)
    # Closed form of the parabola's vertex.
    a, g, kt = nominal.efficiency_slope, nominal.efficiency_offset, nominal.torque_constant
    assert res.x == pytest.approx(-g / (2 * a), rel=1e-6)
    assert -res.fun == pytest.approx(-kt * g * g / (4 * a), rel=1e-9)
    # Beyond the peak the torque falls.
    assert model.motor_torque(3.0, pvec) < model.motor_torque(2.26, pvec)


def test_torque_map_inverse_and_signed_efficiency(nominal, pvec):
    a, g, kt = nominal.efficiency_slope, nominal.efficiency_offset, nominal.torque_constant
    for tau in (0.001, 0.025, 0.1, 0.2):
        closed = (-g + math.sqrt(g * g + 4 * a * tau / kt)) / (2 * a)
        root = brentq(lambda i, tau=tau: model.motor_torque(i, pvec) - tau, 0.0, 2.2)
        assert closed == pytest.approx(root, rel=1e-9)
    assert (-g + math.sqrt(g * g + 4 * a * 1e-6 / kt)) / (2 * a) == pytest.approx(
        1e-6 / (kt * g), rel=1e-5
    )
    # eta = alpha i + gamma on the signed current: reverse torque is stronger.
    assert model.motor_torque(1.0, pvec) == pytest.approx(0.35 * (0.6 - 0.133))
    assert model.motor_torque(-1.0, pvec) == pytest.approx(-0.35 * (0.6 + 0.133))


# ----------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("voltage", [2.5, -2.0])
def test_equal_voltages_drive_straight(pvec, voltage):
    x0 = np.zeros(model.N_STATES)
    states = rk4_run(pvec, x0, (voltage, voltage), 300)
    assert np.all(states[:, 1] == 0.0)  # y
    assert np.all(states[:, model.YAW] == 0.0)
    assert np.all(states[:, model.SWAY] == 0.0)
    assert np.sign(states[-1, 0]) == np.sign(voltage) and abs(states[-1, 0]) > 0.3


def test_straight_along_a_heading(pvec):
    """Started at yaw 60 deg, equal voltages move the rover along that heading."""
    x0 = np.zeros(model.N_STATES)
    x0[model.YAW] = math.radians(60.0)
    states = rk4_run(pvec, x0, (2.0, 2.0), 200)
    assert np.all(states[:, model.YAW] == x0[model.YAW])
    heading = math.atan2(states[-1, 1], states[-1, 0])
    assert heading == pytest.approx(math.radians(60.0), abs=1e-12)


def test_left_voltage_higher_turns_right(pvec):
    right_turn = rk4_run(pvec, np.zeros(model.N_STATES), (3.0, 1.0), 300)
    yaw = right_turn[:, model.YAW]
    assert np.all(np.diff(yaw[1:]) > 0.0)  # yaw increases from the first step on
    assert yaw[-1] > 0.3 and right_turn[-1, model.YAW_RATE] > 0.0
    assert right_turn[-1, 1] > 0.05  # z down: a right turn moves toward +y
    left_turn = rk4_run(pvec, np.zeros(model.N_STATES), (1.0, 3.0), 300)
    # Mirror image: y, yaw, sway and yaw rate flip sign, x does not.
    np.testing.assert_allclose(left_turn[:, 0], right_turn[:, 0], rtol=1e-12, atol=1e-15)
    for index in (1, model.YAW, model.SWAY, model.YAW_RATE):
        np.testing.assert_allclose(
            left_turn[:, index], -right_turn[:, index], rtol=1e-12, atol=1e-15
        )


# ---------------------------------------------------------------------------- accelerometer


def test_accelerometer_at_rest_reads_minus_g(pvec):
    for pose in ((0.0, 0.0, 0.0), (3.0, -1.0, 2.0), (-5.0, 4.0, -3.0)):
        x = np.zeros(model.N_STATES)
        x[0], x[1], x[model.YAW] = pose
        y = model.sensor_outputs(x[None], pvec)[0]
        np.testing.assert_array_equal(y[model.ACCEL : model.ACCEL + 3], [0.0, 0.0, -9.81])
        np.testing.assert_array_equal(y[:6], x[:6])
        np.testing.assert_array_equal(y[model.GYRO :], 0.0)


def test_accelerometer_gives_specific_force_in_a_turn(pvec, rhs):
    """Body-frame specific force = second derivative of the world position rotated into B.

    The reference differentiates a solve_ivp trajectory twice (central differences), so it never
    looks at the model's force or velocity equations.  In the steady turn accel_y = r u is far
    from dv/dt (~0): the accelerometer does not read dv/dt.
    """
    voltages = (3.0, 1.0)
    h = 1e-3
    centres = np.array([0.3, 1.0, 8.0])
    t_eval = np.sort(np.concatenate([centres - h, centres, centres + h]))
    sol = solve_ivp(
        rhs,
        (0.0, 8.0 + 2 * h),
        np.zeros(model.N_STATES),
        args=(voltages,),
        t_eval=t_eval,
        rtol=1e-12,
        atol=1e-13,
    )
    assert sol.success
    for j in range(len(centres)):
        before, state, after = sol.y[:, 3 * j], sol.y[:, 3 * j + 1], sol.y[:, 3 * j + 2]
        world = (after[:2] - 2 * state[:2] + before[:2]) / h**2
        psi = state[model.YAW]
        body = np.array(
            [
                math.cos(psi) * world[0] + math.sin(psi) * world[1],
                -math.sin(psi) * world[0] + math.cos(psi) * world[1],
            ]
        )
        y = model.sensor_outputs(state[None], pvec)[0]
        np.testing.assert_allclose(y[model.ACCEL : model.ACCEL + 2], body, atol=2e-5)
        assert y[model.ACCEL + 2] == pytest.approx(-9.81, abs=1e-12)

    steady = sol.y[:, -2]
    rates = rhs(0.0, steady, voltages)
    y = model.sensor_outputs(steady[None], pvec)[0]
    u, v, r = steady[model.SURGE], steady[model.SWAY], steady[model.YAW_RATE]
    assert abs(rates[model.SWAY]) < 1e-6  # steady: dv/dt ~ 0 ...
    assert y[model.ACCEL + 1] > 0.05  # ... but the rover feels the centripetal force
    assert y[model.ACCEL + 1] == pytest.approx(rates[model.SWAY] + r * u, rel=1e-9)
    assert y[model.ACCEL] == pytest.approx(rates[model.SURGE] - r * v, rel=1e-9)


def test_drag_and_friction_oppose_motion_in_reverse(pvec):
    x = np.zeros(model.N_STATES)
    x[model.SURGE] = -0.3
    rates = model.state_derivative(x[None], np.zeros(2), pvec)[0]
    assert rates[model.SURGE] > 0.0
    p = RoverParameters()
    expected = (
        p.mass * p.gravity * p.friction_surge * 0.3
        + 0.5 * p.air_density * p.drag_coefficient * p.area_x * 0.09
    ) / p.mass
    assert rates[model.SURGE] == pytest.approx(expected, rel=1e-12)


def test_batched_model_matches_rows(pvec):
    rng = np.random.default_rng(3)
    states = rng.normal(size=(5, model.N_STATES)) * 0.3
    states[:, 3:5] = 0.0
    volts = rng.normal(size=(5, 2))
    batch = model.state_derivative(states, volts, pvec)
    for k in range(5):
        np.testing.assert_array_equal(
            batch[k], model.state_derivative(states[k], volts[k], pvec)[0]
        )
    # One parameter row per rover: a heavier rover accelerates less under the same force.
    heavy = RoverParameters(mass=4.296).to_vector()
    rows = model.state_derivative(np.repeat(states[:1], 2, 0), volts[:1], np.stack([pvec, heavy]))
    assert not np.array_equal(rows[0], rows[1])


def test_a_pull_below_the_traction_limit_slows_the_rover_without_reversing_it():
    """0.2 N along -x of the body, a tenth of the traction at cruise, on a path that starts with a
    sharp turn: the rover still visits every waypoint, slower by the speed the pull costs against
    the surge friction, ``0.2 / (m g sigma_u)`` (the slip cap of ``body_force_moment``)."""
    waypoints = ((0.21, -2.44), (0.58, -4.28))
    pull = Disturbance(body_force_x=-0.2)
    free = simulate([], waypoints=waypoints)
    pulled = simulate([], waypoints=waypoints, disturbance=pull)
    final = np.hypot(*(pulled.true_states[:, :2] - np.array(waypoints[-1])).T)
    assert final.min() < 0.2  # reached the last waypoint (acceptance radius 0.175 m)
    cruise = (free.time > 5.0) & (free.time < 8.0)  # the straight leg after the turn
    p = RoverParameters()
    expected = 0.2 / (p.mass * p.gravity * p.friction_surge)
    slower = free.true_states[cruise, 6].mean() - pulled.true_states[cruise, 6].mean()
    assert pulled.true_states[cruise, 6].min() > 0.0
    assert slower == pytest.approx(expected, rel=0.1)


@pytest.mark.parametrize(
    "load",
    [
        Disturbance(),
        Disturbance(variation=0.5),
        Disturbance(world_force=(0.3, -0.2), variation=0.5, variation_period=7.0),
        Disturbance(body_force_x=-0.2, yaw_moment=0.01),
    ],
)
def test_disturbance_row_rotates_the_load_into_the_body_frame(load):
    """The body-frame load against the rotation of the world force by the heading, written out
    here in numpy; a run without a load (whatever its variation) gets exact zeros."""
    from rover_fdir_env.disturbances import disturbance_row

    yaw, time = 0.7, 3.3
    out = np.full(6, np.nan)
    disturbance_row(load.to_vector(), yaw, time, out)
    scale = 1.0 + load.variation * np.sin(2.0 * np.pi * time / load.variation_period)
    world_to_body = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
    force = world_to_body @ np.asarray(load.world_force) + [load.body_force_x, 0.0]
    expected = scale * np.array([force[0], force[1], 0.0, 0.0, 0.0, load.yaw_moment])
    np.testing.assert_allclose(out, expected, rtol=1e-13, atol=1e-15)
    if load.is_none:
        assert (out == 0.0).all()
