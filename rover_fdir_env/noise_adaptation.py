"""Observations that do not read noisier sensors as faults: each run scaled by its noise ratio.

A policy trained at one sensor-noise level sees every noise-dominated residual larger at twice
the noise, and an MLP cannot know that is not a fault: the DQN of ``rl_from_reward`` raised 64
false alarms per hour on the quick benchmark's ``double_noise`` condition, where the isolators
that adapt to the run's noise (``classifiers.noise_level``) raised 0-4; with this adaptation 0
(0.9 on the default run).  With ``nominal_noise=`` the env adapts the same way, step by step:

* **level**: per residual, the RMS of the changes between consecutive decision steps from the
  reference window's first step up to the current one, frozen at the window's end
  (``[1 s, 3 s)`` by default: after the estimators' first second, before the benchmark's
  earliest onset), over the median of that RMS for unit Gaussian changes;
* **ratio**: the median over the residuals of that level against the training runs' nominal
  level (:class:`NominalNoise`), at least 1; 1 until the first change is measured;
* the observed residual is ``centre + (residual - centre) / ratio``, ``centre`` being the
  training runs' median: a run's typical values stay where the policy learnt them, its
  deviations shrink by its noise ratio.

This is :func:`classifiers.noise_level.noise_ratio`, computed causally as the steps arrive
(:class:`RunNoiseRatio`), so the env and the offline replay of a policy
(``classifiers.policies``) scale alike; the tests check the two against each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import gammaincinv

REFERENCE_S = (1.0, 3.0)
"""The window [s] whose step-to-step changes measure a run's noise (the isolators' default)."""
NOISE_INVARIANT_GROUPS = ("noise",)
"""Residual groups whose spread does not grow with the sensors' noise: the sensor noise levels
(``noise.<channel>:measured-early``, :mod:`~rover_fdir_env.sensor_noise_level`) are each
sensor's level relative to its own early level, so they read the same at any noise."""


def measures_noise_ratio(residual_names: tuple[str, ...] | list[str]) -> np.ndarray:
    """``(R,)`` bool: the residuals a run's noise ratio is measured on, all but those of
    :data:`NOISE_INVARIANT_GROUPS`.  Their level stays at 1 when the sensors are noisier, so
    counted in the ratio's median they pulled it down: with the sensor noise levels on, 6 of the
    12 residuals that move in the reference window are noise levels (the nominal fit holds the
    others at 0 until 4.5 s), and at twice the noise the ratio came out 1.45 instead of 2.0, which
    left the noise-dominated residuals 1.4 times as noisy as the isolators had learnt (quick
    benchmark, ``double_noise``: the analytic scheme alarmed in 12 of 27 fault-free runs, 1
    without the levels and 1 with them left out of the ratio; 2026-12-24)."""
    return np.array(
        [name.split(".", 1)[0] not in NOISE_INVARIANT_GROUPS for name in residual_names]
    )


def ratio_levels(levels: np.ndarray, residual_names: tuple[str, ...] | list[str]) -> np.ndarray:
    """``(R,)`` nominal ``levels`` where a run's noise ratio reads them: finite, positive and of
    a residual :func:`measures_noise_ratio` keeps; NaN elsewhere (the ratio leaves those out)."""
    if len(residual_names) != levels.shape[-1]:
        raise ValueError(f"{len(residual_names)} residual names for {levels.shape[-1]} levels")
    measured = measures_noise_ratio(residual_names) & np.isfinite(levels) & (levels > 0.0)
    return np.where(measured, levels, np.nan)


@dataclass(frozen=True)
class NominalNoise:
    """What fault-free training runs read, per residual: the reference for noise adaptation.

    ``levels`` are the medians over those runs of their frozen noise levels (RMS of the changes
    between decision steps over ``reference_s``, in the residual's unit; NaN for a residual
    that does not move from step to step), ``centres`` their residuals' medians; both follow
    ``residual_names`` and hold for residuals sampled every ``decision_period`` [s].
    """

    residual_names: tuple[str, ...]
    levels: tuple[float, ...]
    centres: tuple[float, ...]
    decision_period: float = 0.1
    reference_s: tuple[float, float] = REFERENCE_S

    def __post_init__(self) -> None:
        n = len(self.residual_names)
        for name in ("levels", "centres"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"NominalNoise.{name} holds {len(getattr(self, name))} values for "
                    f"{n} residual_names"
                )
        if not all(math.isfinite(c) for c in self.centres):
            raise ValueError("NominalNoise.centres must be finite")
        if not all(math.isnan(v) or (math.isfinite(v) and v > 0.0) for v in self.levels):
            raise ValueError("NominalNoise.levels must be positive and finite, or NaN")
        if not (math.isfinite(self.decision_period) and self.decision_period > 0.0):
            raise ValueError(
                f"NominalNoise.decision_period must be > 0 s, got {self.decision_period!r}"
            )
        start, stop = self.reference_s
        if not (0.0 <= start < stop and math.isfinite(stop)):
            raise ValueError(
                f"NominalNoise.reference_s must be (start, stop) with 0 <= start < stop [s], "
                f"got {self.reference_s!r}"
            )

    @classmethod
    def from_runs(
        cls,
        residuals: np.ndarray,
        residual_names: tuple[str, ...],
        decision_period: float,
        reference_s: tuple[float, float] = REFERENCE_S,
    ) -> NominalNoise:
        """From fault-free runs' residuals ``(E, T, R)`` sampled every ``decision_period``."""
        start, stop = reference_window(reference_s, decision_period)
        if residuals.ndim != 3 or len(residuals) == 0 or residuals.shape[1] < stop:
            raise ValueError(
                f"NominalNoise.from_runs needs fault-free runs (E, T, R) of at least {stop} "
                f"steps, got shape {residuals.shape}"
            )
        changes = np.diff(residuals[:, start:stop].astype(np.float64), axis=1)
        rms = np.sqrt(np.mean(changes**2, axis=1)) / median_gaussian_rms(stop - start - 1)
        levels = ratio_levels(np.median(rms, axis=0), residual_names)
        centres = np.nan_to_num(_column_medians(residuals))
        return cls(
            tuple(residual_names),
            tuple(float(v) for v in levels),
            tuple(float(c) for c in centres),
            float(decision_period),
            (float(reference_s[0]), float(reference_s[1])),
        )


MEDIAN_COLUMNS = 8
"""Residuals whose medians :func:`_column_medians` takes at a time."""


def _column_medians(residuals: np.ndarray) -> np.ndarray:
    """Each residual's median over every step of every run ``(E, T, R)``, in float64, a few
    residuals at a time: all of them at once took about 4x the runs' float32 memory (9 GB of
    the default benchmark's 16,384 training runs)."""
    flat = np.reshape(residuals, (-1, residuals.shape[-1]))
    return np.concatenate(
        [
            np.median(flat[:, first : first + MEDIAN_COLUMNS].astype(np.float64), axis=0)
            for first in range(0, flat.shape[1], MEDIAN_COLUMNS)
        ]
    )


def reference_window(reference_s: tuple[float, float], period_s: float) -> tuple[int, int]:
    """The reference window in decision steps ``[start, stop)``."""
    return int(round(reference_s[0] / period_s)), int(round(reference_s[1] / period_s))


def median_gaussian_rms(changes: np.ndarray | int) -> np.ndarray:
    """The median RMS of ``changes`` unit Gaussian changes (0.67 for one, 0.98 for 19; at least
    one change)."""
    changes = np.maximum(changes, 1)
    chi2_median = 2.0 * gammaincinv(changes / 2.0, 0.5)  # scipy.stats.chi2.median's own formula
    return np.sqrt(chi2_median / changes)


class RunNoiseRatio:
    """The noise ratio of ``n_envs`` runs, one decision step at a time (module docstring); rows
    restart one by one (:meth:`reset`)."""

    def __init__(self, n_envs: int, nominal: NominalNoise) -> None:
        self.start, self.stop = reference_window(nominal.reference_s, nominal.decision_period)
        self.moving = np.flatnonzero(np.isfinite(nominal.levels))
        self.levels = np.asarray(nominal.levels)[self.moving]
        self.centres = np.asarray(nominal.centres)
        self.previous = np.zeros((n_envs, len(self.moving)))
        self.squares = np.zeros((n_envs, len(self.moving)))
        self.ratio = np.ones(n_envs)
        self.steps = np.zeros(n_envs, dtype=np.int64)  # steps seen since the row's reset

    def reset(self, rows: np.ndarray | slice = slice(None)) -> None:
        """Forget the past of runs ``rows`` (a new episode starts there)."""
        self.previous[rows] = self.squares[rows] = 0.0
        self.ratio[rows] = 1.0
        self.steps[rows] = 0

    def update(self, values: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Take the next step's residuals ``values`` ``(n_envs, R)`` on ``rows`` (bool mask; all
        by default) and return every row's values scaled by its ratio ``(n_envs, R)``."""
        values = np.asarray(values, dtype=np.float64)
        rows = np.arange(len(self.steps)) if rows is None else np.flatnonzero(rows)
        step = self.steps[rows]
        current = values[rows][:, self.moving]
        measuring = (step > self.start) & (step < self.stop)
        change = current - self.previous[rows]
        self.squares[rows[measuring]] += change[measuring] ** 2
        self.previous[rows] = current
        measured = rows[step > self.start]
        if len(measured) and len(self.moving):
            n_changes = np.minimum(self.steps[measured], self.stop - 1) - self.start
            rms = np.sqrt(self.squares[measured] / n_changes[:, None])
            level = rms / median_gaussian_rms(n_changes)[:, None] / self.levels
            median = np.median(level, axis=1)  # NaN where a level is: read as unmeasured
            self.ratio[measured] = np.where(np.isnan(median), 1.0, np.maximum(median, 1.0))
        self.steps[rows] += 1
        return self.centres + (values - self.centres) / self.ratio[:, None]
