"""The sensors' noise levels (``rover_fdir_env.sensor_noise_level``) against the noise they were
drawn with, the exponential mean's closed-form decay, and the faults that must move them."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from rover_fdir_env import Fault, SensorNoise, simulate
from rover_fdir_env.model import OUTPUT_NAMES
from rover_fdir_env.residuals import ResidualSuite, SuiteConfig
from rover_fdir_env.sensor_noise_level import (
    N_FIELDS,
    NOISE_CHANNELS,
    NOISE_TIME_CONSTANT,
    REFERENCE_TIME,
    noise_levels_row,
    reset_noise_levels,
)

DT = 0.01
REFERENCE_STEPS = round(REFERENCE_TIME / DT)
ROBUST = SuiteConfig.for_measurements(True)
REALISTIC = SensorNoise.realistic()


def run_levels(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kernel over ``(T, 16)`` readings: running and early levels ``(T, 16)`` each."""
    states = np.zeros((1, len(NOISE_CHANNELS), N_FIELDS))
    reset_noise_levels(states, samples[:1])
    running = np.full(samples.shape, np.nan)
    early = np.full(samples.shape, np.nan)
    for step in range(1, len(samples)):  # sample 0 is the reading at rest the reset saw
        noise_levels_row(
            states[0],
            samples[step],
            step - 1,
            DT / NOISE_TIME_CONSTANT,
            REFERENCE_STEPS,
            running[step],
            early[step],
        )
    return running, early


def smooth_signal_with_noise(sigma: np.ndarray, steps: int, seed: int) -> np.ndarray:
    """Slow manoeuvres (a quadratic drift and a 0.2 Hz swing) plus white noise ``sigma``."""
    t = np.arange(steps)[:, None] * DT
    phase = np.arange(len(OUTPUT_NAMES))
    truth = 0.3 * t + 0.02 * t**2 + 0.5 * np.sin(2 * np.pi * 0.2 * t + phase)
    return truth + sigma * np.random.default_rng(seed).standard_normal((steps, len(OUTPUT_NAMES)))


def test_levels_read_the_drawn_noise_through_a_smooth_signal() -> None:
    sigma = np.linspace(1e-4, 0.05, len(OUTPUT_NAMES))
    samples = smooth_signal_with_noise(sigma, 3000, seed=0)
    running, early = run_levels(samples)
    watched = [OUTPUT_NAMES.index(c) for c in NOISE_CHANNELS]
    # The early level: a mean of 98 squared differences, each white noise's variance 20 sigma^2.
    np.testing.assert_allclose(early[-1, watched], sigma[watched], rtol=0.2)
    np.testing.assert_array_equal(early[REFERENCE_STEPS + 5, watched], early[-1, watched])
    # The running level over the run, against the same sigma.
    mean_variance = np.mean(running[500:, watched] ** 2, axis=0)  # an unbiased mean of d^2 / 20
    np.testing.assert_allclose(np.sqrt(mean_variance), sigma[watched], rtol=0.05)
    for output in watched:  # step by step as the numpy reference (a large signal cancels to 1e-10)
        expected_running, expected_early = reference_levels(samples[:, output])
        np.testing.assert_allclose(running[1:, output], expected_running[1:], rtol=1e-8)
        np.testing.assert_allclose(early[1:, output], expected_early[1:], rtol=1e-8)
    unwatched = [k for k in range(len(OUTPUT_NAMES)) if k not in watched]
    assert np.isnan(running[:, unwatched]).all()  # no level where none is watched


def test_a_frozen_reading_loses_its_level_as_the_exponential_mean_decays() -> None:
    sigma = np.full(len(OUTPUT_NAMES), 0.03)
    samples = smooth_signal_with_noise(sigma, 1000, seed=1)
    freeze = 600
    samples[freeze:] = samples[freeze]
    running, early = run_levels(samples)
    # Three more differences still hold the last live samples, then every difference is 0 and
    # the variance decays by (1 - dt / tau) a step.
    decay = 1.0 - DT / NOISE_TIME_CONSTANT
    start = freeze + 3
    for step in (start + 10, start + 100, start + 300):
        expected = running[start] * math.sqrt(decay ** (step - start))
        np.testing.assert_allclose(running[step], expected, rtol=1e-9)
    assert running[start + 200, 0] < 0.15 * early[-1, 0]  # 2 s after: below 15 % of the level


def reference_levels(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The module docstring's levels of one channel's samples ``x`` ``(T,)`` (``x[0]`` the
    reading at rest), written out with numpy: third differences of four finite samples in a
    row, their expanding-then-exponential mean, and the plain mean over the first second."""
    running, early = np.zeros(len(x)), np.zeros(len(x))
    level, taken, early_sum, early_count = 0.0, 0, 0.0, 0
    for k in range(1, len(x)):
        window = x[k - 3 : k + 1] if k >= 3 else np.array([np.nan])
        if np.isfinite(window).all():
            variance = float(np.dot(window, [-1.0, 3.0, -3.0, 1.0]) ** 2) / 20.0
            taken += 1
            level += max(DT / NOISE_TIME_CONSTANT, 1.0 / taken) * (variance - level)
            if k <= REFERENCE_STEPS:  # the reading at 1.00 s still counts
                early_sum, early_count = early_sum + variance, early_count + 1
        running[k] = math.sqrt(level)
        early[k] = math.sqrt(early_sum / early_count) if early_count else 0.0
    return running, early


def test_a_non_finite_reading_is_skipped_and_no_difference_spans_the_gap() -> None:
    """Across a missing sample the signal moves several sigma a step, which a difference
    spanning the gap would read as noise: the kernel takes none, as the reference says."""
    sigma = np.full(len(OUTPUT_NAMES), 1e-3)
    samples = smooth_signal_with_noise(sigma, 800, seed=2)
    samples[400] = np.nan
    samples[50] = np.inf  # one within the early stretch too
    running, early = run_levels(samples)
    for channel in NOISE_CHANNELS:
        output = OUTPUT_NAMES.index(channel)
        expected_running, expected_early = reference_levels(samples[:, output])
        np.testing.assert_allclose(running[1:, output], expected_running[1:], rtol=1e-8)
        np.testing.assert_allclose(early[1:, output], expected_early[1:], rtol=1e-8)
    spanning = samples[401] - 3 * samples[399] + 3 * samples[398] - samples[397]
    assert np.median(np.abs(spanning)) > 5 * sigma[0]  # what the skipped differences would read


@pytest.fixture(scope="module")
def stuck_and_healthy():
    """One noisy episode with accel_x stuck at 12 s, and the same episode without the fault."""
    fault = Fault("output", "accel_x", 0.0, onset=12.0, profile="stuck")
    kwargs = dict(noise=REALISTIC, suite_config=ROBUST, seed=4)
    return simulate([fault], **kwargs), simulate(**kwargs)


def test_stuck_sensor_shows_in_its_own_level_only(stuck_and_healthy) -> None:
    stuck, healthy = stuck_and_healthy
    after = (stuck.time > 13.0) & (stuck.time < 15.0)
    before = (stuck.time > 2.0) & (stuck.time < 12.0)
    name = "noise.accel_x:measured-early"
    sigma = REALISTIC.accel_std  # what the sensor was drawn with, not what the suite found
    assert stuck.residual(name)[after].mean() < -0.8 * sigma
    assert np.abs(healthy.residual(name)[after].mean()) < 0.3 * sigma
    np.testing.assert_array_equal(stuck.residual(name)[before], healthy.residual(name)[before])
    for channel in NOISE_CHANNELS:
        if channel != "accel_x":
            other = f"noise.{channel}:measured-early"
            np.testing.assert_array_equal(stuck.residual(other), healthy.residual(other))


def test_a_gain_fault_scales_the_level() -> None:
    """The gain scales the noise with the reading: the level rises by the gain times sigma."""
    fault = Fault("output", "gyro_z", 0.5, onset=10.0, profile="gain")
    kwargs = dict(noise=REALISTIC, suite_config=ROBUST, seed=6)
    faulty, healthy = simulate([fault], **kwargs), simulate(**kwargs)
    after = (faulty.time > 12.0) & (faulty.time < 20.0)
    name = "noise.gyro_z:measured-early"
    rise = (faulty.residual(name) - healthy.residual(name))[after].mean()
    assert rise == pytest.approx(0.5 * REALISTIC.gyro_std, rel=0.2)


def test_only_the_noisy_suite_watches_noise_and_its_other_residuals_keep_their_places(
    stuck_and_healthy,
) -> None:
    assert not [n for n in ResidualSuite(SuiteConfig()).names if n.startswith("noise.")]
    without = ResidualSuite(replace(ROBUST, noise_levels=False)).names
    noise_names = tuple(f"noise.{c}:measured-early" for c in NOISE_CHANNELS)
    assert ResidualSuite(ROBUST).names == without + noise_names
    # Model-free, so not regressed: the nominal fit's residuals read 0 until it is ready (4.5 s).
    _, healthy = stuck_and_healthy
    early = (healthy.time > 1.5) & (healthy.time < 4.0)
    assert (healthy.residual("output.encoder_1:measured-forward")[early] == 0.0).all()
    assert (healthy.residual("noise.accel_x:measured-early")[early] != 0.0).all()


def test_recorded_levels_are_what_the_residual_subtracts(stuck_and_healthy) -> None:
    """With ``record_estimates`` the two levels are rows of the record, and each noise residual
    is the running level minus the early one (the grammar's estimate minus reference)."""
    run = simulate(noise=REALISTIC, suite_config=ROBUST, seed=4, record_estimates=True)
    running = run.estimator_names.index("measured_noise_level")
    early = run.estimator_names.index("early_noise_level")
    for channel in NOISE_CHANNELS:
        variable = OUTPUT_NAMES.index(channel)
        np.testing.assert_array_equal(
            run.residual(f"noise.{channel}:measured-early"),
            run.estimates[:, running, variable] - run.estimates[:, early, variable],
        )
    _, healthy = stuck_and_healthy  # the same episode without recording
    np.testing.assert_array_equal(run.residuals, healthy.residuals)
