"""The paper's three cases (shared/spec/paper-cases.md) and generalisations, via simulate()."""

from __future__ import annotations

import control
import numpy as np
import pytest

from rover_fdir_env import Fault, SensorNoise, simulate
from rover_fdir_env.model import OUTPUT_NAMES
from rover_fdir_env.parameters import RoverParameters

DURATION = 30.0
IMU, ENC = "invsim_imu", "invsim_encoder"
MODULES = (IMU, ENC)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def motor_speed_response(magnitude: float, onset: float, time: np.ndarray) -> np.ndarray:
    """Speed change of one motor after a voltage step (python-control: the reference)."""
    p = RoverParameters()
    s = control.tf("s")
    damping = p.viscous_friction + p.base_friction
    tf = p.torque_constant / (
        (p.inductance * s + p.resistance) * (p.motor_inertia * s + damping)
        + p.torque_constant * p.back_emf_constant
    )
    dt = time[1] - time[0]
    first = int(round(onset / dt))  # row of the first step driven by the faulty voltage
    out = np.zeros_like(time)
    grid = np.arange(len(time) - first + 1) * dt
    out[first:] = magnitude * control.step_response(tf, grid).outputs[1:]
    return out


# ----------------------------------------------------------------------- case 1: output fault

OUTPUT_CASES = [
    ("accel_x", 0.5, 15.0),  # the paper's case
    ("gyro_z", -0.1, 10.0),
    ("encoder_3", 2.0, 5.0),
    ("position_y", 0.05, 20.0),
    ("yaw", -0.2, 12.0),
    ("accel_y", 0.3, 25.0),
]


@pytest.mark.parametrize(("channel", "magnitude", "onset"), OUTPUT_CASES)
def test_case1_output_fault_residual_equals_fault(channel, magnitude, onset):
    run = simulate([Fault("output", channel, magnitude, onset=onset)], duration=DURATION, seed=0)
    fault = run.fault_signal()
    assert fault[run.time >= onset].min() == magnitude and np.all(fault[run.time < onset] == 0.0)
    residual = run.residual(f"output.{channel}:measured-forward")
    np.testing.assert_allclose(residual, fault, rtol=0, atol=1e-9)
    for other in OUTPUT_NAMES:
        if other != channel:
            np.testing.assert_allclose(
                run.residual(f"output.{other}:measured-forward"), 0.0, atol=1e-9, err_msg=other
            )


# ------------------------------------------------------------------------ case 2: input fault

INPUT_CASES = [
    ("voltage_left", 1.0, 15.0),  # the paper's case
    ("voltage_right", 1.0, 15.0),
    ("voltage_left", -1.0, 10.0),
    ("voltage_right", -0.5, 20.0),
    ("voltage_left", 2.0, 5.0),
]


@pytest.mark.parametrize(("channel", "magnitude", "onset"), INPUT_CASES)
def test_case2_input_fault_is_estimated_by_both_invsim_modules(channel, magnitude, onset):
    run = simulate([Fault("input", channel, magnitude, onset=onset)], duration=DURATION, seed=0)
    t = run.time
    fault = run.fault_signal()
    before = (t >= 1.0) & (t < onset)
    after = t >= onset + 0.5
    other = "voltage_right" if channel == "voltage_left" else "voltage_left"
    for module in MODULES:
        residual = run.residual(f"input.{channel}:{module}-measured")
        assert np.abs(residual[before]).max() < 0.01, module
        assert rms(residual[after] - fault[after]) < 0.01, module
        assert np.abs(run.residual(f"input.{other}:{module}-measured")[t >= 1.0]).max() < 0.01, (
            module
        )
        assert np.all(run.diagnostic(module, "converged")[t >= 1.0] == 1.0)


@pytest.mark.parametrize(("channel", "magnitude", "onset"), INPUT_CASES[:3])
def test_case2_output_residuals_show_the_dynamics_not_the_fault(channel, magnitude, onset):
    """The encoder residuals follow the motor's step response to the fault (python-control),
    not the fault's step shape; the IMU residuals change at the onset too."""
    run = simulate([Fault("input", channel, magnitude, onset=onset)], duration=DURATION, seed=0)
    t = run.time
    faulted, healthy = ((1, 2), (3, 4)) if channel == "voltage_left" else ((3, 4), (1, 2))
    expected = motor_speed_response(magnitude, onset, t)
    for motor in faulted:
        residual = run.residual(f"output.encoder_{motor}:measured-forward")
        np.testing.assert_allclose(residual, expected, atol=2e-4 * abs(magnitude))
        assert abs(residual[np.searchsorted(t, onset)]) < 0.1 * abs(magnitude)  # no jump
    for motor in healthy:
        np.testing.assert_allclose(
            run.residual(f"output.encoder_{motor}:measured-forward"), 0.0, atol=1e-12
        )
    for name in ("accel_x", "gyro_z"):
        residual = run.residual(f"output.{name}:measured-forward")
        assert np.all(residual[t < onset] == 0.0)
        assert np.abs(residual[t > onset]).max() > 1e-3


# ---------------------------------------------------------------------- case 3: process fault

PROCESS_CASES = [
    ("torque_left", 0.05, 15.0),  # the paper's case (its figure's scale)
    ("torque_right", 0.05, 15.0),
    ("torque_left", -0.05, 10.0),
    ("torque_right", -0.03, 20.0),
]


@pytest.mark.parametrize(("channel", "magnitude", "onset"), PROCESS_CASES)
def test_case3_process_fault_seen_by_imu_invsim_only(channel, magnitude, onset):
    run = simulate([Fault("process", channel, magnitude, onset=onset)], duration=DURATION, seed=0)
    t = run.time
    after = t >= onset + 1.0
    before = (t >= 1.0) & (t < onset)
    faulted, healthy = ((1, 2), (3, 4)) if channel == "torque_left" else ((3, 4), (1, 2))
    size = abs(magnitude)
    errors = {}
    for motor in faulted:
        residual = run.residual(f"process.torque_{motor}:{IMU}-forward")
        errors[motor] = rms(residual[after] - magnitude) / size
        assert errors[motor] < 0.05
    for motor in healthy:
        residual = run.residual(f"process.torque_{motor}:{IMU}-forward")
        errors[motor] = rms(residual[after]) / size
        assert errors[motor] < 0.02
    for motor in (1, 2, 3, 4):
        # Unloaded motors: the encoder-driven InvSim cannot see a torque fault (paper 5.3).
        residual = run.residual(f"process.torque_{motor}:{ENC}-forward")
        assert rms(residual[after]) / size < 0.01
        for module in MODULES:
            assert (
                np.abs(run.residual(f"process.torque_{motor}:{module}-forward")[before]).max()
                < 1e-6
            )
    print(
        channel, magnitude, "IMU relative RMS errors", {k: round(v, 4) for k, v in errors.items()}
    )


def test_case3_at_0p1_Nm_stays_finite_and_reports_convergence():
    run = simulate([Fault("process", "torque_left", 0.1, onset=15.0)], duration=DURATION, seed=0)
    assert np.all(np.isfinite(run.residuals))
    assert run.diagnostics.shape == (len(run.time), 2, 3)
    assert np.all(np.isfinite(run.diagnostics))
    for module in MODULES:
        converged = run.diagnostic(module, "converged")
        assert set(np.unique(converged)) <= {0.0, 1.0}
        iterations = run.diagnostic(module, "iterations")
        assert iterations.min() >= 1 and iterations.max() <= 12
        print(
            module,
            "steps not converged:",
            int((converged == 0).sum()),
            "max mismatch",
            float(run.diagnostic(module, "mismatch").max()),
        )
    after = run.time >= 16.0
    for motor in (1, 2):
        residual = run.residual(f"process.torque_{motor}:{IMU}-forward")
        assert rms(residual[after] - 0.1) / 0.1 < 0.05


def test_single_wheel_torque_fault_is_seen_as_a_side_total():
    """Both left motors get the same voltage, so the IMU InvSim splits a torque_1 fault over the
    side: the pair's residuals add up to the fault (why fault_classes merges them)."""
    run = simulate([Fault("process", "torque_1", 0.05, onset=15.0)], duration=DURATION)
    after = run.time >= 16.0
    first = run.residual(f"process.torque_1:{IMU}-forward")
    second = run.residual(f"process.torque_2:{IMU}-forward")
    np.testing.assert_array_equal(first, second)
    assert rms(first[after] + second[after] - 0.05) / 0.05 < 0.05


# -------------------------------------------------------------------------------- two faults


def test_two_faults_each_show_in_their_own_residuals():
    faults = [
        Fault("input", "voltage_right", 0.5, onset=10.0),
        Fault("output", "encoder_2", 1.0, onset=20.0),
    ]
    run = simulate(faults, duration=DURATION, seed=0)
    t = run.time
    voltage_fault, encoder_fault = run.fault_signal(0), run.fault_signal(1)
    settled = t >= 1.0
    for module in MODULES:
        right = run.residual(f"input.voltage_right:{module}-measured")
        assert np.abs(right[settled & (t < 10.0)]).max() < 0.01
        assert rms(right[t >= 10.5] - voltage_fault[t >= 10.5]) < 0.01
        # The encoder fault is on encoder_2, which neither module is driven by.
        assert np.abs(run.residual(f"input.voltage_left:{module}-measured")[settled]).max() < 0.01
        # (The IMU module integrates its motor states: 1e-12 V per step adds up to ~1e-7 rad/s.)
        np.testing.assert_allclose(
            run.residual(f"output.encoder_2:{module}-measured"),
            -encoder_fault,
            atol=1e-9 if module == ENC else 1e-6,
        )
    # The left motors are untouched by the right voltage: encoder_2's output residual is its fault.
    np.testing.assert_allclose(
        run.residual("output.encoder_2:measured-forward"), encoder_fault, atol=1e-9
    )
    np.testing.assert_allclose(run.residual("output.encoder_1:measured-forward"), 0.0, atol=1e-9)
    # The right encoders show the motor's response to the voltage fault.
    np.testing.assert_allclose(
        run.residual("output.encoder_3:measured-forward"),
        motor_speed_response(0.5, 10.0, t),
        atol=1e-4,
    )


# ------------------------------------------------------------------------------- determinism


def test_same_seed_is_bit_identical_and_seeds_differ_with_noise():
    fault = [Fault("input", "voltage_left", 1.0, onset=2.0)]
    noise = SensorNoise.realistic()
    first = simulate(fault, duration=4.0, seed=11, noise=noise)
    again = simulate(fault, duration=4.0, seed=11, noise=noise)
    other = simulate(fault, duration=4.0, seed=12, noise=noise)
    assert np.array_equal(first.residuals, again.residuals)
    assert np.array_equal(first.outputs, again.outputs)
    assert np.array_equal(first.diagnostics, again.diagnostics)
    assert not np.array_equal(first.outputs, other.outputs)
    assert not np.array_equal(first.residuals, other.residuals)
    # Without noise the seed has nothing to draw: runs are the same.
    exact = [simulate(fault, duration=4.0, seed=seed).residuals for seed in (0, 1)]
    assert np.array_equal(exact[0], exact[1])


def test_run_layout():
    run = simulate([Fault("output", "accel_x", 0.5, onset=1.0)], duration=2.0)
    assert (
        run.time.shape == (200,)
        and run.time[0] == pytest.approx(0.01)
        and run.time[-1] == pytest.approx(2.0)
    )
    assert run.residuals.shape == (200, len(run.names)) and run.residuals.dtype == np.float64
    assert isinstance(run.names, tuple)
    with pytest.raises(ValueError, match="no residual named"):
        run.residual("output.accel_x:measured-nothing")
