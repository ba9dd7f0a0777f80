"""The env's causal window features (rover_fdir_env.residual_features), computed step by step,
against the ``features`` isolator's offline definition over whole episodes
(classifiers.features.window_features, cumulative sums and scipy's rank filters), and through
the env and the offline replay of a policy."""

from __future__ import annotations

import numpy as np
import pytest

from classifiers.features import FeatureConfig, window_features
from classifiers.policies import policy_observations
from rover_fdir_env.envs import RoverFDIRVectorEnv
from rover_fdir_env.residual_features import FEATURES, ResidualFeatures, episode_features


def _series(n_episodes: int, n_steps: int, n_residuals: int) -> np.ndarray:
    """Noisy residuals with per-episode offsets, a step in the first and a stuck second one."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n_episodes, n_steps, n_residuals)) * 3.0
    x += rng.normal(size=(n_episodes, 1, n_residuals)) * 10.0
    x[:, n_steps // 2 :, 0] += 5.0
    x[:, n_steps // 3 :, 1] = x[:, n_steps // 3 : n_steps // 3 + 1, 1]
    return x


@pytest.mark.parametrize("period_s", [0.1, 0.2, 0.5])
def test_step_by_step_features_equal_the_offline_definition(period_s: float) -> None:
    residuals = _series(3, 90, 4)
    offline = window_features(residuals, period_s, FeatureConfig(features=FEATURES))
    online = episode_features(residuals, period_s)
    assert online.shape == offline.shape == (3, 90, len(FEATURES) * 4)
    online, offline = (f.reshape(3, 90, len(FEATURES), 4) for f in (online, offline))
    spread = FEATURES.index("spread")
    others = [k for k in range(len(FEATURES)) if k != spread]
    np.testing.assert_allclose(online[:, :, others], offline[:, :, others], rtol=0, atol=1e-9)
    # A standard deviation near 0 is the root of a difference of sums: compare variances.
    np.testing.assert_allclose(online[:, :, spread] ** 2, offline[:, :, spread] ** 2, atol=1e-9)
    spread = online[:, :, spread]
    assert (spread[:, 60:, 1] < 1e-6).all() and spread[:, 60:, 0].mean() > 1.0  # stuck: no noise


def test_rows_restart_and_skip_independently() -> None:
    """A row reset mid-way matches a fresh state fed the same steps; a row left out of an
    update keeps its state."""
    residuals = _series(2, 50, 3)
    state = ResidualFeatures(2, 3, 0.1)
    fresh = ResidualFeatures(1, 3, 0.1)
    skip = np.array([True, False])
    for step in range(50):
        if step == 20:
            state.reset([1])
        rows = skip if step in (30, 31) else None
        features = state.update(residuals[:, step], rows)
        if step >= 20 and step not in (30, 31):
            expected = fresh.update(residuals[1:, step])
            np.testing.assert_allclose(features[1], expected[0], rtol=0, atol=1e-12)
    assert state.steps.tolist() == [50, 28]


def test_the_env_observes_what_offline_replay_computes() -> None:
    """observation='features' in the env equals the features the replay of a policy computes
    from the same episodes observed as residuals, across an autoreset."""
    kwargs = {"duration": 4.0, "onset": (1.0, 3.0)}
    plain = RoverFDIRVectorEnv(num_envs=3, **kwargs)
    featured = RoverFDIRVectorEnv(num_envs=3, observation="features", **kwargs)
    assert featured.single_observation_space.shape == (len(FEATURES) * len(plain.step_names),)
    assert featured.residual_names[0] == f"{plain.step_names[0]}#level"
    assert featured.residual_names[-1] == f"{plain.step_names[-1]}#spread"
    first_plain, _ = plain.reset(seed=5)
    first_featured, _ = featured.reset(seed=5)
    assert not first_featured.any()  # nothing observed before the first step
    actions = np.zeros(3, dtype=np.int64)
    for _ in range(2):  # two episodes: the second starts after the autoreset
        rows_plain, rows_featured = [], []
        for _ in range(40):
            rows_plain.append(plain.step(actions)[0])
            rows_featured.append(featured.step(actions)[0])
        replayed = policy_observations(np.stack(rows_plain, 1), observation="features")
        np.testing.assert_array_equal(np.stack(rows_featured, 1), replayed)
        plain.step(actions)  # NEXT_STEP autoreset: this step starts the next episodes
        featured.step(actions)


def test_features_need_a_window_of_one() -> None:
    with pytest.raises(ValueError, match="window must be 1 with observation='features'"):
        RoverFDIRVectorEnv(num_envs=1, observation="features", window=3)
    with pytest.raises(ValueError, match="observation must be one of residuals, features"):
        RoverFDIRVectorEnv(num_envs=1, observation="pixels")
