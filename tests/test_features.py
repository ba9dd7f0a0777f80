"""The ``features`` isolator on small synthetic episodes: it learns, stays causal and
deterministic, computes its features as documented and rejects bad settings."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from classifiers.features import (
    DISTANCES,
    FEATURE_NAMES,
    FeatureConfig,
    FeatureIsolator,
    distinct_columns,
    nominal_whitening,
    window_features,
)
from classifiers.protocol import Isolator, detection_score
from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT

PERIOD_S = 0.1
N_SAMPLES = 80  # 8 s
N_RESIDUALS = 6
N_CLASSES = 3  # fault class k (label k) shifts residual k - 1
FAST = FeatureConfig(rows_per_episode=8, detector_max_iter=30, isolator_max_iter=30)


@dataclass
class SyntheticEpisodes:
    """The fields of ``classifiers.protocol.Episodes``, built without simulation."""

    residuals: np.ndarray
    labels: np.ndarray
    time: np.ndarray
    residual_names: tuple[str, ...]
    episodes: list[dict] = field(default_factory=list)

    def truncated(self, n_samples: int) -> SyntheticEpisodes:
        """The first ``n_samples`` of every episode."""
        return SyntheticEpisodes(
            self.residuals[:, :n_samples],
            self.labels[:, :n_samples],
            self.time[:n_samples],
            self.residual_names,
            self.episodes,
        )


def synthetic(n_episodes: int, seed: int, noise_scale: float = 1.0) -> SyntheticEpisodes:
    """Noisy residuals (unit noise times ``noise_scale``) with a per-episode offset; a quarter
    of the episodes fault-free, the others a step of 3 spreads on their class's residual from
    an onset in [3, 5] s.  The last column is a copy of the first, as the robust suite has."""
    rng = np.random.default_rng(seed)
    time = PERIOD_S * np.arange(1, N_SAMPLES + 1)
    noise = noise_scale * rng.normal(size=(n_episodes, N_SAMPLES, N_RESIDUALS - 1))
    residuals = 0.5 * rng.normal(size=(n_episodes, 1, N_RESIDUALS - 1)) + noise
    labels = np.zeros((n_episodes, N_SAMPLES), dtype=np.int64)
    episodes = []
    for e in range(n_episodes):
        label = e % (N_CLASSES + 1)
        onset = float(rng.uniform(3.0, 5.0)) if label else 0.0
        if label:
            acting = time >= onset
            residuals[e, acting, label - 1] += 3.0
            labels[e, acting] = label
        episodes.append(
            {
                "fault_class": FAULT_CLASSES[label - 1] if label else NO_FAULT,
                "onset": onset,
                "magnitude": 3.0 if label else 0.0,
                "profile": "step" if label else "",
            }
        )
    residuals = np.concatenate([residuals, residuals[..., :1]], axis=-1).astype(np.float32)
    names = tuple(f"r{k}" for k in range(N_RESIDUALS))
    return SyntheticEpisodes(residuals, labels, time, names, episodes)


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    """Boosting on these few rows gains nothing from threads, and its OpenMP threads slow
    down by orders of magnitude when another process holds a core."""
    with threadpool_limits(limits=1, user_api="openmp"):
        yield


@pytest.fixture(scope="module")
def fitted(one_thread: None) -> tuple[FeatureIsolator, SyntheticEpisodes]:
    """An isolator fitted on synthetic episodes, and fresh ones to read."""
    isolator = FeatureIsolator(FAST)
    isolator.fit(synthetic(160, seed=1), synthetic(48, seed=2))
    return isolator, synthetic(80, seed=3)


def test_is_an_isolator() -> None:
    assert isinstance(FeatureIsolator(), Isolator)
    assert FeatureIsolator.name == "features"


def test_learns_which_residual_moved(fitted: tuple[FeatureIsolator, SyntheticEpisodes]) -> None:
    isolator, arrays = fitted
    output = isolator.output(arrays)
    assert output.score.shape == output.fault_class.shape == arrays.labels.shape
    assert np.isnan(output.magnitude).all()  # no InvSim residual in this suite: no size
    true = arrays.labels[:, -1]
    faulty = true > 0
    # The final class is the one whose residual moved, the score high once a fault acts.
    assert np.mean(output.fault_class[faulty, -1] == true[faulty] - 1) >= 0.95
    assert np.mean(output.score[faulty, -1] > 0.5) >= 0.95
    # Before an onset, and all along a fault-free run, the score stays low.
    quiet = arrays.labels == 0
    assert np.mean(output.score[quiet] < 0.5) >= 0.97
    assert np.all(output.score[:, : round(FAST.warmup_s / PERIOD_S)] == 0.0)
    # The copied last column is dropped.
    np.testing.assert_array_equal(isolator.columns, np.arange(N_RESIDUALS - 1))


def test_output_is_causal(fitted: tuple[FeatureIsolator, SyntheticEpisodes]) -> None:
    isolator, arrays = fitted
    whole = isolator.output(arrays)
    for n_samples in (3, 10, 17, 35, 52, N_SAMPLES - 1):
        part = isolator.output(arrays.truncated(n_samples))
        np.testing.assert_array_equal(part.score, whole.score[:, :n_samples])
        np.testing.assert_array_equal(part.fault_class, whole.fault_class[:, :n_samples])


def test_detection_score_is_the_output_score(
    fitted: tuple[FeatureIsolator, SyntheticEpisodes],
) -> None:
    """The score without the isolator's trees is the output's, bit for bit."""
    isolator, arrays = fitted
    score = detection_score(isolator, arrays)
    np.testing.assert_array_equal(score, isolator.output(arrays).score)
    assert score.dtype == np.float64 and (score > 0.5).any()


def test_same_seed_same_outputs(fitted: tuple[FeatureIsolator, SyntheticEpisodes]) -> None:
    isolator, arrays = fitted
    again = FeatureIsolator(FAST)
    again.fit(synthetic(160, seed=1), synthetic(48, seed=2))
    first, second = isolator.output(arrays), again.output(arrays)
    np.testing.assert_array_equal(first.score, second.score)
    np.testing.assert_array_equal(first.fault_class, second.fault_class)


def test_nominal_noise_is_the_training_noise(
    fitted: tuple[FeatureIsolator, SyntheticEpisodes],
) -> None:
    isolator, _ = fitted
    # Unit white noise changes by sqrt(2) from sample to sample, in nominal spreads / scale.
    np.testing.assert_allclose(isolator.nominal_noise, np.sqrt(2.0) / isolator.scale, rtol=0.1)


def test_noisier_sensors_do_not_read_as_faults(
    fitted: tuple[FeatureIsolator, SyntheticEpisodes],
) -> None:
    adaptive, _ = fitted
    plain = FeatureIsolator(dataclasses.replace(FAST, noise_adaptive=False))
    plain.fit(synthetic(160, seed=1), synthetic(48, seed=2))
    warm = round(FAST.warmup_s / PERIOD_S)

    def alarm_share(isolator: FeatureIsolator, noise_scale: float) -> float:
        """Share of fault-free samples after the warm-up whose score passes 0.5."""
        arrays = synthetic(160, seed=5, noise_scale=noise_scale)
        score = isolator.output(arrays).score[:, warm:]
        return float(np.mean(score[arrays.labels[:, warm:] == 0] > 0.5))

    assert alarm_share(plain, 2.0) >= 0.2  # without the ratio, noise reads as faults
    assert alarm_share(adaptive, 2.0) <= alarm_share(adaptive, 1.0) + 0.03


def test_window_features_follow_their_definitions() -> None:
    config = FeatureConfig(features=FEATURE_NAMES, cusum_drift=0.5)  # not the default 1
    per_residual = [name for name in FEATURE_NAMES if name not in DISTANCES]
    rng = np.random.default_rng(0)
    z = rng.normal(size=(3, 70, 4))
    z[:, 40:, 1] += 5.0
    whitening = {
        base: nominal_whitening(rng.normal(size=(500, 4)) * [1.0, 2.0, 0.5, 1.0])
        for base in ("shift", "change")
    }
    features = window_features(z, PERIOD_S, config, whitening)
    assert features.shape == (3, 70, len(per_residual) * 4 + len(DISTANCES))
    assert features.reshape(-1, features.shape[-1]).flags.f_contiguous
    columns = {name: features[..., k * 4 : (k + 1) * 4] for k, name in enumerate(per_residual)}
    warm, short, long, stop = 10, 10, 30, 30  # samples: 1 s, 1 s, 3 s, warm-up + 2 s

    def mean(t: int, window: int) -> np.ndarray:
        return z[:, max(0, t - window + 1) : t + 1].mean(axis=1)

    # the CUSUM by hand, one episode and residual at a time, from the end of the reference
    cusum = np.zeros_like(z)
    for episode in range(3):
        for residual in range(4):
            start_level = z[episode, warm:stop, residual].mean()
            up = down = 0.0
            for t in range(stop, 70):
                deviation = z[episode, t, residual] - start_level
                up = max(0.0, up + deviation - config.cusum_drift)
                down = max(0.0, down - deviation - config.cusum_drift)
                cusum[episode, t, residual] = max(up, down)
    # a check on the test's own data: the 5-spread shift from sample 40 on adds up
    assert cusum[:, -1, 1].min() > 20 * (5.0 - config.cusum_drift)
    change = np.zeros_like(z)
    for t in range(warm + short, 70):
        change[:, t] = mean(t, short) - mean(t - short, short)
    for t in range(70):
        reference = z[:, warm : min(t, stop - 1) + 1].mean(axis=1) if t >= warm else None
        expected = {
            "level": z[:, t],
            "mean_short": mean(t, short),
            "mean_long": mean(t, long),
            "shift": mean(t, short) - reference if t >= warm else np.zeros((3, 4)),
            "change": change[:, t],
            "change_max": change[:, max(0, t - long + 1) : t + 1].max(axis=1),
            "change_min": change[:, max(0, t - long + 1) : t + 1].min(axis=1),
            "jump_max": change[:, : t + 1].max(axis=1),
            "jump_min": change[:, : t + 1].min(axis=1),
            "spread": z[:, max(0, t - short + 1) : t + 1].std(axis=1),
            "cusum": cusum[:, t],
        }
        for name, value in expected.items():
            np.testing.assert_allclose(columns[name][:, t], value, atol=1e-9, err_msg=name)
        for k, base in enumerate(("shift", "change")):
            white = expected[base] @ whitening[base]
            column = len(per_residual) * 4 + k
            np.testing.assert_allclose(features[:, t, column], (white**2).sum(-1), rtol=1e-9)


def test_nominal_whitening_gives_unit_covariance() -> None:
    rng = np.random.default_rng(4)
    samples = rng.normal(size=(20_000, 3)) @ np.array([[2.0, 0, 0], [1.0, 1.0, 0], [0, 0, 0.5]])
    white = samples @ nominal_whitening(samples)
    np.testing.assert_allclose(np.cov(white, rowvar=False), np.eye(3), atol=1e-9)


def test_distinct_columns_drop_copies_and_negatives() -> None:
    base = np.random.default_rng(5).normal(size=(4, 50, 3))
    residuals = np.concatenate([base, base[..., :1], -base[..., 2:], 2 * base[..., 1:2]], -1)
    np.testing.assert_array_equal(distinct_columns(residuals), [0, 1, 2, 5])


@pytest.mark.parametrize(
    ("changes", "field_name"),
    [
        ({"features": ("level", "slope")}, "features"),
        ({"features": ()}, "features"),
        ({"features": ("level", "level")}, "features"),
        ({"features": ["level"]}, "features"),
        ({"short_s": 0.0}, "short_s"),
        ({"warmup_s": -1.0}, "warmup_s"),
        ({"long_s": float("nan")}, "long_s"),
        ({"score_smoothing_s": -0.5}, "score_smoothing_s"),
        ({"rows_per_episode": 0}, "rows_per_episode"),
        ({"isolation_rows": 2.5}, "isolation_rows"),
        ({"detector_max_iter": True}, "detector_max_iter"),
        ({"max_leaf_nodes": 1}, "max_leaf_nodes"),
        ({"seed": -1}, "seed"),
        ({"cusum_drift": -1.0}, "cusum_drift"),
        ({"cusum_drift": float("nan")}, "cusum_drift"),
        ({"post_onset_share": 1.5}, "post_onset_share"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"early_stopping": "yes"}, "early_stopping"),
        ({"noise_adaptive": 1}, "noise_adaptive"),
    ],
)
def test_config_rejects_bad_values(changes: dict, field_name: str) -> None:
    with pytest.raises(ValueError, match=f"FeatureConfig.{field_name} must"):
        FeatureConfig(**changes)


def test_fit_needs_faults_and_output_needs_fit() -> None:
    arrays = synthetic(8, seed=6)
    with pytest.raises(RuntimeError, match="fit first"):
        FeatureIsolator(FAST).output(arrays)
    quiet = SyntheticEpisodes(
        arrays.residuals, np.zeros_like(arrays.labels), arrays.time, arrays.residual_names
    )
    with pytest.raises(ValueError, match="both fault-free and faulty"):
        FeatureIsolator(FAST).fit(quiet, quiet)
