"""Genisa inverse simulation: Newton's Jacobian, the closed-form encoder inverse, infeasible
drives and the noise floor of the input residuals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.differentiate import jacobian

from rover_fdir_env import Fault, SensorNoise, integrators, invsim, model, simulate, simulate_batch
from rover_fdir_env.invsim import (
    ENCODER_MODULE,
    IMU_MODULE,
    InvSimModule,
    NewtonSettings,
    one_step_driving_quantities,
)
from rover_fdir_env.residuals import VARIABLE_NAMES, ResidualSuite, SuiteConfig
from rover_fdir_env.scenarios import Scenario
from rover_fdir_env.simulation import suite_config_for

DT = 0.01
MODULES = (IMU_MODULE, ENCODER_MODULE)


@pytest.fixture(scope="module")
def turning_state():
    """A state and voltage from the middle of a turn on the default path (t = 11 s)."""
    run = simulate([], duration=12.0)
    k = 1100
    return run.true_states[k].copy(), run.inputs[k + 1].copy()


def newton_jacobian(state, voltage, module, pvec, step):
    """The Jacobian Newton computes (and refreshes when Broyden updates stop helping): invsim's
    own forward-difference routine, after the mismatch at the base voltage as Genisa does (the
    probes reuse that step's first body slope)."""
    work = np.zeros((invsim.N_GENISA_WORK_ROWS, model.N_STATES))
    base = np.empty(2)
    invsim._mismatch(
        state, voltage, module.to_vector(), pvec, DT, np.zeros(2), work, np.empty(20), base, 0.0
    )
    out = np.empty((2, 2))
    invsim._jacobian(
        state.copy(),
        voltage.copy(),
        module.to_vector(),
        pvec,
        DT,
        np.zeros(2),
        base.copy(),
        step,
        work,
        out,
    )
    return out


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.name)
def test_newton_jacobian_matches_scipy_differentiate(module, turning_state, pvec):
    state, voltage = turning_state
    assert abs(state[model.YAW_RATE]) > 0.5 and abs(voltage[0] - voltage[1]) > 2.0  # nontrivial

    def f(v):
        flat = v.reshape(2, -1).T
        states = np.repeat(state[None], flat.shape[0], axis=0)
        return one_step_driving_quantities(states, flat, module, pvec).T.reshape(v.shape)

    reference = jacobian(f, voltage, tolerances={"atol": 1e-12, "rtol": 1e-12})
    assert np.abs(reference.error).max() < 1e-9
    newton = newton_jacobian(state, voltage, module, pvec, NewtonSettings().difference_step)
    scale = np.abs(reference.df).max()
    np.testing.assert_allclose(newton, reference.df, rtol=0, atol=1e-5 * scale)
    print(module.name, "Jacobian", reference.df.tolist())
    if module is ENCODER_MODULE:
        # Encoder 1 depends on the left voltage only, encoder 4 on the right.
        assert abs(reference.df[0, 1]) < 1e-9 * scale and abs(reference.df[1, 0]) < 1e-9 * scale
    else:
        assert np.all(np.abs(reference.df) > 0.05)


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.name)
def test_genisa_step_inverts_the_one_step_map(module, turning_state, pvec):
    state, voltage = turning_state
    target = one_step_driving_quantities(state[None], voltage[None], module, pvec)[0]
    # A warm start (as the suite has), a cold one from 0 V and one 3 V off on both sides.
    for guess in (voltage + np.array([0.3, -0.2]), np.zeros(2), voltage + np.array([3.0, -3.0])):
        solved, next_state, diagnostics = invsim.genisa_step(
            state[None], guess, target, module, pvec
        )
        np.testing.assert_allclose(solved[0], voltage, atol=1e-8)
        expected_state = integrators.rk4_step(state[None], voltage, pvec, DT)[0]
        np.testing.assert_allclose(next_state[0], expected_state, atol=1e-9)
        assert diagnostics[0, 1] == 1.0 and diagnostics[0, 0] <= 12


def test_spec_coefficients_of_the_encoder_inverse(nominal):
    p = nominal
    damping = p.viscous_friction + p.base_friction
    a = p.inductance * p.motor_inertia / p.torque_constant
    b = (p.inductance * damping + p.resistance * p.motor_inertia) / p.torque_constant
    c = p.resistance * damping / p.torque_constant + p.back_emf_constant
    assert (a, b, c) == pytest.approx((1.4286e-3, 0.06, 0.4643), rel=1e-4)


def smooth_drive(pvec, n_steps):
    """Drive the rover open loop with smooth sinusoidal voltages (held over each 10 ms step)
    and record what the rover would emit: (u_k, y_{k+1}, dy/dt_{k+1})."""
    t_mid = (np.arange(n_steps) + 0.5) * DT
    fade = np.minimum(1.0, t_mid / 2.0)
    fade = fade * fade * (3.0 - 2.0 * fade)  # smooth start from rest
    voltages = np.stack(
        [fade * (2.0 + np.sin(0.8 * t_mid)), fade * (2.0 + 0.7 * np.sin(1.3 * t_mid + 0.5))], axis=1
    )
    x = np.zeros((1, model.N_STATES))
    outputs, rates = np.empty((n_steps, 16)), np.empty((n_steps, 16))
    rate_state = np.array([0, 1, 2, 3, 4, 5, -1, -1, -1, 9, 10, 11, 16, 17, 18, 19])
    for k in range(n_steps):
        x = integrators.rk4_step(x, voltages[k], pvec, DT)
        derivative = model.state_derivative(x, voltages[k], pvec)[0]
        outputs[k] = model.sensor_outputs(x, pvec)[0]
        rates[k] = np.where(rate_state >= 0, derivative[np.maximum(rate_state, 0)], np.nan)
    return voltages, outputs, rates


def test_encoder_invsim_reproduces_the_closed_form_inverse(nominal, pvec):
    """V = (L Jm/Kt) W'' + ((L (b+xi) + R Jm)/Kt) W' + (R (b+xi)/Kt + Ke) W, integrated over each
    step from the measured speeds W and their measured rates W' (W' is continuous, so the mean
    of W'' over a step is (W'_{k+1} - W'_k)/dt; the mean of W is the corrected trapezoid)."""
    voltages, outputs, rates = smooth_drive(pvec, 800)
    suite = ResidualSuite(SuiteConfig())
    suite.reset(np.zeros(model.N_STATES), model.sensor_outputs(np.zeros((1, 20)), pvec)[0])
    result = suite.advance(voltages[None], outputs[None], rates[None], record_estimates=True)
    assert np.all(result.diagnostics[0, :, :, 1] == 1.0)
    encoder = suite.estimator_names.index("invsim_encoder")
    first_input = VARIABLE_NAMES.index("voltage_left")
    estimate = result.estimates[0, :, encoder, first_input : first_input + 2]

    p = nominal
    damping = p.viscous_friction + p.base_friction
    a = p.inductance * p.motor_inertia / p.torque_constant
    b = (p.inductance * damping + p.resistance * p.motor_inertia) / p.torque_constant
    c = p.resistance * damping / p.torque_constant + p.back_emf_constant
    for side, channel in ((0, 12), (1, 15)):
        w = np.concatenate([[0.0], outputs[:, channel]])
        w_rate = np.concatenate([[0.0], rates[:, channel]])
        mean_w = (w[1:] + w[:-1]) / 2.0 - DT / 12.0 * np.diff(w_rate)
        closed_form = a * np.diff(w_rate) / DT + b * np.diff(w) / DT + c * mean_w
        error = np.abs(estimate[:, side] - closed_form).max()
        print(f"side {side}: |InvSim - closed form| max {error:.2e} V")
        assert error < 1e-5  # RK4's local error; the voltages span 0..3 V
    for name in ("voltage_left", "voltage_right"):
        for module in ("invsim_encoder", "invsim_imu"):
            residual = result.residuals[0, :, suite.index(f"input.{name}:{module}-measured")]
            # Newton stops on a proposed update under NewtonSettings.tolerance (1e-8 V).
            assert np.abs(residual).max() < 1e-7, (name, module)


@pytest.mark.parametrize(
    "fault",
    # With the IMU module's velocity feedback (gain k = 2 1/s) an accelerometer bias b makes the
    # model run b/k faster than the rover: 6 m/s^2 asks ~3 m/s more, beyond the motors' 0.237 N m
    # peak (3 m/s^2 is now feasible).  0.5 N m per left wheel is beyond the peak outright.
    [Fault("output", "accel_x", 6.0, onset=5.0), Fault("process", "torque_left", 0.5, onset=5.0)],
    ids=["accel_x-bias-6", "torque_left-0.5Nm"],
)
def test_infeasible_drive_is_flagged_and_stays_finite(fault):
    run = simulate([fault], duration=10.0)
    converged = run.diagnostic("invsim_imu", "converged")
    after = run.time >= fault.onset
    failures = int((converged[after] == 0).sum())
    print(fault.name, fault.magnitude, "IMU steps not converged:", failures, "of", after.sum())
    assert failures > 10
    assert np.all(converged[~after & (run.time > 0.5)] == 1.0)
    assert np.all(np.isfinite(run.residuals)) and np.all(np.isfinite(run.diagnostics))
    bound = NewtonSettings().input_bound
    imu_inputs = run.residual("input.voltage_left:invsim_imu-measured") + run.inputs[:, 0]
    assert np.abs(imu_inputs).max() <= bound + 1e-12
    # The encoder module is driven by healthy channels and keeps converging (an accelerometer
    # fault, or a torque fault the unloaded motors never feel).
    assert run.diagnostic("invsim_encoder", "converged").mean() > 0.99


NOISE_SEEDS = (0, 1, 2, 3)
# Measured over seeds 0-3 (std of the input residual between 2 s and the fault at 15 s); each
# bound is about twice the largest measurement.
ENCODER_NOISE_BOUND = 0.25  # V: measured 0.124-0.125 V
IMU_STD_BOUND = 0.25  # V: measured 0.117-0.120 V (0.16-0.33 V before the IMU module's velocity
#                       feedback bounded the drift an accelerometer bias causes)
IMU_JITTER_BOUND = 0.1  # V: step-to-step part, measured 0.042-0.045 V


def test_input_residual_noise_with_realistic_sensors():
    """Realistic sensor noise: simulate picks the derivative filter; the input residuals' noise
    before the fault is measured and bounded, and the 1 V fault still shows."""
    scenarios = [
        Scenario(
            faults=(Fault("input", "voltage_left", 1.0, onset=15.0),),
            duration=20.0,
            noise=SensorNoise.realistic(),
            seed=seed,
        )
        for seed in NOISE_SEEDS
    ]
    assert suite_config_for(scenarios[0]).derivatives == "filter"
    runs = simulate_batch(scenarios)
    for run in runs:
        t = run.time
        before, after = (t >= 2.0) & (t < 15.0), t >= 16.0
        assert np.all(np.isfinite(run.residuals))
        enc = run.residual("input.voltage_left:invsim_encoder-measured")
        imu = run.residual("input.voltage_left:invsim_imu-measured")
        enc_std, imu_std = enc[before].std(), imu[before].std()
        imu_jitter = np.diff(imu[before]).std() / np.sqrt(2.0)
        print(
            f"seed {run.scenario.seed}: encoder std {enc_std:.3f} V (bound {ENCODER_NOISE_BOUND}), "
            f"IMU std {imu_std:.3f} V (bound {IMU_STD_BOUND}), IMU jitter {imu_jitter:.3f} V "
            f"(bound {IMU_JITTER_BOUND}); mean shift at the fault: encoder "
            f"{enc[after].mean() - enc[before].mean():.3f} V, IMU "
            f"{imu[after].mean() - imu[before].mean():.3f} V"
        )
        assert enc_std < ENCODER_NOISE_BOUND
        assert imu_std < IMU_STD_BOUND
        assert imu_jitter < IMU_JITTER_BOUND
        # Both modules still measure the 1 V fault: their means move by the fault.
        assert enc[after].mean() - enc[before].mean() == pytest.approx(1.0, abs=0.05)
        assert imu[after].mean() - imu[before].mean() == pytest.approx(1.0, abs=0.1)
        right = run.residual("input.voltage_right:invsim_encoder-measured")
        assert abs(right[after].mean()) < 0.05


def test_invsim_module_validation():
    with pytest.raises(ValueError, match="InvSimModule.channels.*'speed'.*allowed"):
        InvSimModule("invsim_x", ("speed", "gyro_z"), (0, 1))
    with pytest.raises(ValueError, match="accel_x has no model rate"):
        InvSimModule("invsim_x", ("accel_x", "gyro_z"), (1, 1))
    with pytest.raises(ValueError, match="InvSimModule.name"):
        InvSimModule("imu", ("accel_x", "gyro_z"), (0, 1))
    with pytest.raises(ValueError, match="two different outputs"):
        InvSimModule("invsim_x", ("gyro_z", "gyro_z"), (1, 1))
    with pytest.raises(ValueError, match="NewtonSettings.max_iterations"):
        NewtonSettings(max_iterations=0)
    with pytest.raises(ValueError, match="NewtonSettings.tolerance"):
        NewtonSettings(tolerance=-1.0)
