"""A run's own sensor-noise level, so that noisier sensors do not read as faults.

Both built-in isolators normalise each residual by its spread over the training runs, all at one
noise level.  A run whose sensors are noisier (the benchmark's ``double_noise`` condition) then
exceeds the training's spreads on every noise-dominated residual, and a detector tuned to one
false alarm per hour raised 150-190 an hour there.  So each run measures its noise causally and
is scaled by it:

* **level** (:func:`run_noise_level`): per residual, the RMS of its sample-to-sample changes from
  the reference window's first sample up to the current one, frozen at the window's end (a later
  fault, or a stuck sensor that loses its noise, cannot move it).  Changes from one 0.1 s sample
  to the next are mostly noise; the slow offsets that mismatch brings hardly move them.
* **ratio** (:func:`noise_ratio`): the median over the residuals of that level against its
  nominal value (:func:`nominal_noise_level`, the median over fault-free training runs at the
  window's end), at least 1.  One ratio per run, not one per residual: the sensors' noise level
  is the run's property, and the median over some 70 residuals is steady where one residual's
  20 changes are not (about 16 % scatter).  It reads 1.0-1.1 in the training conditions and
  about 2 at twice the noise.  The RMS of ``n`` Gaussian changes has the median
  ``sigma sqrt(chi2_n median / n)`` (0.67 sigma for one change, 0.98 for 19), so the level is
  divided by that factor: the ratio's median is the true one from the first change on, instead
  of creeping up to it over the window while a noisier run's first samples go unscaled.

The reference window must be fault-free, as the benchmark's (onsets from 3 s) is: a fault acting
from the start would raise the ratio and be scaled down with the noise.
"""

from __future__ import annotations

import numpy as np

from rover_fdir_env.noise_adaptation import median_gaussian_rms, ratio_levels


def run_noise_level(z: np.ndarray, start: int, stop: int) -> np.ndarray:
    """``(E, T, R)`` causal noise level of residuals ``z`` ``(E, T, R)``: the RMS of the changes
    between consecutive samples from ``start`` up to each sample, frozen at sample
    ``stop - 1``, over the median of that RMS for unit Gaussian changes (module docstring; NaN
    up to ``start``, before the first change)."""
    n_samples = z.shape[1]
    start, stop = min(start, n_samples), min(max(stop, start), n_samples)
    squares = np.zeros(z.shape, dtype=np.float64)
    if stop - start > 1:
        squares[:, start + 1 : stop] = np.diff(z[:, start:stop], axis=1) ** 2
    changes = np.clip(np.arange(n_samples) - start, 0, max(stop - start - 1, 0))
    median_rms = median_gaussian_rms(changes)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.cumsum(squares, axis=1) / changes[None, :, None])
    return rms / median_rms[None, :, None]


def nominal_noise_level(levels: np.ndarray, residual_names: tuple[str, ...]) -> np.ndarray:
    """``(R,)`` the median of fault-free runs' frozen levels ``(E, R)`` of the residuals
    ``residual_names``; NaN for a residual that does not move from sample to sample (it carries
    no noise level) or does not grow with the sensors' noise
    (:func:`~rover_fdir_env.noise_adaptation.ratio_levels`): the ratio leaves both out."""
    level = np.median(levels, axis=0) if len(levels) else np.full(levels.shape[-1], np.nan)
    return ratio_levels(level, residual_names)


def noise_ratio(z: np.ndarray, start: int, stop: int, nominal: np.ndarray) -> np.ndarray:
    """``(E, T)`` each run's noise ratio at each sample (module docstring): 1 where it is not
    measured yet or no residual has a ``nominal`` level."""
    moving = np.isfinite(nominal)
    ratio = np.ones(z.shape[:2])
    if not moving.any():
        return ratio
    levels = run_noise_level(z[..., moving], start, stop) / nominal[moving]
    measured = np.arange(z.shape[1]) > start if stop - start > 1 else np.zeros(z.shape[1], bool)
    ratio[:, measured] = np.fmax(np.median(levels[:, measured], axis=-1), 1.0)
    return ratio
