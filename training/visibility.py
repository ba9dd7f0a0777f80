"""Which test faults the residuals show at all: the buried-faults criterion, per episode.

A fault is **visible** when some residual's response to it stands out of that residual's
nominal variation.  The episode is simulated again without its fault (the same seed gives the
same noise, mismatch, load and path, so the difference is the fault's alone; the twin must
reproduce the stored residuals before the onset, which is checked).  A residual's response is
the mean difference over ``RESPONSE_WINDOW_S`` [2 s] from ``RESPONSE_DELAY_S`` [0.5 s] after
the onset; its nominal spread is the robust standard deviation (1.4826 x MAD) of a 2-s window
mean minus its run's own 1.0-2.5 s level, over the fault-free episodes of the same set.  The
fault's **visibility** is the largest response over spread of all residuals; it is visible at
``VISIBLE_RATIO`` [5] or more.  This is the measurement of ``../shared/tools/buried_faults.py``
(the robust-residuals issue's) on the datasets' samples.

Why the benchmark reports it: a buried fault is one no isolator can be expected to name (in
the quick split the built-in methods isolate 3-24 of its 87, at most 0.28), so the share of
buried faults bounds every method's accuracy, and the accuracy on visible faults is what a
method makes of what the residuals show.  Buried faults come from the physics, not from a
method: ramps of the motion-capture position (2-15 mm over 2-10 s, a drift of 0.2-7.5 mm/s,
below the 2-3 mm/s to which the accelerometer knows the velocity over a second), gain faults on
a channel that stays near zero after the onset (accelerations along or across the body while
the rover drives straight at constant speed), and the smallest faults.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from tqdm import tqdm

from rover_fdir_env.fault_classes import NO_FAULT
from rover_fdir_env.simulation import simulate_means
from rover_fdir_env.timing import KERNEL_STEP
from training.datasets import (
    DatasetConfig,
    EpisodeArrays,
    episode_scenario,
    suite_config,
)

VISIBLE_RATIO = 5.0
"""A fault whose best response is at least this many nominal spreads is visible."""
RESPONSE_DELAY_S = 0.5  # from the onset to the response window's start
RESPONSE_WINDOW_S = 2.0  # the response window, and each nominal window
REFERENCE_S = (1.0, 2.5)  # a fault-free run's own level, subtracted from its windows
FIRST_WINDOW_S = 3.0  # the nominal windows start here (the earliest onset)
FAILED_ESTIMATE = 1e6  # a non-finite residual reads as this (as the tool has it)
TWIN_BATCH = 64  # twins simulated per batch
MIN_NOMINAL_RUNS = 8  # fault-free episodes a set needs to give its own nominal spread


def visible(visibility: np.ndarray) -> np.ndarray:
    """Which faults are visible: at least ``VISIBLE_RATIO`` (NaN, a fault-free episode, is
    not)."""
    return np.asarray(visibility) >= VISIBLE_RATIO


def _samples(seconds: float, period_s: float) -> int:
    return int(round(seconds / period_s))


def _readable(residuals: np.ndarray) -> np.ndarray:
    """float64 residuals, a failed estimate (NaN, inf) read as +-``FAILED_ESTIMATE``."""
    values = np.asarray(residuals, dtype=np.float64)
    return np.nan_to_num(
        values, nan=FAILED_ESTIMATE, posinf=FAILED_ESTIMATE, neginf=-FAILED_ESTIMATE
    )


def nominal_window_spread(residuals: np.ndarray, period_s: float) -> np.ndarray:
    """``(R,)`` robust spread of 2-s window means of fault-free runs ``(E, T, R)``, each
    window minus its run's level over ``REFERENCE_S``; windows start at ``FIRST_WINDOW_S``,
    every 2 s, the last ending before the run's end (as the issue's tool has them); a failed
    estimate reads as ``FAILED_ESTIMATE``, so it widens the spread instead of making it NaN."""
    runs = _readable(residuals)
    width = _samples(RESPONSE_WINDOW_S, period_s)
    reference = runs[:, _samples(REFERENCE_S[0], period_s) : _samples(REFERENCE_S[1], period_s)]
    starts = range(_samples(FIRST_WINDOW_S, period_s), runs.shape[1] - width, width)
    if len(runs) == 0 or not starts:
        raise ValueError("nominal_window_spread needs fault-free runs longer than 5 s")
    level = reference.mean(axis=1, keepdims=True)
    windows = np.concatenate(
        [runs[:, start : start + width].mean(axis=1, keepdims=True) - level for start in starts],
        axis=1,
    ).reshape(-1, runs.shape[2])
    deviation = np.abs(windows - np.median(windows, axis=0))
    return 1.4826 * np.median(deviation, axis=0) + 1e-12


def response_ratio(
    faulty: np.ndarray,
    clean: np.ndarray,
    onset_s: float,
    time: np.ndarray,
    spread: np.ndarray,
) -> float:
    """The largest ``|mean response| / spread`` over the residuals ``(T, R)`` of one run and
    its fault-free twin, in the response window after ``onset_s`` (0 when none fits)."""
    period_s = float(time[1] - time[0])
    first = int(math.ceil((onset_s + RESPONSE_DELAY_S) / period_s - 1e-9))  # 5.5/0.1 is 55
    stop = min(len(time), first + _samples(RESPONSE_WINDOW_S, period_s))
    if stop <= first:
        return 0.0
    difference = _readable(faulty[first:stop]) - _readable(clean[first:stop])
    return float(np.max(np.abs(difference.mean(axis=0)) / spread))


def fault_visibility(
    config: DatasetConfig,
    arrays: EpisodeArrays,
    nominal_residuals: np.ndarray | None = None,
    progress: bool = False,
) -> np.ndarray:
    """``(E,)`` each faulty episode's visibility (NaN for a fault-free one) of a dataset made
    with ``config``, its fault-free twins simulated in batches (module docstring).

    The nominal spread comes from the set's own fault-free episodes where it holds at least
    :data:`MIN_NOMINAL_RUNS`, else from ``nominal_residuals`` ``(E', T, R)`` (the benchmark
    passes its fault-free validation driving: a test condition may hold no fault-free run).
    """
    faulty = np.array([e["fault_class"] != NO_FAULT for e in arrays.episodes])
    period_s = float(arrays.time[1] - arrays.time[0])
    if (~faulty).sum() >= MIN_NOMINAL_RUNS:
        nominal_residuals = arrays.residuals[~faulty]
    elif nominal_residuals is None:
        raise ValueError(
            f"fault_visibility needs {MIN_NOMINAL_RUNS} fault-free episodes for the nominal "
            f"spread; the set holds {(~faulty).sum()} and no nominal_residuals were given"
        )
    spread = nominal_window_spread(nominal_residuals, period_s)
    visibility = np.full(len(faulty), np.nan)
    indices = np.flatnonzero(faulty)
    batches = range(0, len(indices), TWIN_BATCH)
    for start in tqdm(batches, desc="fault-free twins", unit="batch", disable=not progress):
        chunk = indices[start : start + TWIN_BATCH]
        twins = [
            dataclasses.replace(
                episode_scenario(config, int(arrays.episodes[k]["episode"])), faults=()
            )
            for k in chunk
        ]
        means, _ = simulate_means(twins, config.stride, suite_config(config), KERNEL_STEP)
        for k, clean in zip(chunk, means.astype(np.float32), strict=True):
            onset_s = float(arrays.episodes[k]["onset"])
            before = arrays.time < onset_s  # a sample ends at its time: wholly before the onset
            if not np.array_equal(arrays.residuals[k][before], clean[before], equal_nan=True):
                raise RuntimeError(
                    f"episode {arrays.episodes[k]['episode']}: its fault-free twin does not "
                    "reproduce it before the onset; the dataset was not made with this config"
                )
            visibility[k] = response_ratio(arrays.residuals[k], clean, onset_s, arrays.time, spread)
    return visibility
