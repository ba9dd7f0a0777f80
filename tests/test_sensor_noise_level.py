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


def run_levels(samples: np.ndarray) -> np.ndarray:
    """The kernel over ``(T, 16)`` readings: the relative level ``(T, 16)`` (NaN where none is
    watched); the early row it writes must be 1 throughout."""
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
    watched = [OUTPUT_NAMES.index(c) for c in NOISE_CHANNELS]
    np.testing.assert_array_equal(early[1:, watched], 1.0)
    return running


def reference_levels(x: np.ndarray) -> np.ndarray:
    """The module docstring's relative level of one channel's samples ``x`` ``(T,)`` (``x[0]``
    the reading at rest), written out with numpy: third differences of four finite samples in a
    row, their expanding-then-exponential mean over the plain mean of the first second's."""
    ratio = np.ones(len(x))
    level, taken, early_sum, early_count = 0.0, 0, 0.0, 0
    for k in range(1, len(x)):
        window = x[k - 3 : k + 1] if k >= 3 else np.array([np.nan])
        if np.isfinite(window).all():
            variance = float(np.dot(window, [-1.0, 3.0, -3.0, 1.0]) ** 2) / 20.0
            taken += 1
            level += max(DT / NOISE_TIME_CONSTANT, 1.0 / taken) * (variance - level)
            if k <= REFERENCE_STEPS:  # the reading at 1.00 s still counts
                early_sum, early_count = early_sum + variance, early_count + 1
        ratio[k] = math.sqrt(level / (early_sum / early_count)) if early_count else 1.0
    return ratio


def smooth_signal_with_noise(sigma: np.ndarray, steps: int, seed: int) -> np.ndarray:
    """Slow manoeuvres (a quadratic drift and a 0.2 Hz swing) plus white noise ``sigma``
    (``(16,)``, or ``(steps, 16)`` for a noise that changes)."""
    t = np.arange(steps)[:, None] * DT
    phase = np.arange(len(OUTPUT_NAMES))
    truth = 0.3 * t + 0.02 * t**2 + 0.5 * np.sin(2 * np.pi * 0.2 * t + phase)
    return truth + sigma * np.random.default_rng(seed).standard_normal((steps, len(OUTPUT_NAMES)))


def test_the_level_reads_a_change_of_the_drawn_noise_through_a_smooth_signal() -> None:
    """From 15 s on the sensors are twice as noisy: the level doubles, whatever each sensor's
    own noise (1e-4 to 0.05 in its unit), and it matches the numpy reference step by step."""
    sigma = np.tile(np.linspace(1e-4, 0.05, len(OUTPUT_NAMES)), (3000, 1))
    sigma[1500:] *= 2.0
    samples = smooth_signal_with_noise(sigma, 3000, seed=0)
    ratio = run_levels(samples)
    watched = [OUTPUT_NAMES.index(c) for c in NOISE_CHANNELS]
    # Mean squares over each half (after the level settles): unbiased means of d^2 / 20.
    before = np.mean(ratio[300:1500, watched] ** 2, axis=0)
    after = np.mean(ratio[1800:, watched] ** 2, axis=0)
    np.testing.assert_allclose(np.sqrt(after / before), 2.0, rtol=0.15)  # 12 s means: +-4 %
    for output in watched:  # step by step (a large signal cancels to 1e-10 in the difference)
        np.testing.assert_allclose(
            ratio[1:, output], reference_levels(samples[:, output])[1:], rtol=1e-8
        )
    unwatched = [k for k in range(len(OUTPUT_NAMES)) if k not in watched]
    assert np.isnan(ratio[:, unwatched]).all()  # no level where none is watched


def test_a_frozen_reading_loses_its_level_as_the_exponential_mean_decays() -> None:
    sigma = np.full(len(OUTPUT_NAMES), 0.03)
    samples = smooth_signal_with_noise(sigma, 1000, seed=1)
    freeze = 600
    samples[freeze:] = samples[freeze]
    ratio = run_levels(samples)
    # Three more differences still hold the last live samples, then every difference is 0 and
    # the variance decays by (1 - dt / tau) a step.
    decay = 1.0 - DT / NOISE_TIME_CONSTANT
    start = freeze + 3
    for step in (start + 10, start + 100, start + 300):
        expected = ratio[start] * math.sqrt(decay ** (step - start))
        np.testing.assert_allclose(ratio[step], expected, rtol=1e-9)
    assert (ratio[start + 200, 0] < 0.2 * ratio[start - 4, 0]).all()  # 2 s on: below a fifth


def test_a_non_finite_reading_is_skipped_and_no_difference_spans_the_gap() -> None:
    """Across a missing sample the signal moves several sigma a step, which a difference
    spanning the gap would read as noise: the kernel takes none, as the reference says."""
    sigma = np.full(len(OUTPUT_NAMES), 1e-3)
    samples = smooth_signal_with_noise(sigma, 800, seed=2)
    samples[400] = np.nan
    samples[50] = np.inf  # one within the early stretch too
    ratio = run_levels(samples)
    for channel in NOISE_CHANNELS:
        output = OUTPUT_NAMES.index(channel)
        expected = reference_levels(samples[:, output])
        np.testing.assert_allclose(ratio[1:, output], expected[1:], rtol=1e-8)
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
    assert stuck.residual(name)[after].mean() < -0.8  # of its own noise: nearly all gone
    assert np.abs(healthy.residual(name)[after].mean()) < 0.3
    np.testing.assert_array_equal(stuck.residual(name)[before], healthy.residual(name)[before])
    for channel in NOISE_CHANNELS:
        if channel != "accel_x":
            other = f"noise.{channel}:measured-early"
            np.testing.assert_array_equal(stuck.residual(other), healthy.residual(other))


def test_a_gain_fault_scales_the_level() -> None:
    """The gain scales the noise with the reading: the relative level rises by the gain."""
    fault = Fault("output", "gyro_z", 0.5, onset=10.0, profile="gain")
    kwargs = dict(noise=REALISTIC, suite_config=ROBUST, seed=6)
    faulty, healthy = simulate([fault], **kwargs), simulate(**kwargs)
    after = (faulty.time > 12.0) & (faulty.time < 20.0)
    name = "noise.gyro_z:measured-early"
    rise = (faulty.residual(name) - healthy.residual(name))[after].mean()
    assert rise == pytest.approx(0.5, rel=0.2)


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


def test_twice_the_noise_reads_the_same() -> None:
    """Relative to the sensor's own early level, the residual does not see how noisy the sensor
    is: the same episode with every noise figure doubled (the same normal draws, scaled) reads
    the same but for the motion's own third difference, which is not scaled (turns, on the
    gyro), where a level in the channel's unit would double."""
    kwargs = dict(suite_config=ROBUST, seed=8)
    once = simulate(noise=REALISTIC, **kwargs)
    twice = simulate(noise=REALISTIC.scaled(2.0), **kwargs)
    late = once.time > 2.0
    for channel in NOISE_CHANNELS:
        name = f"noise.{channel}:measured-early"
        difference = twice.residual(name)[late] - once.residual(name)[late]
        fluctuation = np.sqrt(np.mean(once.residual(name)[late] ** 2))
        assert fluctuation > 0.05, channel  # it does fluctuate
        assert np.sqrt(np.mean(difference**2)) < 0.2 * fluctuation, channel
