"""A run's noise level and ratio (``classifiers.noise_level``) against a direct computation and
against the noise the runs were drawn with."""

from __future__ import annotations

import numpy as np
import pytest

from classifiers.noise_level import noise_ratio, nominal_noise_level, run_noise_level

START, STOP = 10, 30  # the reference window's samples, as the isolators' 1-3 s at 0.1 s
_DRAWS = np.random.default_rng(9).standard_normal((400_000, STOP - START))
MEDIAN_RMS = {n: np.median(np.sqrt(np.mean(_DRAWS[:, :n] ** 2, axis=1))) for n in range(1, 20)}


def test_level_is_the_rms_change_so_far_frozen_at_the_window_end() -> None:
    z = np.random.default_rng(0).normal(size=(3, 50, 4)) * [1.0, 2.0, 0.5, 3.0]
    level = run_noise_level(z, START, STOP)
    assert np.isnan(level[:, : START + 1]).all()  # no change seen yet
    for e in range(3):
        for t in range(START + 1, 50):
            last = min(t, STOP - 1)
            changes = np.diff(z[e, START : last + 1], axis=0)
            rms = np.sqrt(np.mean(changes**2, axis=0))
            n = len(changes)  # the median RMS of n unit normals, by simulation here
            np.testing.assert_allclose(level[e, t], rms / MEDIAN_RMS[n], rtol=2e-3)


def test_ratio_reads_the_noise_the_runs_were_drawn_with() -> None:
    rng = np.random.default_rng(1)
    spreads = rng.uniform(0.5, 2.0, size=70)  # each residual's own nominal noise
    train = rng.normal(size=(200, 40, 70)) * spreads
    names = tuple(f"output.r{k}:a-b" for k in range(70))
    nominal = nominal_noise_level(run_noise_level(train, START, STOP)[:, STOP - 1], names)
    np.testing.assert_allclose(nominal, np.sqrt(2.0) * spreads, rtol=0.1)
    for scale, low, high in ((1.0, 1.0, 1.1), (2.0, 1.85, 2.15)):
        runs = scale * rng.normal(size=(100, 60, 70)) * spreads
        ratio = noise_ratio(runs, START, STOP, nominal)
        assert np.all(ratio >= 1.0)
        assert np.all(ratio[:, : START + 1] == 1.0)  # not measured yet
        assert low <= np.median(ratio[:, STOP - 1]) <= high
        assert np.all(ratio[:, STOP:] == ratio[:, STOP - 1 : STOP])  # frozen after the window
    # What follows the window (a louder sensor, a fault) leaves the ratio as it was.
    louder = runs.copy()
    louder[:, STOP:] *= 5.0
    np.testing.assert_array_equal(noise_ratio(louder, START, STOP, nominal), ratio)


def test_silent_residuals_carry_no_level() -> None:
    rng = np.random.default_rng(2)
    train = rng.normal(size=(20, 40, 3))
    train[..., 1] = 0.25  # a residual that never moves
    names = ("output.a:x-y", "output.b:x-y", "output.c:x-y")
    nominal = nominal_noise_level(run_noise_level(train, START, STOP)[:, STOP - 1], names)
    assert np.isnan(nominal[1]) and np.isfinite(nominal[[0, 2]]).all()
    runs = 2.0 * rng.normal(size=(5, 40, 3))
    runs[..., 1] = 1e6  # ignored, whatever it reads
    ratio = noise_ratio(runs, START, STOP, nominal)
    assert np.all(ratio[:, STOP - 1] > 1.4)
    assert np.all(noise_ratio(runs, START, STOP, np.full(3, np.nan)) == 1.0)


def test_sensor_noise_levels_take_no_part_in_the_ratio() -> None:
    """The relative sensor noise levels read the same at any noise; counted in the median they
    pulled a noisier run's ratio toward 1 (the benchmark's double_noise false alarms)."""
    rng = np.random.default_rng(3)
    names = tuple(f"output.r{k}:a-b" for k in range(6)) + tuple(
        f"noise.c{k}:measured-early" for k in range(6)
    )
    train = rng.normal(size=(200, 40, 12))
    nominal = nominal_noise_level(run_noise_level(train, START, STOP)[:, STOP - 1], names)
    assert np.isfinite(nominal[:6]).all() and np.isnan(nominal[6:]).all()
    runs = rng.normal(size=(100, 40, 12))
    runs[..., :6] *= 2.0  # twice the sensors' noise; the relative levels do not change
    assert 1.85 <= np.median(noise_ratio(runs, START, STOP, nominal)[:, STOP - 1]) <= 2.15
    with pytest.raises(ValueError, match="11 residual names for 12 levels"):
        nominal_noise_level(run_noise_level(train, START, STOP)[:, STOP - 1], names[:11])
