"""A fault's size from the residuals, for the class any isolator names.

Input and process faults are what the Inverse Simulation estimates, so once an isolator has
named one, the InvSim residuals of that class are its size, whatever method named it:

* a voltage fault (V) is the deviation of ``input.voltage_<side>:invsim_encoder-measured``;
* a torque fault (N m) is the summed deviation of its side's
  ``process.torque_<k>:invsim_imu-forward``: the body sees only a side's sum, which the IMU
  InvSim splits evenly, so a fault of m on one wheel reads m, and one of m on each wheel of the
  side reads 2m.

The deviation is the residual against its run's own early level (:class:`RunLevel`, fitted on
the training's fault-free samples), averaged over the last ``response_window_s``.  A gain fault
reads as its present additive equivalent.  Sensor classes get NaN: a sensor fault's size is in
its own channel's unit and no residual reads it alone (a forward residual of a channel holds
the model's error as well as the fault).  The estimate is only as good as the residuals: a
fault that starts before the suite's nominal fit can tell it from normal behaviour (about
6.5 s into a run, ``rover_fdir_env.nominal_fit``) is partly learnt as normal and reads short,
or even with the wrong sign.  :class:`MagnitudeEstimator` is what every built-in
isolator puts in ``IsolatorOutput.magnitude``; a user's isolator can use it the same way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rover_fdir_env.fault_classes import FAULT_CLASSES, MERGED_MODES
from rover_fdir_env.faults import PAIRED_TORQUES
from rover_fdir_env.plumbing import is_finite_number

from .protocol import Episodes, IsolatorOutput, ProbabilisticIsolator
from .run_level import RunLevel, chunks, sample_period, window_mean, window_sum

VOLTAGE_ESTIMATE = "invsim_encoder-measured"
TORQUE_ESTIMATE = "invsim_imu-forward"
"""The residuals whose deviation is a voltage or torque fault's size (see the module docstring)."""


def class_magnitude(fault_mode: str, magnitude: float) -> float:
    """What :class:`MagnitudeEstimator` should read for a fault of ``magnitude`` on
    ``fault_mode``: the magnitude itself, but for a torque fault on a whole side
    (``process.torque_left``, ``..._right``: ``magnitude`` on each of its two wheels), which the
    side's sum reads twice."""
    location, _, channel = fault_mode.partition(".")
    if location == "process":
        return len(PAIRED_TORQUES.get(channel, (channel,))) * magnitude
    return magnitude


def magnitude_rows(names: Sequence[str]) -> dict[int, list[int]]:
    """Per input or process class (index into ``FAULT_CLASSES``), the residuals whose summed
    deviation is its size (classes whose residuals are missing from ``names`` get none)."""
    rows = {}
    for c, fault in enumerate(FAULT_CLASSES):
        if fault.startswith("input."):
            wanted = [f"{fault}:{VOLTAGE_ESTIMATE}"]
        elif fault.startswith("process."):
            modes = [m for m, merged in MERGED_MODES.items() if merged == fault] or [fault]
            wanted = [f"{mode}:{TORQUE_ESTIMATE}" for mode in modes]
        else:
            continue
        if all(name in names for name in wanted):
            rows[c] = [list(names).index(name) for name in wanted]
    return rows


@dataclass(frozen=True)
class MagnitudeConfig:
    """Settings of :class:`MagnitudeEstimator` (s): the reference stretch
    ``[warmup_s, reference_end_s)`` that fixes each run's level, and the average that makes the
    size.  The defaults are the analytic baseline's."""

    warmup_s: float = 1.0
    reference_end_s: float = 3.0
    response_window_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("warmup_s", "reference_end_s", "response_window_s"):
            value = getattr(self, name)
            if not is_finite_number(value):
                raise ValueError(f"MagnitudeConfig.{name} must be a finite number, got {value!r}")
        if not 0.0 <= self.warmup_s < self.reference_end_s:
            raise ValueError(
                "MagnitudeConfig needs 0 <= warmup_s < reference_end_s, got "
                f"warmup_s={self.warmup_s!r}, reference_end_s={self.reference_end_s!r}"
            )
        if self.response_window_s <= 0.0:
            raise ValueError(
                f"MagnitudeConfig.response_window_s must be > 0, got {self.response_window_s!r}"
            )


class MagnitudeEstimator:
    """Fault sizes of input and process classes from their InvSim residuals (module
    docstring): ``fit`` on the training episodes, then ``estimate`` for the classes named."""

    def __init__(self, config: MagnitudeConfig | None = None) -> None:
        self.config = config or MagnitudeConfig()
        self.residual_names: tuple[str, ...] = ()  # empty until fitted
        self.rows: dict[int, list[int]] = {}  # class -> its residuals among ``columns``
        self.columns = np.empty(0, dtype=np.int64)  # the residuals read, into residual_names
        self.level = RunLevel(self.config.warmup_s, self.config.reference_end_s)
        self.sample_period = 0.0  # s, the training's

    def fit(self, train: Episodes) -> None:
        """Find the InvSim residuals of each class and fit their run levels on the fault-free
        training samples (a suite without them estimates nothing: every size is NaN)."""
        names = tuple(train.residual_names)
        by_name = magnitude_rows(names)
        self.columns = np.array(sorted({r for rows in by_name.values() for r in rows}), int)
        position = {int(r): k for k, r in enumerate(self.columns)}
        self.rows = {c: [position[r] for r in rows] for c, rows in by_name.items()}
        time = np.asarray(train.time, dtype=np.float64)
        self.sample_period = sample_period(time)
        if self.columns.size:
            _, later = self.level.fault_free(train.labels, time)
            self.level.fit(np.asarray(train.residuals)[..., self.columns], time, later)
        self.residual_names = names

    def estimate(self, arrays: Episodes, classes: np.ndarray) -> np.ndarray:
        """``(E, T)`` the size of the class named at each sample (``classes``, indices into
        ``FAULT_CLASSES``), in its own unit; NaN for a sensor class, and while a non-finite
        residual (a failed InvSim estimate) is in the averaging window."""
        if tuple(arrays.residual_names) != self.residual_names or not self.residual_names:
            raise ValueError("MagnitudeEstimator.estimate needs the residuals it was fitted on")
        residuals = np.asarray(arrays.residuals)
        classes = np.asarray(classes)
        if classes.shape != residuals.shape[:2]:
            raise ValueError(
                f"classes must be (episodes, samples) = {residuals.shape[:2]}, got {classes.shape}"
            )
        time = np.asarray(arrays.time, dtype=np.float64)
        if not math.isclose(sample_period(time), self.sample_period, rel_tol=1e-6):
            raise ValueError(
                f"MagnitudeEstimator.estimate needs the training's sample period "
                f"{self.sample_period} s, got {sample_period(time)} s"
            )
        n_response = max(1, round(self.config.response_window_s / self.sample_period))
        size = np.full(classes.shape, np.nan)
        if not self.columns.size:
            return size
        for part in chunks(len(residuals)):
            deviation = self.level.deviation(residuals[part][..., self.columns], time)
            finite = np.isfinite(deviation)
            means = window_mean(np.where(finite, deviation, 0.0).astype(np.float32), n_response)
            means[window_sum(~finite, n_response)[0] > 0] = np.nan
            for c, rows in self.rows.items():
                sums = means[..., rows].sum(axis=-1)
                size[part] = np.where(classes[part] == c, sums, size[part])
        return size


def probability_output(isolator: ProbabilisticIsolator, arrays: Episodes) -> IsolatorOutput:
    """The output of an isolator read off class probabilities: its detection score, the most
    probable class at each sample and that class's size from the isolator's fitted
    ``magnitudes`` (:class:`MagnitudeEstimator`).  One home for ``features``, ``supervised`` and
    ``ensemble``."""
    score, probabilities = isolator.class_probabilities(arrays)
    classes = probabilities.argmax(axis=-1)
    return IsolatorOutput(score, classes, isolator.magnitudes.estimate(arrays, classes))
