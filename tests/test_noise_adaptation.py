"""The env's noise adaptation: the streaming ratio against the isolators' batch one, the env
against the offline replay, and what a doubled sensor noise reads."""

from __future__ import annotations

import math

import numpy as np
import pytest

from classifiers.noise_level import noise_ratio, nominal_noise_level, run_noise_level
from classifiers.policies import policy_observations
from rover_fdir_env import NominalNoise, SamplerConfig
from rover_fdir_env.envs.vector import RoverFDIRVectorEnv
from rover_fdir_env.noise_adaptation import RunNoiseRatio, median_gaussian_rms
from training.reinforcement import _noise_from_record, _noise_record

PERIOD_S = 0.1
START, STOP = 10, 30  # the default reference window, 1-3 s, in 0.1 s steps


def _gaussian_runs(scales: np.ndarray, n_runs: int, n_steps: int, seed: int) -> np.ndarray:
    """Runs ``(E, T, R)`` of white noise of standard deviation ``scales`` on offsets."""
    rng = np.random.default_rng(seed)
    offsets = rng.normal(0.0, 5.0, scales.shape)
    return offsets + scales * rng.standard_normal((n_runs, n_steps, len(scales)))


def test_median_gaussian_rms_is_the_chi_square_median_and_the_sampled_one():
    """The median RMS of n unit Gaussians: scipy.stats' chi-square median to the bit, and the
    median of sampled RMS values."""
    from scipy.stats import chi2

    changes = np.array([1, 2, 3, 7, 19, 100, 1000])
    np.testing.assert_array_equal(
        median_gaussian_rms(changes), np.sqrt(chi2.median(changes) / changes)
    )
    assert median_gaussian_rms(0) == median_gaussian_rms(1)  # at least one change
    rng = np.random.default_rng(3)
    for n in (1, 19):
        sampled = np.sqrt(np.mean(rng.standard_normal((200_000, n)) ** 2, axis=1))
        assert median_gaussian_rms(n) == pytest.approx(np.median(sampled), rel=0.01)


def test_nominal_levels_are_the_batch_levels_of_the_runs():
    scales = np.array([0.01, 1.0, 30.0, 0.0])  # the last one does not move
    runs = _gaussian_runs(scales, 1024, 50, seed=1)
    names = tuple(f"r{k}" for k in range(4))
    nominal = NominalNoise.from_runs(runs, names, PERIOD_S)
    expected = nominal_noise_level(run_noise_level(runs, START, STOP)[:, -1], names)
    np.testing.assert_allclose(nominal.levels[:3], expected[:3], rtol=1e-12)
    assert math.isnan(nominal.levels[3]) and math.isnan(expected[3])
    np.testing.assert_allclose(nominal.centres, np.median(runs.reshape(-1, 4), axis=0))
    # The chi-square correction makes the level the noise's standard deviation: changes of
    # white noise have sqrt(2) times its spread.
    np.testing.assert_allclose(nominal.levels[:3], np.sqrt(2) * scales[:3], rtol=0.05)


def test_centres_taken_a_few_residuals_at_a_time_are_numpys_medians(monkeypatch):
    """The medians are taken a block of residuals at a time (memory): each must be, to the bit,
    numpy's median of all the float32 runs in float64 at once, NaN columns included."""
    import rover_fdir_env.noise_adaptation as noise_adaptation

    runs = _gaussian_runs(np.linspace(0.1, 3.0, 20), 64, 41, seed=4).astype(np.float32)
    runs[5, 30, 7] = np.nan
    monkeypatch.setattr(noise_adaptation, "MEDIAN_COLUMNS", 3)  # 7 blocks, the last of 2
    nominal = NominalNoise.from_runs(runs, tuple(f"r{k}" for k in range(20)), PERIOD_S)
    expected = np.median(runs.astype(np.float64).reshape(-1, 20), axis=0)
    assert np.isnan(expected[7])
    np.testing.assert_array_equal(nominal.centres, np.nan_to_num(expected))


def test_streaming_ratio_equals_the_isolators_batch_ratio():
    """Step by step, with rows restarted at different times, against
    classifiers.noise_level.noise_ratio over the whole runs."""
    scales = np.array([0.02, 0.5, 3.0, 0.0, 7.0])
    train = _gaussian_runs(scales, 128, 40, seed=2)
    nominal = NominalNoise.from_runs(train, tuple("abcde"), PERIOD_S)
    reference = np.asarray(nominal.levels)
    noisier = np.array([1.0, 2.0, 3.0, 0.5])[:, None, None]  # per-run noise factors
    runs = _gaussian_runs(scales, 4, 60, seed=3) * noisier
    expected = noise_ratio(runs, START, STOP, reference)
    state = RunNoiseRatio(4, nominal)
    for step in range(60):
        scaled = state.update(runs[:, step])
        np.testing.assert_allclose(state.ratio, expected[:, step], rtol=1e-12)
        centres = np.asarray(nominal.centres)
        np.testing.assert_allclose(
            scaled, centres + (runs[:, step] - centres) / expected[:, step, None], rtol=1e-12
        )
    assert state.ratio[0] == pytest.approx(1.0, abs=0.3) and state.ratio[3] == 1.0
    assert state.ratio[2] == pytest.approx(3.0, rel=0.25)
    # A row restarted mid-run reads its new episode from its own first step; the others go on.
    later = _gaussian_runs(scales, 4, 40, seed=4) * 2.0
    state.reset(np.array([1]))
    mask = np.array([False, True, False, False])
    expected_later = noise_ratio(later, START, STOP, reference)
    for step in range(40):
        state.update(later[:, step], mask)
        assert state.ratio[1] == pytest.approx(expected_later[1, step], rel=1e-12)
    assert state.ratio[2] == pytest.approx(expected[2, -1], rel=1e-12)  # frozen, untouched


def test_nominal_noise_refuses_what_cannot_be_a_reference():
    with pytest.raises(ValueError, match=r"NominalNoise.levels holds 1 values for 2"):
        NominalNoise(("a", "b"), (1.0,), (0.0, 0.0))
    with pytest.raises(ValueError, match="NominalNoise.levels must be positive"):
        NominalNoise(("a",), (-1.0,), (0.0,))
    with pytest.raises(ValueError, match=r"NominalNoise.reference_s must be \(start, stop\)"):
        NominalNoise(("a",), (1.0,), (0.0,), reference_s=(3.0, 1.0))
    with pytest.raises(ValueError, match="needs fault-free runs"):
        NominalNoise.from_runs(np.zeros((2, 20, 1)), ("a",), PERIOD_S)  # shorter than 3 s


def test_checkpoint_record_round_trips_nan_levels():
    nominal = NominalNoise(("a", "b"), (0.5, math.nan), (1.0, -2.0))
    record = _noise_record(nominal)
    assert record["levels"] == [0.5, None]  # JSON has no NaN
    back = _noise_from_record(record)
    assert back.residual_names == nominal.residual_names and back.centres == nominal.centres
    assert back.levels[0] == 0.5 and math.isnan(back.levels[1])
    assert _noise_from_record(None) is None


def _rollout(env: RoverFDIRVectorEnv, steps: int) -> np.ndarray:
    env.reset(seed=11)
    actions = np.zeros(env.num_envs, dtype=np.int64)
    return np.stack([env.step(actions)[0] for _ in range(steps)], axis=1)


@pytest.fixture(scope="module")
def nominal() -> NominalNoise:
    """The reference of 16 fault-free training-noise episodes observed through the env."""
    sampler = SamplerConfig(no_fault_probability=1.0, duration=4.0, onset=(1.0, 3.0))
    env = RoverFDIRVectorEnv(num_envs=16, sampler=sampler)
    return NominalNoise.from_runs(_rollout(env, 40), env.step_names, PERIOD_S)


def test_env_reads_twice_the_noise_as_a_ratio_of_two(nominal):
    """A fault-free rover at twice the sensor noise: the env measures a ratio near 2, at the
    training noise near 1 (a physical reference: the noise the sampler draws)."""
    for level, expected in ((1.0, 1.0), (2.0, 2.0)):
        sampler = SamplerConfig(
            no_fault_probability=1.0, duration=4.0, onset=(1.0, 3.0), noise_level=level
        )
        env = RoverFDIRVectorEnv(num_envs=8, sampler=sampler, nominal_noise=nominal)
        _rollout(env, 35)
        ratio = env._batch.noise.ratio
        assert np.median(ratio) == pytest.approx(expected, rel=0.15), (level, ratio)


def test_the_env_observes_what_offline_replay_computes(nominal):
    """With nominal_noise, the env's observations (residuals and features) equal the replay's
    from the same episodes observed plain."""
    sampler = SamplerConfig(duration=4.0, onset=(1.0, 3.0), noise_level=2.0)
    plain = RoverFDIRVectorEnv(num_envs=3, sampler=sampler)
    rows_plain = _rollout(plain, 40)
    for observation in ("residuals", "features"):
        adapted = RoverFDIRVectorEnv(
            num_envs=3, sampler=sampler, observation=observation, nominal_noise=nominal
        )
        rows = _rollout(adapted, 40)
        replayed = policy_observations(rows_plain, observation=observation, nominal_noise=nominal)
        np.testing.assert_array_equal(rows, replayed)
    assert not np.array_equal(rows_plain, policy_observations(rows_plain, nominal_noise=nominal))


def test_env_refuses_a_reference_of_other_residuals_or_period(nominal):
    with pytest.raises(ValueError, match="nominal_noise was measured on other residuals"):
        RoverFDIRVectorEnv(num_envs=1, noise_level=0.0, nominal_noise=nominal)  # 94 residuals
    with pytest.raises(ValueError, match=r"nominal_noise was measured every 0.1 s"):
        RoverFDIRVectorEnv(num_envs=1, decision_period=0.2, nominal_noise=nominal)
    with pytest.raises(ValueError, match="nominal_noise must be a rover_fdir_env.NominalNoise"):
        RoverFDIRVectorEnv(num_envs=1, nominal_noise={"levels": [1.0]})


def test_nominal_noise_leaves_the_sensor_noise_levels_out_of_the_ratio():
    runs = _gaussian_runs(np.array([1.0, 1.0]), 64, 50, seed=4)
    names = ("output.gyro_z:measured-redundant", "noise.gyro_z:measured-early")
    nominal = NominalNoise.from_runs(runs, names, PERIOD_S)
    assert math.isfinite(nominal.levels[0]) and math.isnan(nominal.levels[1])
