"""The robust suite's mechanisms, each against a reference outside the suite.

* motor identification against the closed-form coefficients of the *true* (mismatched) rover;
* the redundant estimator against the kinematic identities it relies on (zero for any mass,
  friction or load) and against the size of the faults it must show;
* the order-3 state-variable filter against python-control's ZOH discretisation;
* like-with-like comparisons against the raw-measurement ones they replace.
"""

from __future__ import annotations

from dataclasses import replace

import control
import numpy as np
import pytest

from rover_fdir_env import Disturbance, Fault, SensorNoise, simulate
from rover_fdir_env.filters import state_variable_filter
from rover_fdir_env.identification import motor_coefficients_row
from rover_fdir_env.model import sensor_outputs
from rover_fdir_env.parameters import RoverParameters
from rover_fdir_env.residuals import ResidualSuite, SuiteConfig
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.scenarios import SamplerConfig, Scenario, ScenarioSampler
from rover_fdir_env.sensor_noise_level import NOISE_CHANNELS
from rover_fdir_env.simulation import simulate_batch

MISMATCH = {
    "resistance": 0.05,
    "back_emf_constant": -0.04,
    "torque_constant": 0.03,
    "viscous_friction": -0.05,
    "mass": 0.05,
    "friction_surge": -0.05,
    "inertia_zz": 0.05,
}
LOAD = Disturbance(world_force=(0.4, -0.3), yaw_moment=0.02, variation=0.3, variation_period=7.0)
ROBUST = SuiteConfig.for_measurements(True)
ROBUST_EXACT = SuiteConfig(
    derivatives="filter", compare_filtered=True, identify_motors=True, open_loop_pose=False
)


def coefficients(parameters: RoverParameters) -> np.ndarray:
    out = np.zeros(3)
    motor_coefficients_row(parameters.to_vector(), out)
    return out


@pytest.fixture(scope="module")
def mismatched_runs():
    """The same mismatched, loaded, noisy episode under the robust suite and the paper's."""
    kwargs = dict(noise=SensorNoise.realistic(), parameter_mismatch=MISMATCH, seed=3)
    robust = simulate(suite_config=ROBUST, **kwargs)
    paper = simulate(suite_config=SuiteConfig(derivatives="filter"), **kwargs)
    return robust, paper


def test_state_variable_filter_matches_python_control():
    w, dt = 10.0, 0.01
    a, b = state_variable_filter(3, w, dt)
    continuous = control.ss(
        [[0, 1, 0], [0, 0, 1], [-(w**3), -3 * w**2, -3 * w]],
        [[0], [0], [w**3]],
        np.eye(3),
        np.zeros((3, 1)),
    )
    discrete = control.c2d(continuous, dt, method="zoh")
    np.testing.assert_allclose(a, discrete.A, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(b, discrete.B[:, 0], rtol=1e-10, atol=1e-12)
    # State k is the filtered k-th derivative: a ramp input gives value ~ ramp, rate 1, accel 0.
    x = np.zeros(3)
    for k in range(2000):
        x = a @ x + b * (k * dt)
    np.testing.assert_allclose(x[1], 1.0, atol=1e-6)
    assert abs(x[2]) < w * dt  # the held (staircase) input's half-step, not a real curvature


def test_motor_identification_finds_the_true_rover():
    """The identified steady gain a0 is the true rover's, not the datasheet's."""
    scenario = Scenario(noise=SensorNoise.realistic(), parameter_mismatch=MISMATCH, seed=3)
    rovers = RoverBatch([scenario])
    suite = ResidualSuite(ROBUST)
    suite.reset(rovers.states, rovers.measured_outputs)
    measured = rovers.advance(200)
    suite.advance(measured.inputs, measured.outputs, measured.rates)
    nominal, truth = coefficients(RoverParameters()), coefficients(scenario.true_parameters)
    assert abs(truth[0] / nominal[0] - 1.0) > 0.02  # the mismatch is there to be found
    assert suite.identified_coefficients[0, 0] == pytest.approx(truth[0], rel=5e-3)
    # The nominal model every estimator runs on now has the true steady gain.
    written = RoverParameters.from_vector(suite.parameters[0])
    assert coefficients(written)[0] == pytest.approx(truth[0], rel=5e-3)
    # A fresh episode starts from the datasheet again.
    suite.reset(rovers.states, rovers.measured_outputs)
    np.testing.assert_array_equal(suite.parameters[0], RoverParameters().to_vector())


def test_identified_forward_encoder_residual_stays_at_noise_level(mismatched_runs):
    robust, paper = mismatched_runs
    name = "output.encoder_1:measured-forward"
    late = robust.time > 2.0
    robust_spread = np.ptp(np.convolve(robust.residual(name)[late], np.ones(100) / 100, "valid"))
    paper_spread = np.ptp(np.convolve(paper.residual(name)[late], np.ones(100) / 100, "valid"))
    assert paper_spread > 2 * robust_spread


def test_redundant_residuals_ignore_mismatch_and_loads():
    """Kinematic identities: exact sensors, any mass, friction or load, the residual is ~0."""
    run = simulate(parameter_mismatch=MISMATCH, disturbance=LOAD, suite_config=ROBUST_EXACT)
    late = run.time > 1.0
    limits = {
        "accel_x": 0.02,  # m/s^2: rotation of filtered quantities at turns
        "accel_y": 0.02,
        "gyro_z": 1e-4,  # rad/s
        "yaw": 1e-4,  # rad
        "position_x": 3e-4,  # m: the tracker's lag on jerk, below the 0.5 mm jump gate
        "position_y": 3e-4,
        "encoder_1": 0.0,
        "encoder_4": 0.0,
    }
    for channel, limit in limits.items():
        residual = run.residual(f"output.{channel}:measured-redundant")[late]
        assert np.abs(residual).max() <= limit, channel


@pytest.mark.parametrize(
    ("channel", "magnitude", "window"),
    [
        ("accel_x", 0.1, 0.02),
        ("gyro_z", 0.005, 1e-3),
        ("yaw", 0.005, 1.5e-3),
        ("position_x", 0.003, 3e-4),
        ("position_y", 0.003, 3e-4),
        ("encoder_2", 0.1, 0.03),
    ],
)
def test_redundant_residual_shows_a_sensor_step_at_its_size(channel, magnitude, window):
    """A step sensor fault appears in its redundant residual at the fault's size, noise on."""
    fault = Fault("output", channel, magnitude, onset=12.0)
    run = simulate([fault], noise=SensorNoise.realistic(), seed=5, suite_config=ROBUST)
    residual = run.residual(f"output.{channel}:measured-redundant")
    before = residual[(run.time > 8.0) & (run.time < 12.0)].mean()
    after = residual[(run.time > 12.5) & (run.time < 14.5)].mean()
    assert after - before == pytest.approx(magnitude, abs=window + 0.3 * magnitude)


def test_position_jump_stays_for_the_rest_of_the_episode():
    fault = Fault("output", "position_y", 0.004, onset=8.0)
    run = simulate([fault], noise=SensorNoise.realistic(), seed=2, suite_config=ROBUST)
    residual = run.residual("output.position_y:measured-redundant")
    np.testing.assert_allclose(residual[run.time > 8.1], 0.004, atol=1.5e-3)
    assert np.abs(residual[(run.time > 1.0) & (run.time < 8.0)]).max() < 1.5e-3


def test_like_with_like_removes_the_turn_spike():
    """Exact sensors through the derivative filter: InvSim trails the raw signal at every turn,
    not the filtered one it was driven by."""
    raw = simulate(suite_config=SuiteConfig(derivatives="filter"))
    like = simulate(suite_config=SuiteConfig(derivatives="filter", compare_filtered=True))
    name = "output.encoder_2:invsim_encoder-measured"
    late = raw.time > 1.0
    assert np.abs(raw.residual(name)[late]).max() > 0.1
    assert np.abs(like.residual(name)[late]).max() < 0.1 * np.abs(raw.residual(name)[late]).max()


def test_robust_suite_drops_only_the_open_loop_pose():
    paper, robust = ResidualSuite(SuiteConfig()).names, ResidualSuite(ROBUST).names
    dropped = set(paper) - set(robust)
    added = set(robust) - set(paper)  # the sensor noise levels, nothing else
    assert added == {f"noise.{c}:measured-early" for c in NOISE_CHANNELS}
    assert dropped == {
        f"output.{c}:{e}"
        for c in ("position_x", "position_y", "yaw")
        for e in ("measured-forward", "invsim_encoder-measured")
    }


def test_the_open_loop_yaw_rate_option_drops_only_its_two_residuals():
    robust = ResidualSuite(ROBUST).names
    without = ResidualSuite(replace(ROBUST, open_loop_yaw_rate=False)).names
    assert set(robust) - set(without) == {
        "output.gyro_z:measured-forward",
        "output.gyro_z:invsim_encoder-measured",
    }
    assert set(without) < set(robust)
    assert "output.gyro_z:invsim_imu-measured" in without  # a gyro_z fault still shows
    assert "output.gyro_z:measured-redundant" in without


def test_window_mean_std_matches_the_simulated_sensor_error():
    """The closed form against what the sensors of noisy simulated runs actually read: the
    measurement less the model's noise-free reading of the true state, as a 2-s mean less the
    1.0-2.5 s level (the robust-residuals measurement's windows)."""
    config = SamplerConfig(
        no_fault_probability=1.0, noise_level=1.0, mismatch_level=0.0, disturbance_probability=0.0
    )
    sampler = ScenarioSampler(config)
    scenarios = [sampler.sample(seed) for seed in range(32)]
    windows = []
    for scenario, run in zip(scenarios, simulate_batch(scenarios), strict=True):
        error = run.outputs - sensor_outputs(run.true_states, scenario.true_parameters.to_vector())
        level = error[100:250].mean(0)
        windows += [error[a : a + 200].mean(0) - level for a in range(300, len(error) - 200, 200)]
    measured = np.std(windows, axis=0)
    predicted = SensorNoise.realistic().window_mean_std(200, 150)
    quantised = SensorNoise.realistic().quantum_vector() > 0.0
    white = ~quantised & (predicted > 0.0)
    np.testing.assert_allclose(measured[white], predicted[white], rtol=0.2)
    ratio = measured[quantised] / predicted[quantised]
    assert np.all((ratio >= 0.95) & (ratio <= 1.5))  # a lower bound there, not a loose one
    with pytest.raises(ValueError, match="window_steps must be an integer >= 1"):
        SensorNoise.realistic().window_mean_std(0, 150)
