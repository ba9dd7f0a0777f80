"""ResidualSuite: streaming = chunked = simulate(); names; shapes; the derivative filter."""

from __future__ import annotations

import re

import control
import numpy as np
import pytest

from rover_fdir_env import Fault, SensorNoise, simulate_batch
from rover_fdir_env.invsim import IMU_MODULE
from rover_fdir_env.model import INPUT_NAMES, OUTPUT_NAMES, PROCESS_NAMES, STATE_NAMES
from rover_fdir_env.residuals import (
    VARIABLE_NAMES,
    ResidualSuite,
    SuiteConfig,
    derivative_filter_matrices,
    value_runs,
)
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.scenarios import Scenario
from rover_fdir_env.simulation import suite_config_for

STEPS = 400
FAULTS = (
    Fault("input", "voltage_left", 1.0, onset=1.5),
    Fault("output", "gyro_z", 0.05, onset=2.5),
)


def record(scenarios, steps=STEPS):
    rovers = RoverBatch(scenarios)
    initial_states, initial_outputs = rovers.states.copy(), rovers.measured_outputs.copy()
    measured = rovers.advance(steps)
    return initial_states, initial_outputs, measured


def fresh_suite(scenarios, initial_states, initial_outputs):
    suite = ResidualSuite(suite_config_for(scenarios[0]), n_envs=len(scenarios))
    suite.reset(initial_states, initial_outputs)
    return suite


@pytest.mark.parametrize("noisy", [False, True], ids=["exact-rates", "filtered-noisy"])
def test_streaming_equals_chunked_equals_simulate(noisy):
    noise = SensorNoise.realistic() if noisy else SensorNoise()
    scenarios = [Scenario(faults=FAULTS, duration=STEPS * 0.01, noise=noise, seed=5)]
    x0, y0, measured = record(scenarios)

    whole = fresh_suite(scenarios, x0, y0).advance(
        measured.inputs, measured.outputs, measured.rates
    )

    streaming = fresh_suite(scenarios, x0, y0)
    rows, diagnostics = [], []
    for k in range(STEPS):
        rows.append(
            streaming.step(measured.inputs[0, k], measured.outputs[0, k], measured.rates[0, k])
        )
        diagnostics.append(streaming.last_diagnostics[0].copy())
    rows = np.array(rows)
    assert rows.shape == (STEPS, streaming.n_residuals)
    np.testing.assert_array_equal(rows, whole.residuals[0])
    np.testing.assert_array_equal(np.array(diagnostics), whole.diagnostics[0])

    chunked = fresh_suite(scenarios, x0, y0)
    pieces, start = [], 0
    for size in (1, 7, 92, 150, 150):
        stop = start + size
        pieces.append(
            chunked.advance(
                measured.inputs[:, start:stop],
                measured.outputs[:, start:stop],
                measured.rates[:, start:stop],
            ).residuals
        )
        start = stop
    assert start == STEPS
    np.testing.assert_array_equal(np.concatenate(pieces, axis=1), whole.residuals)

    run = simulate_batch(scenarios)[0]
    np.testing.assert_array_equal(run.residuals, whole.residuals[0])
    assert run.names == streaming.names
    assert np.abs(whole.residuals).max() > 0.01  # the faults show: the comparison is not vacuous


def test_streaming_batch_of_envs_matches_each_env_alone():
    scenarios = [
        Scenario(faults=FAULTS, duration=3.0),
        Scenario(duration=3.0, seed=1),
        Scenario(faults=(Fault("process", "torque_right", 0.05, onset=1.0),), duration=3.0),
    ]
    x0, y0, measured = record(scenarios, 200)
    suite = fresh_suite(scenarios, x0, y0)
    rows = np.array(
        [
            suite.step(measured.inputs[:, k], measured.outputs[:, k], measured.rates[:, k])
            for k in range(200)
        ]
    )
    assert rows.shape == (200, 3, suite.n_residuals)
    for env, scenario in enumerate(scenarios):
        alone = fresh_suite([scenario], x0[env : env + 1], y0[env : env + 1])
        result = alone.advance(
            measured.inputs[env : env + 1],
            measured.outputs[env : env + 1],
            measured.rates[env : env + 1],
        )
        np.testing.assert_array_equal(rows[:, env], result.residuals[0])


NAME = re.compile(r"^(output|input|process|state)\.([a-z0-9_]+):([a-z_]+)-([a-z_]+)$")
GROUP_VARIABLES = {
    "output": OUTPUT_NAMES,
    "input": INPUT_NAMES,
    "process": PROCESS_NAMES,
    "state": STATE_NAMES,
}


def test_names_follow_the_pattern():
    suite = ResidualSuite()
    names = suite.names
    assert len(names) == len(set(names)) == suite.n_residuals
    estimators = set(suite.estimator_names)
    assert suite.estimator_names == (
        "measured",
        "forward",
        "invsim_imu",
        "invsim_encoder",
        "redundant",
    )
    for name in names:
        match = NAME.match(name)
        assert match, name
        group, variable, estimate, reference = match.groups()
        assert variable in GROUP_VARIABLES[group], name
        assert estimate in estimators and reference in estimators and estimate != reference, name
    for required in (
        "output.accel_x:measured-forward",
        "input.voltage_left:invsim_imu-measured",
        "input.voltage_left:invsim_encoder-measured",
        "process.torque_1:invsim_imu-forward",
        "process.torque_1:invsim_encoder-forward",
    ):
        assert required in names
    for channel in OUTPUT_NAMES:
        assert f"output.{channel}:measured-forward" in names
    # Identically-zero comparisons are left out.
    assert not any(n.startswith("input.") and n.endswith(":forward-measured") for n in names)
    assert suite.index("output.accel_x:measured-forward") == names.index(
        "output.accel_x:measured-forward"
    )
    with pytest.raises(ValueError, match="no residual named"):
        suite.index("output.accel_x:forward-measured")


def test_one_module_suite_has_no_cross_module_residuals():
    suite = ResidualSuite(SuiteConfig(modules=(IMU_MODULE,)))
    assert not any("invsim_encoder" in n for n in suite.names)
    assert "input.voltage_right:invsim_imu-measured" in suite.names


def test_residual_is_estimate_minus_reference():
    scenarios = [Scenario(faults=FAULTS, duration=3.0)]
    x0, y0, measured = record(scenarios, 300)
    suite = fresh_suite(scenarios, x0, y0)
    result = suite.advance(measured.inputs, measured.outputs, measured.rates, record_estimates=True)
    estimates = result.estimates[0]
    for name, (e, r, v) in zip(suite.names, suite.table, strict=True):
        group, variable, estimate, reference = NAME.match(name).groups()
        # "measured" may name the measurement through a filter (like-with-like comparisons).
        assert suite.record_names[e].startswith(estimate), name
        assert suite.record_names[r].startswith(reference), name
        assert v == VARIABLE_NAMES.index(variable), name
        np.testing.assert_array_equal(
            result.residuals[0, :, suite.index(name)],
            estimates[:, e, v] - estimates[:, r, v],
            err_msg=name,
        )
    # The measured estimator really holds the measurements and the commanded inputs.
    np.testing.assert_array_equal(estimates[:, 0, :16], measured.outputs[0])
    np.testing.assert_array_equal(estimates[:, 0, 16:18], measured.inputs[0])


@pytest.mark.parametrize("robust", [False, True])
def test_value_runs_cover_the_table_in_order(robust):
    """The kernel's runs, expanded, give each residual its estimate's and reference's entries of
    the flattened values and its fit column, row by row, with no run across ``fit_rows``."""
    suite = ResidualSuite(SuiteConfig.for_measurements(robust))
    table, fit_rows, columns = suite.table, suite._fit_rows, suite._fit_columns
    runs = value_runs(table, fit_rows, columns).astype(np.int64)
    rows = [(e + j, r + j, row + j, c + j) for e, r, row, n, c in runs for j in range(n)]
    assert [row for _, _, row, _ in rows] == list(range(len(table)))
    width = len(VARIABLE_NAMES)
    for estimate, reference, row, column in rows:
        assert estimate == table[row, 0] * width + table[row, 2]
        assert reference == table[row, 1] * width + table[row, 2]
        if row < fit_rows:
            assert column == columns[row]
    assert not any(row < fit_rows < row + n for _, _, row, n, _ in runs)
    assert (fit_rows > 0) == robust


def test_bad_shapes_raise():
    suite = ResidualSuite(n_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        suite.step(np.zeros((2, 2)), np.zeros((2, 16)), np.zeros((2, 16)))
    suite.reset(np.zeros(20), np.zeros(16))
    with pytest.raises(ValueError, match=r"inputs must be \(2, K, 2\)"):
        suite.advance(np.zeros((1, 5, 2)), np.zeros((1, 5, 16)), np.zeros((1, 5, 16)))
    with pytest.raises(ValueError, match="outputs"):
        suite.advance(np.zeros((2, 5, 2)), np.zeros((2, 5, 15)), np.zeros((2, 5, 15)))
    with pytest.raises(ValueError, match=r"inputs must be"):
        suite.advance(np.zeros((2, 5, 3)), np.zeros((2, 5, 16)), np.zeros((2, 5, 16)))
    with pytest.raises(ValueError):
        suite.step(np.zeros(2), np.zeros(16), np.zeros(16))  # one env's worth for two envs
    with pytest.raises(ValueError):
        suite.step(np.zeros((2, 2)), np.zeros((2, 17)), np.zeros((2, 17)))
    with pytest.raises(ValueError, match="needs measured rates"):
        suite.advance(np.zeros((2, 5, 2)), np.zeros((2, 5, 16)))
    with pytest.raises(ValueError, match="n_envs"):
        ResidualSuite(n_envs=0)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"derivatives": "spline"}, r"SuiteConfig\.derivatives.*exact, filter"),
        ({"filter_bandwidth": 0.0}, r"SuiteConfig\.filter_bandwidth"),
        ({"dt": -0.01}, r"SuiteConfig\.dt"),
        ({"modules": (IMU_MODULE, IMU_MODULE)}, r"distinct names"),
    ],
)
def test_suite_config_validation(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        SuiteConfig(**kwargs)


def test_derivative_filter_is_the_zoh_discretised_state_variable_filter():
    """Against python-control: w^2/(s+w)^2 (value) and w^2 s/(s+w)^2 (rate), ZOH at 10 ms."""
    w, dt = 40.0, 0.01
    ad, bd = derivative_filter_matrices(w, dt)
    continuous = control.ss(
        [[0.0, 1.0], [-w * w, -2.0 * w]], [[0.0], [w * w]], np.eye(2), np.zeros((2, 1))
    )
    discrete = control.c2d(continuous, dt, method="zoh")
    np.testing.assert_allclose(ad, discrete.A, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bd, discrete.B[:, 0], rtol=1e-12, atol=1e-14)
    tf = control.ss2tf(continuous)
    np.testing.assert_allclose(control.dcgain(tf[0, 0]), 1.0)  # value: unit gain
    # A constant input: the value settles on it and the rate on zero.
    x = np.zeros(2)
    for _ in range(100):
        x = ad @ x + bd * 2.5
    np.testing.assert_allclose(x, [2.5, 0.0], atol=1e-9)
