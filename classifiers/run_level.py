"""A run's residuals against its own early level, their recent mean and CUSUM (causal, batched).

Sensor biases and model mismatch are drawn once per run, so a residual's level differs from run
to run by more than it moves within a run.  :class:`RunLevel` refers each run to its level
``L``, the mean of the residual over an early fault-free **reference stretch**
``[warmup_s, reference_end_s)`` (while the stretch lasts, the mean of its samples so far; frozen
after): the deviation is ``d = r - w L - mu``.  The weight ``w`` in ``[0, 1]`` is the
least-squares coefficient of ``L`` on the residual's later fault-free samples, the share of the
early level that persists (about 1 for a bias, about 0 where the stretch, the rover starting
off, says nothing of the rest of the run), and ``mu`` the median of ``r - w L`` over those
samples.  The analytic baseline normalises its deviations; :mod:`classifiers.magnitude` reads a
fault's size from them.

Arrays are ``(E, T, R)``: episodes, samples, residuals.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CHUNK = 256
"""Episodes evaluated at once by the isolators that use these (bounds their memory)."""


def chunks(n_episodes: int, size: int = CHUNK) -> list[slice]:
    """Slices of ``size`` episodes covering ``n_episodes`` (none for none)."""
    return [slice(start, min(start + size, n_episodes)) for start in range(0, n_episodes, size)]


def sample_period(time: np.ndarray) -> float:
    """The grid's sample period [s] (``time`` an increasing ``(T,)`` grid)."""
    if time.ndim != 1 or len(time) < 2 or not np.all(np.diff(time) > 0):
        raise ValueError("time must be an increasing (T,) grid of at least two samples")
    return float(np.median(np.diff(time)))


def window_sum(x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Causal sums of ``x`` ``(E, T, R)`` over the last ``n`` samples along axis 1 (accumulated
    in float64), and the number of samples each holds ``(T,)`` (fewer than ``n`` at the start)."""
    total = np.cumsum(x, axis=1, dtype=np.float64)
    out = total.copy()
    out[:, n:] -= total[:, :-n]
    return out, np.minimum(np.arange(1, x.shape[1] + 1), n).astype(np.float64)


def window_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Causal mean of ``x`` ``(E, T, R)`` over the last ``n`` samples along axis 1."""
    total, count = window_sum(x, n)
    return (total / count[None, :, None]).astype(x.dtype)


@dataclass
class RunLevel:
    """Each run's early level of each residual, and the share of it that persists (module
    docstring).  ``fit`` sets ``weight`` and ``location`` ``(R,)``; times in s."""

    warmup_s: float
    reference_end_s: float
    weight: np.ndarray = field(default_factory=lambda: np.empty(0))
    location: np.ndarray = field(default_factory=lambda: np.empty(0))

    def reference_mask(self, time: np.ndarray) -> np.ndarray:
        """``(T,)`` the samples of the reference stretch."""
        reference = (time >= self.warmup_s) & (time < self.reference_end_s)
        if not reference.any():
            raise ValueError(
                f"no sample lies in the reference stretch [{self.warmup_s}, "
                f"{self.reference_end_s}) s"
            )
        return reference

    def reference_bounds(self, time: np.ndarray) -> tuple[int, int]:
        """First and end sample of the reference stretch (its samples are consecutive)."""
        samples = np.flatnonzero(self.reference_mask(time))
        return int(samples[0]), int(samples[-1]) + 1

    def fault_free(self, labels: np.ndarray, time: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The episodes whose reference stretch is fault-free ``(E,)``, and their fault-free
        samples after it ``(E, T)``: what ``fit`` learns from."""
        quiet = np.asarray(labels) == 0
        usable = quiet[:, self.reference_mask(time)].all(axis=1)
        later = quiet & usable[:, None] & (time >= self.reference_end_s)[None, :]
        if not later.any():
            raise ValueError(
                "fit needs training episodes fault-free through the reference stretch "
                f"(to {self.reference_end_s} s) and beyond"
            )
        return usable, later

    def fit(self, residuals: np.ndarray, time: np.ndarray, later: np.ndarray) -> np.ndarray:
        """Weights (least squares of each ``later`` sample on its run's reference level) and
        locations (median of ``r - w L`` over those samples); returns those samples ``(R, N)``
        float32, one residual's contiguous, for a caller that wants their spread."""
        rows = np.flatnonzero(later.any(axis=1))
        level = residuals[:, self.reference_mask(time)][rows].mean(axis=1, dtype=np.float64)
        counts = later[rows].sum(axis=1).astype(np.float64)  # (E',)
        sums = np.stack([residuals[e][later[e]].sum(axis=0, dtype=np.float64) for e in rows])
        n = counts.sum()
        mean_r = sums.sum(axis=0) / n
        mean_level = (counts[:, None] * level).sum(axis=0) / n
        covariance = (level * sums).sum(axis=0) / n - mean_level * mean_r
        variance = (counts[:, None] * level**2).sum(axis=0) / n - mean_level**2
        ratio = np.divide(covariance, variance, out=np.zeros_like(covariance), where=variance > 0)
        self.weight = np.clip(ratio, 0.0, 1.0)
        samples = np.concatenate(
            [
                (residuals[e][later[e]] - self.weight * level[k]).astype(np.float32).T
                for k, e in enumerate(rows)
            ],
            axis=1,
        )
        if not np.all(np.isfinite(samples)):
            raise ValueError("the fault-free training residuals must be finite")
        self.location = np.median(samples, axis=1).astype(np.float64)
        return samples

    def deviation(self, residuals: np.ndarray, time: np.ndarray) -> np.ndarray:
        """``d = r - w L - mu`` ``(E, T, R)`` float32, in the residuals' units (causal).  A
        non-finite sample outside the reference stretch is non-finite in ``d`` alone."""
        residuals = np.asarray(residuals, dtype=np.float64)
        reference = self.reference_mask(time)
        level = np.cumsum(np.where(reference[None, :, None], residuals, 0.0), axis=1)
        level /= np.maximum(np.cumsum(reference), 1)[None, :, None]
        return (residuals - self.weight * level - self.location).astype(np.float32)


def cusum(z: np.ndarray, drift: float) -> np.ndarray:
    """Two-sided CUSUM along axis 1 of ``z`` ``(E, T, R)``: ``max(g+, g-)`` with
    ``g+ = max(0, g+ + z - drift)``, ``g- = max(0, g- - z - drift)``, both starting at 0."""
    steps = np.ascontiguousarray(np.moveaxis(z, 1, 0))  # (T, E, R): one row per sample
    up = np.zeros(steps.shape[1:], dtype=steps.dtype)
    down = np.zeros_like(up)
    out = np.empty_like(steps)
    for t, row in enumerate(steps):
        up += row
        up -= drift
        np.maximum(up, 0.0, out=up)
        down -= row
        down -= drift
        np.maximum(down, 0.0, out=down)
        np.maximum(up, down, out=out[t])
    return np.moveaxis(out, 0, 1)
