"""Which faults the residuals show: the spread against white noise's closed form, the response
by hand, and simulated faults far above and far below the noise."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from training.datasets import DatasetConfig, generate_dataset, load_dataset
from training.presets import TRAIN_SAMPLER, with_overrides
from training.visibility import (
    VISIBLE_RATIO,
    fault_visibility,
    nominal_window_spread,
    response_ratio,
)

PERIOD_S = 0.1
TIME = np.arange(1, 301) * PERIOD_S


def test_nominal_spread_of_white_noise_is_its_window_mean_difference_std():
    """A 2-s window mean minus the 1.0-2.5 s level of white noise of std s: s sqrt(1/20 + 1/15)."""
    rng = np.random.default_rng(0)
    sigma = np.array([1.0, 2.0, 0.5])
    runs = rng.normal(size=(400, len(TIME), 3)) * sigma + rng.normal(size=(400, 1, 3))
    expected = sigma * math.sqrt(1 / 20 + 1 / 15)
    np.testing.assert_allclose(nominal_window_spread(runs, PERIOD_S), expected, rtol=0.06)
    with pytest.raises(ValueError, match="longer than 5 s"):
        nominal_window_spread(runs[:, :40], PERIOD_S)
    runs[7, 100, 1] = np.nan  # a failed estimate in one run widens nothing much, breaks nothing
    spread = nominal_window_spread(runs, PERIOD_S)
    assert np.isfinite(spread).all()
    np.testing.assert_allclose(spread, expected, rtol=0.06)


def test_response_is_the_window_mean_difference_over_the_spread():
    clean = np.zeros((len(TIME), 2))
    faulty = clean.copy()
    faulty[TIME >= 5.0, 1] = 3.0  # a step of 3 on residual 1 from 5 s
    spread = np.array([1.0, 0.5])
    assert response_ratio(faulty, clean, 5.0, TIME, spread) == pytest.approx(6.0)
    faulty[TIME >= 6.0, 0] = np.nan  # a failed estimate reads as a huge response
    assert response_ratio(faulty, clean, 5.0, TIME, spread) > 1e5
    assert response_ratio(faulty, clean, 29.9, TIME, spread) == 0.0  # no window fits


def _dataset(tmp_path, magnitude: tuple[float, float], seed: int = 3):
    sampler = with_overrides(
        TRAIN_SAMPLER,
        {
            "profiles": ("step",),
            "output_magnitude": magnitude,
            "input_magnitude": magnitude,
            "process_magnitude": magnitude,
            "no_fault_probability": 0.5,
            "onset": (5.0, 15.0),
        },
    )
    config = DatasetConfig(sampler=sampler, n_episodes=24, seed=seed, stride=10, shard_size=24)
    folder = tmp_path / f"{magnitude[0]}"
    generate_dataset(folder, config, workers=1, progress=False)
    return config, load_dataset(folder)


def test_large_faults_are_visible_and_tiny_ones_buried(tmp_path):
    """Faults of 3-4x their scale show; of 1e-4x they do not, but for the encoders: a simulated
    rover's twin motors are identical, so its twin-encoder residual has no nominal spread and
    even one quantum's flip shows."""
    for magnitude, visible in (((3.0, 4.0), True), ((1e-4, 2e-4), False)):
        config, arrays = _dataset(tmp_path, magnitude)
        visibility = fault_visibility(config, arrays)
        faulty = np.array([e["fault_class"] != "no_fault" for e in arrays.episodes])
        encoder = np.array(["encoder" in e["fault_class"] for e in arrays.episodes])
        assert (faulty & ~encoder).sum() >= 8 and (~faulty).sum() >= 8
        assert np.isnan(visibility[~faulty]).all()
        shown = visibility[faulty & ~encoder] >= VISIBLE_RATIO
        assert (shown == visible).all(), visibility[faulty]


def test_a_set_without_enough_fault_free_runs_reads_the_given_nominal_ones(tmp_path):
    config, arrays = _dataset(tmp_path, (3.0, 4.0))
    faulty = np.array([e["fault_class"] != "no_fault" for e in arrays.episodes])
    only_faulty = dataclasses.replace(
        arrays,
        residuals=arrays.residuals[faulty],
        labels=arrays.labels[faulty],
        episodes=[e for e, f in zip(arrays.episodes, faulty, strict=True) if f],
    )
    with pytest.raises(ValueError, match="needs 8 fault-free episodes"):
        fault_visibility(config, only_faulty)
    given = fault_visibility(config, only_faulty, arrays.residuals[~faulty])
    np.testing.assert_array_equal(given, fault_visibility(config, arrays)[faulty])


def test_a_dataset_of_another_config_is_refused(tmp_path):
    config, arrays = _dataset(tmp_path, (3.0, 4.0))
    with pytest.raises(RuntimeError, match="does not reproduce it before the onset"):
        fault_visibility(dataclasses.replace(config, seed=4), arrays)
