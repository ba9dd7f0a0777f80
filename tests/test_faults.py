"""Faults: every profile acts as faults.py documents it, in a closed-loop run.

The references are independent: the expected fault signal is written out here from the
documented table, the true outputs come from the true states through ``model.sensor_outputs``,
and the voltage that really reached the motors is recovered from the true motor currents (the
motor equations are affine in the voltage, so two probe RK4 steps invert one step exactly).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rover_fdir_env import model
from rover_fdir_env.faults import (
    FIRST_INPUT_SLOT,
    FIRST_TORQUE_SLOT,
    PROFILES,
    Fault,
    compile_faults,
    parse_fault,
    torque_fault_row,
)
from rover_fdir_env.integrators import rk4_step
from rover_fdir_env.model import OUTPUT_NAMES
from rover_fdir_env.parameters import RoverParameters
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.scenarios import Scenario

DT = 0.01
P = RoverParameters()
PVEC = P.to_vector()


def run(faults, duration=3.0):
    rovers = RoverBatch([Scenario(faults=tuple(faults), duration=duration)], dt=DT)
    initial = rovers.states[0].copy()
    measured = rovers.advance(int(round(duration / DT)))
    time = np.arange(1, measured.inputs.shape[1] + 1) * DT
    return time, initial, measured


def active(fault: Fault, t: np.ndarray) -> np.ndarray:
    end = math.inf if fault.duration is None else fault.onset + fault.duration
    on = (t >= fault.onset) & (t < end)
    if fault.profile == "intermittent":
        on &= np.mod(t - fault.onset, fault.period) < fault.duty_cycle * fault.period
    return on


def additive(fault: Fault, t: np.ndarray) -> np.ndarray:
    """The documented additive signal of step / ramp / intermittent faults."""
    on = active(fault, t)
    if fault.profile == "ramp":
        return np.where(
            on, fault.magnitude * np.minimum(1.0, (t - fault.onset) / fault.ramp_time), 0.0
        )
    return np.where(on, fault.magnitude, 0.0)


def true_outputs(states, torque_offset=None):
    return model.sensor_outputs(states, PVEC, torque_offset=torque_offset)


def applied_voltages(initial, states):
    """Voltages that reached the motors over each step, from motor 1 (left) and 4 (right)."""
    before = np.vstack([initial[None], states[:-1]])
    zero = rk4_step(before, np.zeros(2), PVEC, DT)
    one = rk4_step(before, np.ones(2), PVEC, DT)
    left = (states[:, model.CURRENT] - zero[:, model.CURRENT]) / (
        one[:, model.CURRENT] - zero[:, model.CURRENT]
    )
    right = (states[:, model.CURRENT + 3] - zero[:, model.CURRENT + 3]) / (
        one[:, model.CURRENT + 3] - zero[:, model.CURRENT + 3]
    )
    return np.stack([left, right], axis=1)


# ------------------------------------------------------------------------- output profiles

OUTPUT_CASES = [
    Fault("output", "accel_x", 0.5, onset=1.0, profile="step"),
    Fault("output", "encoder_2", -1.5, onset=0.5, profile="ramp", ramp_time=1.0, duration=2.0),
    Fault("output", "gyro_z", 0.2, onset=1.0, profile="intermittent", period=0.4, duty_cycle=0.25),
    Fault("output", "position_x", 0.0, onset=1.2, profile="stuck", duration=1.0),
    Fault("output", "yaw", 0.05, onset=0.8, profile="stuck"),
    Fault("output", "encoder_4", 0.25, onset=1.0, profile="gain", duration=1.5),
    Fault("output", "accel_z", -0.1, onset=0.3, profile="gain"),
]


@pytest.mark.parametrize("fault", OUTPUT_CASES, ids=lambda f: f"{f.channel}-{f.profile}")
def test_output_fault_profile(fault):
    time, _, measured = run([fault])
    truth = true_outputs(measured.true_states[0])
    measured_out = measured.outputs[0]
    channel = OUTPUT_NAMES.index(fault.channel)
    on = active(fault, time)
    assert on.any() and (~on).any()
    # Every other channel is exact.
    others = [c for c in range(model.N_OUTPUTS) if c != channel]
    np.testing.assert_array_equal(measured_out[:, others], truth[:, others])
    # Inactive samples (before onset, after the end, off-phase) are exact too.
    np.testing.assert_array_equal(measured_out[~on, channel], truth[~on, channel])
    got = measured_out[on, channel]
    if fault.profile in ("step", "ramp", "intermittent"):
        expected = truth[on, channel] + additive(fault, time)[on]
    elif fault.profile == "gain":
        expected = truth[on, channel] * (1.0 + fault.magnitude)
        assert np.abs(expected - truth[on, channel]).max() > 1e-3
    else:  # stuck: frozen at the true value of the first active sample, plus the magnitude
        first = np.flatnonzero(on)[0]
        expected = np.full(on.sum(), truth[first, channel] + fault.magnitude)
        assert np.ptp(truth[on, channel]) > 1e-3  # the truth itself moves meanwhile
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    if fault.duration is not None:
        assert time[on][-1] < fault.onset + fault.duration <= time[~on][-1]


def test_onset_is_the_first_sample_at_or_after_onset():
    fault = Fault("output", "encoder_1", 1.0, onset=1.0, duration=0.5)
    time, _, measured = run([fault])
    delta = measured.outputs[0, :, 12] - true_outputs(measured.true_states[0])[:, 12]
    changed = np.flatnonzero(delta != 0.0)
    assert time[changed[0]] == pytest.approx(1.0) and time[changed[-1]] == pytest.approx(1.49)
    assert changed.size == 50


# -------------------------------------------------------------------------- input profiles

INPUT_CASES = [
    Fault("input", "voltage_left", 1.0, onset=1.0),
    Fault("input", "voltage_right", -0.7, onset=0.5, profile="ramp", ramp_time=1.0, duration=1.8),
    Fault(
        "input", "voltage_left", 0.5, onset=0.5, profile="intermittent", period=0.6, duty_cycle=0.5
    ),
    Fault("input", "voltage_right", 0.0, onset=1.0, profile="stuck", duration=1.0),
    Fault("input", "voltage_left", -0.3, onset=1.0, profile="gain"),
]


@pytest.mark.parametrize("fault", INPUT_CASES, ids=lambda f: f"{f.channel}-{f.profile}")
def test_input_fault_profile(fault):
    time, initial, measured = run([fault])
    commanded = measured.inputs[0]
    applied = applied_voltages(initial, measured.true_states[0])
    side = 0 if fault.channel == "voltage_left" else 1
    # The command happens at t_k = k dt; the row's time is t_{k+1}.
    t_command = np.arange(len(time)) * DT
    on = active(fault, t_command)
    np.testing.assert_allclose(applied[:, 1 - side], commanded[:, 1 - side], atol=1e-9)
    np.testing.assert_allclose(applied[~on, side], commanded[~on, side], atol=1e-9)
    if fault.profile in ("step", "ramp", "intermittent"):
        expected = commanded[on, side] + additive(fault, t_command)[on]
    elif fault.profile == "gain":
        expected = commanded[on, side] * (1.0 + fault.magnitude)
    else:
        expected = np.full(on.sum(), commanded[np.flatnonzero(on)[0], side] + fault.magnitude)
        assert np.ptp(commanded[on, side]) > 1e-2
    np.testing.assert_allclose(applied[on, side], expected, atol=1e-9)


# ------------------------------------------------------------------------ process profiles


def slip(states):
    u, v = states[:, model.SURGE], states[:, model.SWAY]
    speed = np.hypot(u, v)
    return np.where(speed > 1e-6, u / np.maximum(speed, 1e-300), 1.0), np.where(
        speed > 1e-6, v / np.maximum(speed, 1e-300), 0.0
    )


@pytest.mark.parametrize(
    "fault",
    [
        Fault("process", "torque_left", 0.05, onset=1.0),
        Fault("process", "torque_3", -0.02, onset=0.5, profile="ramp", ramp_time=1.0),
        Fault("process", "torque_right", 0.03, onset=0.5, profile="intermittent", period=0.5),
        Fault("process", "torque_2", 0.4, onset=1.0, profile="gain", duration=1.0),
    ],
    ids=lambda f: f"{f.channel}-{f.profile}",
)
def test_process_fault_profile(fault):
    """Wheel torques change by the fault; the accelerometer feels exactly that extra force."""
    time, _, measured = run([fault])
    states = measured.true_states[0]
    cos_b, sin_b = slip(states)
    pairs = {"torque_left": (0, 1), "torque_right": (2, 3)}
    motors = pairs[fault.channel] if fault.channel in pairs else (int(fault.channel[-1]) - 1,)
    nominal = np.stack([model.motor_torque(i, PVEC) for i in states[:, model.CURRENT + motors[0]]])
    on = active(fault, time)
    if fault.profile == "gain":
        extra = np.where(on, fault.magnitude * nominal, 0.0) * len(motors)
    else:
        extra = additive(fault, time) * len(motors)
    delta = measured.outputs[0] - true_outputs(states)
    np.testing.assert_allclose(
        delta[:, model.ACCEL], extra * cos_b / (P.wheel_radius * P.mass), atol=1e-12
    )
    np.testing.assert_allclose(
        delta[:, model.ACCEL + 1], extra * sin_b / (P.wheel_radius * P.mass), atol=1e-12
    )
    assert np.abs(delta[on, model.ACCEL]).max() > 1e-3
    assert np.all(delta[~on, model.ACCEL] == 0.0)
    # Positions, rates and encoders are states: a torque fault changes them only through the body.
    np.testing.assert_array_equal(delta[:, :6], 0.0)
    np.testing.assert_array_equal(delta[:, model.GYRO :], 0.0)
    # Before the onset the run is the healthy one, bit for bit.
    healthy = run([])[2].outputs[0]
    np.testing.assert_array_equal(
        measured.outputs[0][time < fault.onset], healthy[time < fault.onset]
    )


def test_torque_left_expands_to_two_torques():
    fault = Fault("process", "torque_left", 0.05, onset=1.0)
    assert fault.slots() == (FIRST_TORQUE_SLOT, FIRST_TORQUE_SLOT + 1)
    table = compile_faults([fault, Fault("process", "torque_4", 0.01)])
    assert table.shape[0] == 3
    gain, offset = np.empty(4), np.empty(4)
    torque_fault_row(table, 2.0, gain, offset)
    np.testing.assert_array_equal(offset, [0.05, 0.05, 0.0, 0.01])
    np.testing.assert_array_equal(gain, 0.0)
    torque_fault_row(table, 0.5, gain, offset)
    np.testing.assert_array_equal(offset, [0.0, 0.0, 0.0, 0.01])
    # In a run the left pair pushes the nose right (until the heading loop reacts).
    time, _, faulty = run([fault])
    _, _, healthy = run([])
    later = (time > 1.0) & (time < 1.1)
    assert np.all(
        faulty.true_states[0, later, model.YAW_RATE] > healthy.true_states[0, later, model.YAW_RATE]
    )


# -------------------------------------------------------------------------- several at once


def test_several_faults_at_once():
    faults = [
        Fault("output", "accel_x", 0.3, onset=0.5),
        Fault("output", "encoder_2", 2.0, onset=1.0, profile="ramp", ramp_time=1.0),
        Fault("input", "voltage_right", 0.8, onset=1.5, duration=1.0),
        Fault("process", "torque_right", 0.02, onset=2.0),
    ]
    time, initial, measured = run(faults)
    states = measured.true_states[0]
    process = faults[3]
    torque_offset = np.zeros((len(time), 4))
    torque_offset[:, 2:] = additive(process, time)[:, None]
    truth = true_outputs(states, torque_offset=torque_offset)
    delta = measured.outputs[0] - truth
    np.testing.assert_allclose(delta[:, 6], additive(faults[0], time), atol=1e-12)
    np.testing.assert_allclose(delta[:, 13], additive(faults[1], time), atol=1e-12)
    others = [c for c in range(16) if c not in (6, 13)]
    np.testing.assert_allclose(delta[:, others], 0.0, atol=1e-12)
    applied = applied_voltages(initial, states)
    np.testing.assert_allclose(
        applied[:, 1] - measured.inputs[0, :, 1],
        additive(faults[2], np.arange(len(time)) * DT),
        atol=1e-9,
    )
    np.testing.assert_allclose(applied[:, 0], measured.inputs[0, :, 0], atol=1e-9)


def test_faults_on_one_slot_compose_in_order():
    gain = Fault("output", "encoder_1", 0.1, onset=1.0, profile="gain")
    step = Fault("output", "encoder_1", 0.5, onset=1.0)
    time, _, first = run([gain, step])
    _, _, second = run([step, gain])
    on = time >= 1.0
    w1 = true_outputs(first.true_states[0])[on, 12]
    w2 = true_outputs(second.true_states[0])[on, 12]
    np.testing.assert_allclose(first.outputs[0, on, 12], w1 * 1.1 + 0.5, rtol=1e-13)
    np.testing.assert_allclose(second.outputs[0, on, 12], (w2 + 0.5) * 1.1, rtol=1e-13)


def test_fault_value_follows_the_table():
    t = np.array([0.0, 0.99, 1.0, 1.5, 2.0, 3.0, 4.0, 10.0])
    assert np.array_equal(
        Fault("input", "voltage_left", 2.0, onset=1.0).value(t), [0, 0, 2, 2, 2, 2, 2, 2]
    )
    ramp = Fault(
        "input", "voltage_left", 2.0, onset=1.0, profile="ramp", ramp_time=2.0, duration=2.5
    )
    np.testing.assert_allclose(ramp.value(t), [0, 0, 0, 0.5, 1.0, 2.0, 0, 0])
    pulse = Fault(
        "output", "gyro_z", 1.0, onset=1.0, profile="intermittent", period=2.0, duty_cycle=0.25
    )
    np.testing.assert_array_equal(pulse.value(t), [0, 0, 1, 0, 0, 1, 0, 0])  # on 0.5 s of 2 s
    np.testing.assert_array_equal(pulse.value(np.array([1.49, 3.49, 3.5])), [1, 1, 0])
    assert Fault("input", "voltage_left", 1.0, duration=2.0).end == 2.0
    assert Fault("input", "voltage_left", 1.0).end == math.inf
    assert Fault("input", "voltage_right", 1.0).slots() == (FIRST_INPUT_SLOT + 1,)


# ---------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"location": "sensor"}, r"Fault\.location.*output, input, process"),
        ({"channel": "accel_w"}, r"Fault\.channel 'accel_w'.*allowed: position_x.*encoder_4"),
        (
            {"location": "input", "channel": "accel_x"},
            r"Fault\.channel.*allowed: voltage_left, voltage_right",
        ),
        (
            {"location": "process", "channel": "voltage_left"},
            r"Fault\.channel.*torque_1.*torque_left",
        ),
        ({"magnitude": math.nan}, r"Fault\.magnitude"),
        ({"magnitude": math.inf}, r"Fault\.magnitude"),
        ({"magnitude": -math.inf}, r"Fault\.magnitude"),
        ({"onset": -1.0}, r"Fault\.onset must be >= 0"),
        ({"onset": math.nan}, r"Fault\.onset"),
        ({"duration": -2.0}, r"Fault\.duration must be > 0"),
        ({"duration": 0.0}, r"Fault\.duration"),
        ({"profile": "square"}, r"Fault\.profile.*step, ramp, intermittent, stuck, gain"),
        (
            {"location": "process", "channel": "torque_1", "profile": "stuck"},
            r"Fault\.profile 'stuck' does not apply to process"
            r".*allowed: step, ramp, intermittent, gain",
        ),
        ({"duty_cycle": 1.5}, r"Fault\.duty_cycle"),
        ({"period": 0.0}, r"Fault\.period"),
        ({"ramp_time": -1.0}, r"Fault\.ramp_time"),
    ],
)
def test_bad_fault_raises_naming_field_and_allowed_values(kwargs, pattern):
    arguments = {
        "location": "output",
        "channel": "accel_x",
        "magnitude": 0.5,
        "onset": 1.0,
        **kwargs,
    }
    with pytest.raises(ValueError, match=pattern):
        Fault(**arguments)


def test_onset_past_the_end_of_the_run():
    with pytest.raises(
        ValueError, match=r"onset 30.0 s of input.voltage_left is past the end.*allowed"
    ):
        Scenario(faults=(Fault("input", "voltage_left", 1.0, onset=30.0),), duration=30.0)
    Scenario(faults=(Fault("input", "voltage_left", 1.0, onset=29.99),), duration=30.0)


def test_every_profile_is_documented():
    assert PROFILES == ("step", "ramp", "intermittent", "stuck", "gain")


# --------------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("input.voltage_left=1@15", Fault("input", "voltage_left", 1.0, onset=15.0)),
        ("output.accel_x=0.5@15", Fault("output", "accel_x", 0.5, onset=15.0)),
        ("process.torque_left=0.05@15", Fault("process", "torque_left", 0.05, onset=15.0)),
        (
            "output.encoder_3=-2.5e-1@0:ramp",
            Fault("output", "encoder_3", -0.25, onset=0.0, profile="ramp"),
        ),
        (
            "input.voltage_right=0@7.5:stuck",
            Fault("input", "voltage_right", 0.0, onset=7.5, profile="stuck"),
        ),
    ],
)
def test_parse_fault(text, expected):
    assert parse_fault(text) == expected


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("input.voltage_left=1", r"LOCATION\.CHANNEL=MAGNITUDE@ONSET"),
        ("voltage_left=1@15", r"LOCATION\.CHANNEL=MAGNITUDE@ONSET"),
        ("input.voltage_left=one@15", r"LOCATION\.CHANNEL=MAGNITUDE@ONSET"),
        ("input.voltage_left=1@soon", r"LOCATION\.CHANNEL=MAGNITUDE@ONSET"),
        ("input.voltage_middle=1@15", r"Fault\.channel 'voltage_middle'"),
        ("input.voltage_left=nan@15", r"Fault\.magnitude"),
        ("input.voltage_left=1@-3", r"Fault\.onset"),
        ("process.torque_1=1@3:stuck", r"Fault\.profile 'stuck'"),
    ],
)
def test_parse_fault_rejects(text, pattern):
    with pytest.raises(ValueError, match=pattern):
        parse_fault(text)
