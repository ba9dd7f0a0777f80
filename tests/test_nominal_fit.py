"""The nominal fit (``SuiteConfig.fit_nominal``), each claim against a reference outside it.

* the kernel's streaming fit against a batch least-squares fit written here in numpy, on the
  same measurements (block means, delay, ridge, the zeros until the fit is ready);
* a mismatched rover's residuals against the same rover with exact parameters, and unfitted;
* a fault within the delay, and long after it, against its own size;
* a block with a non-finite value against the fit without it;
* the rows that share a fit column (``fit_columns``) against each other with the fit off.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rover_fdir_env import Disturbance, Fault, SensorNoise, nominal_fit, simulate
from rover_fdir_env import residuals as residuals_module
from rover_fdir_env.filters import state_variable_filter
from rover_fdir_env.model import OUTPUT_NAMES
from rover_fdir_env.residuals import ResidualSuite, SuiteConfig, fit_columns
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.scenarios import Scenario
from rover_fdir_env.simulation import simulate_batch
from rover_fdir_env.timing import steps_in

FITTED = SuiteConfig.for_measurements(True)
UNFITTED = dataclasses.replace(FITTED, fit_nominal=False)
BODY_MISMATCH = {"mass": 0.05, "inertia_zz": -0.05, "friction_surge": 0.05, "torque_constant": 0.04}


def _operating_point(outputs: np.ndarray, initial: np.ndarray, config: SuiteConfig) -> np.ndarray:
    """The regressors of every step, from the order-2 filter run here over the raw outputs."""
    a, b = state_variable_filter(2, config.filter_bandwidth, config.dt)
    channels = [OUTPUT_NAMES.index(c) for c in ("encoder_1", "encoder_2", "encoder_3")]
    channels += [OUTPUT_NAMES.index(c) for c in ("encoder_4", "gyro_z", "yaw")]
    value = np.zeros((len(outputs), len(channels)))
    rate = np.zeros_like(value)
    for column, channel in enumerate(channels):
        state = np.array([initial[channel], 0.0])
        for k, sample in enumerate(outputs[:, channel]):
            state = a @ state + b * sample
            value[k, column], rate[k, column] = state
    left, right = value[:, :2].mean(1), value[:, 2:4].mean(1)
    return np.column_stack(
        [
            np.ones(len(outputs)),
            0.5 * (left + right) / nominal_fit.WHEEL_SPEED_SCALE,
            (left - right) / nominal_fit.WHEEL_SPEED_SCALE,
            rate[:, :4].mean(1) / nominal_fit.WHEEL_ACCELERATION_SCALE,
            value[:, 4] / nominal_fit.YAW_RATE_SCALE,
            rate[:, 4] / nominal_fit.YAW_ACCELERATION_SCALE,
            np.cos(value[:, 5]),
            np.sin(value[:, 5]),
        ]
    )


def _batch_fit(raw: np.ndarray, phi: np.ndarray, config: SuiteConfig) -> np.ndarray:
    """The fitted residuals by the module docstring, one normal-equation solve per step."""
    start = steps_in(config.identification_time, config.dt)
    block = steps_in(config.fit_block, config.dt)
    ring = nominal_fit.ring_length(config.fit_delay, config.fit_block)
    data = np.column_stack([phi, raw])[start:]
    means = data[: len(data) // block * block].reshape(-1, block, data.shape[1]).mean(1)
    out = np.zeros_like(raw)
    for step in range(start + 1, len(raw) + 1):  # ``step`` steps taken: residual row step - 1
        learnt = max(0, (step - start - 1) // block - ring)
        if learnt < nominal_fit.MIN_FIT_BLOCKS:
            continue
        x, y = means[:learnt, : phi.shape[1]], means[:learnt, phi.shape[1] :]
        ridge = (nominal_fit.PRIOR_RIDGE + nominal_fit.RIDGE * learnt) * np.diag(
            [0.0] + [1.0] * (phi.shape[1] - 1)
        )
        theta = np.linalg.solve(x.T @ x + ridge, x.T @ y)
        out[step - 1] = raw[step - 1] - phi[step - 1] @ theta
    return out


def test_streaming_fit_equals_a_batch_least_squares_fit():
    scenario = Scenario(noise=SensorNoise.realistic(), parameter_mismatch=BODY_MISMATCH, seed=4)
    rovers = RoverBatch([scenario])
    initial_states, initial_outputs = rovers.states.copy(), rovers.measured_outputs.copy()
    measured = rovers.advance(1200)  # 12 s: the fit learns 19 blocks
    residuals = {}
    for name, config in (("fitted", FITTED), ("raw", UNFITTED)):
        suite = ResidualSuite(config)
        suite.reset(initial_states, initial_outputs)
        residuals[name] = suite.advance(measured.inputs, measured.outputs).residuals[0]
    model_free = ("-redundant", "-early")  # the redundant estimator's and the noise levels
    rows = sum(not n.endswith(model_free) for n in suite.names)  # model-free residuals last
    assert all(n.endswith(model_free) for n in suite.names[rows:])
    phi = _operating_point(measured.outputs[0], initial_outputs[0], FITTED)
    expected = _batch_fit(residuals["raw"][:, :rows], phi, FITTED)
    np.testing.assert_allclose(residuals["fitted"][:, :rows], expected, rtol=1e-7, atol=1e-10)
    # Zeros until 1 s + 2.5 s delay + 2 blocks, then the fit; model-free residuals untouched.
    ready = steps_in(4.5) + 1
    assert not residuals["fitted"][: ready - 1, :rows].any()
    assert np.abs(residuals["fitted"][ready:, :rows]).max() > 0.0
    np.testing.assert_array_equal(residuals["fitted"][:, rows:], residuals["raw"][:, rows:])


def _late_spread(run, name: str) -> float:
    """Standard deviation of the residual's 1-s means after the fit is ready."""
    late = run.residual(name)[run.time > 5.0]
    return float(np.std(late[: len(late) // 100 * 100].reshape(-1, 100).mean(1)))


@pytest.mark.parametrize(
    "name",
    [
        "process.torque_1:invsim_imu-invsim_encoder",
        "input.voltage_left:invsim_imu-measured",
        "output.encoder_3:invsim_imu-measured",
    ],
)
def test_mismatched_rover_stays_near_the_exact_rovers_spread(name):
    """Body and torque-map mismatch, which the motor identification cannot see, widens the
    residual more than 3x against the same rover with exact parameters; the fit takes out more
    than half of the mismatched rover's spread."""
    noise = SensorNoise.realistic()
    spreads = {}
    for label, config in (("fitted", FITTED), ("unfitted", UNFITTED)):
        for mismatch in ("exact", "mismatched"):
            run = simulate(
                noise=noise,
                seed=7,
                parameter_mismatch=BODY_MISMATCH if mismatch == "mismatched" else None,
                suite_config=config,
            )
            spreads[label, mismatch] = _late_spread(run, name)
    assert spreads["unfitted", "mismatched"] > 3.0 * spreads["unfitted", "exact"]
    assert spreads["fitted", "mismatched"] < 0.5 * spreads["unfitted", "mismatched"]


def _mismatched_run(fault: Fault):
    """One noisy episode of the mismatched rover with ``fault``, under the fitted suite."""
    return simulate(
        [fault],
        noise=SensorNoise.realistic(),
        seed=7,
        parameter_mismatch=BODY_MISMATCH,
        suite_config=FITTED,
    )


def test_a_fault_within_the_delay_shows_at_its_size():
    """A 0.03 N m torque step on the left pair, under mismatch: the InvSim torque difference
    moves by the fault's size in the 2 s after onset, before the fit can learn it."""
    run = _mismatched_run(Fault("process", "torque_left", 0.03, onset=12.0))
    residual = run.residual("process.torque_1:invsim_imu-invsim_encoder")
    before = residual[(run.time > 10.0) & (run.time < 12.0)].mean()
    after = residual[(run.time > 12.5) & (run.time < 14.5)].mean()
    assert abs(after - before) == pytest.approx(0.03, rel=0.3)


def test_a_fault_older_than_the_delay_stays_at_its_size():
    """The fit stops learning at the change a 1 V input fault makes: 15 s after onset the input
    residual still reads the fault's size (a fit that went on learning absorbed 85 % of it within
    5 s, measured before the change test was added)."""
    run = _mismatched_run(Fault("input", "voltage_left", 1.0, onset=12.0))
    residual = run.residual("input.voltage_left:invsim_encoder-measured")
    before = residual[(run.time > 8.0) & (run.time < 12.0)].mean()
    for start in (13.0, 18.0, 23.0, 27.0):
        window = (run.time > start) & (run.time < start + 2.0)
        assert residual[window].mean() - before == pytest.approx(1.0, abs=0.05), start


def _close_blocks(blocks: np.ndarray, n_columns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feed blocks of one step ``(phi, r)`` through the change test and the fit, ring 2:
    ``(record, normal, cross)``."""
    p, ring = nominal_fit.N_REGRESSORS, 2
    pending = np.zeros((ring + 1, p + n_columns))
    normal, cross = np.zeros((p, p + 1)), np.zeros((p, n_columns))
    record, weights = np.zeros(nominal_fit.N_RECORD_FIELDS + n_columns), np.zeros(p)
    for closed, block in enumerate(blocks):
        pending[ring] = block
        nominal_fit.close_block_row(pending, normal, cross, record, weights, closed, 1)
    return record, normal, cross


def test_a_non_finite_block_is_not_learnt():
    width = nominal_fit.N_REGRESSORS + 2
    rng = np.random.default_rng(0)
    blocks = rng.normal(size=(6, width))
    blocks[:, 0] = 1.0
    blocks[3, -1] = np.nan

    _, normal, cross = _close_blocks(blocks, 2)  # blocks 0..3 learnt, 3 holds the NaN
    gram = nominal_fit.gram_matrix(normal)
    kept = blocks[[0, 1, 2]]
    p = nominal_fit.N_REGRESSORS
    np.testing.assert_allclose(gram, kept[:, :p].T @ kept[:, :p])
    np.testing.assert_allclose(cross, kept[:, :p].T @ kept[:, p:])


def test_fit_needs_the_derivative_filter():
    with pytest.raises(ValueError, match="fit_nominal needs derivatives='filter'"):
        SuiteConfig(fit_nominal=True)
    with pytest.raises(ValueError, match="fit_delay must be a positive number"):
        dataclasses.replace(FITTED, fit_delay=0.0)


@pytest.mark.parametrize(
    "fault",
    [
        Fault("process", "torque_1", 0.04, onset=8.0),  # one motor of the left pair
        Fault("output", "encoder_2", 0.5, onset=8.0, profile="ramp", ramp_time=4.0),
        Fault("input", "voltage_right", -1.0, onset=8.0),
        Fault("output", "gyro_z", 0.02, onset=8.0),
    ],
)
def test_rows_sharing_a_fit_column_are_equal_with_the_fit_off(fault):
    """The claim ``fit_columns`` rests on, checked on the raw residuals: rows it puts in one
    column are bit-identical under noise, mismatch, a varying load and a fault, so the shared fit
    changes no fitted value."""
    scenario = Scenario(
        faults=(fault,),
        noise=SensorNoise.realistic(),
        parameter_mismatch=BODY_MISMATCH,
        disturbance=Disturbance(world_force=(0.3, -0.2), yaw_moment=0.02, variation=0.5),
        seed=7,
        duration=15.0,
    )
    (run,) = simulate_batch([scenario], UNFITTED)
    suite = ResidualSuite(FITTED)
    columns, gathers = fit_columns(suite.table, len(FITTED.modules), suite._fit_rows)
    assert (~gathers).sum() == 18  # torque and current twins, plane-locked InvSim outputs
    first_of = {column: row for row, column in reversed(list(enumerate(columns)))}
    for row, column in enumerate(columns):
        twin = first_of[column]
        assert suite.names[row] == run.names[row]
        np.testing.assert_array_equal(
            run.residuals[:, row], run.residuals[:, twin], err_msg=suite.names[row]
        )


def test_shared_fit_columns_change_no_fitted_value(monkeypatch):
    """The fitted residuals with the shared columns against a fit that holds one column per
    row, bit for bit, on noisy runs whose fits freeze at a fault (the torque fault on one motor
    of a twin pair)."""
    scenarios = [
        Scenario(
            faults=faults,
            noise=SensorNoise.realistic(),
            parameter_mismatch=BODY_MISMATCH,
            disturbance=Disturbance(world_force=(0.3, -0.2), variation=0.5),
            seed=seed,
            duration=20.0,
        )
        for seed, faults in enumerate(
            [
                (),
                (Fault("process", "torque_2", 0.04, onset=9.0),),
                (Fault("input", "voltage_left", 1.0, onset=9.0),),
            ]
        )
    ]
    shared = simulate_batch(scenarios, FITTED)

    def one_column_per_row(table, n_modules, fit_rows):
        return np.arange(fit_rows), np.ones(fit_rows, dtype=np.bool_)

    monkeypatch.setattr(residuals_module, "fit_columns", one_column_per_row)
    residuals_module._cached_fit_layout.cache_clear()
    try:
        assert ResidualSuite(FITTED).fit_cross.shape[2] == 78  # the unshared layout
        unshared = simulate_batch(scenarios, FITTED)
    finally:
        monkeypatch.undo()
        residuals_module._cached_fit_layout.cache_clear()
    assert ResidualSuite(FITTED).fit_cross.shape[2] == 60
    for a, b in zip(shared, unshared, strict=True):
        np.testing.assert_array_equal(a.residuals, b.residuals)


@pytest.mark.parametrize(
    ("index", "value", "what"),
    [(16 + 1, 0.5, "motor 2 turning, motor 1 not"), (3, 0.05, "rolled"), (10, 0.1, "pitching")],
)
def test_reset_refuses_a_start_the_shared_columns_cannot_hold(index, value, what):
    """A start that would make shared rows differ (fit_columns): twin motors apart, or a body
    off the level, whose pitch rate and height then take up each model's own yaw rate."""
    state = np.zeros((1, 20))
    state[0, index] = value
    with pytest.raises(ValueError, match="must be level .* same current and speed"):
        ResidualSuite(FITTED).reset(state, np.zeros((1, 16)))
    ResidualSuite(UNFITTED).reset(state, np.zeros((1, 16)))  # no shared columns: allowed


def test_the_change_test_names_the_block_and_the_residual_that_moved():
    """Two residuals that follow the operating point exactly plus noise; a jump in the second
    at block 40, 20 times the typical deviation of the blocks before it from the fit (early
    blocks, fitted on few, deviate by about 0.7), stops the fit there, and the record says
    so."""
    rng = np.random.default_rng(3)
    n_blocks, p = 50, nominal_fit.N_REGRESSORS
    phi = np.column_stack([np.ones(n_blocks), rng.normal(size=(n_blocks, p - 1))])
    residuals = phi @ rng.normal(size=(p, 2)) + 0.01 * rng.normal(size=(n_blocks, 2))
    steady, _, _ = _close_blocks(np.column_stack([phi, residuals]), 2)
    assert steady[nominal_fit.FROZEN] == 0.0
    scale = np.sqrt(steady[nominal_fit.N_RECORD_FIELDS + 1] / steady[nominal_fit.SCORED])
    assert 0.1 < scale < 2.0
    residuals[40:, 1] += 20.0 * scale
    record, _, _ = _close_blocks(np.column_stack([phi, residuals]), 2)
    assert record[nominal_fit.FROZEN] == 1.0
    assert record[nominal_fit.CHANGE_BLOCK] == 40
    assert record[nominal_fit.CHANGE_COLUMN] == 1


def test_a_run_reports_where_its_fault_stopped_the_fit():
    """A 1 V input fault at 12 s stops the fit at the block that starts at its onset, in a
    residual the fault structurally moves; the paper's suite has no fit to stop."""
    from classifiers.signatures import structural_signature

    run = simulate(
        [Fault("input", "voltage_left", 1.0, onset=12.0)],
        noise=SensorNoise.realistic(),
        seed=9,
        parameter_mismatch=BODY_MISMATCH,
        suite_config=FITTED,
    )
    assert run.fit_change is not None
    assert run.fit_change.time == pytest.approx(12.0)
    signature = structural_signature([run.fit_change.residual], FITTED.modules)
    assert signature.column("input.voltage_left")[0] == 1
    assert simulate(duration=5.0).fit_change is None
