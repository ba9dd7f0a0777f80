"""Detection and isolation metrics per episode, in the style of the DX competitions.

Every diagnoser (the analytic baseline, the supervised classifier, the RL policy) is scored the
same way: for each episode an :class:`EpisodeRecord` holds the time grid, the per-step decision
(``no_fault``, ``unknown`` or a fault class) and the truth (fault classes, onset).  The rules:

* **false alarm**: a decision other than ``no_fault`` while no fault acts (before the onset, or
  anywhere in a fault-free episode).  ``false_alarm_rate`` is the fraction of episodes with one;
  ``false_alarms_per_hour`` counts alarm onsets (rising edges) per hour of fault-free driving.
* **detection**: the first step at or after the onset whose decision is not ``no_fault``;
  ``missed_detection_rate`` is the fraction of faulty episodes with none.  The delay is measured
  only where the diagnoser was quiet at the onset (an alarm latched before the fault is a false
  alarm, not a zero delay); ``n_delay_undefined`` counts the others.
* **isolation**: the diagnosed set (the decision's class, or ``diagnosed_sets`` where given) must
  equal the true set and stay equal to the end; the isolation time is the start of that final
  stretch.  Its delay, like the detection's, is undefined where that set was already held
  before the onset (a false alarm that named the fault is no zero delay); the episode still
  counts as isolated, by its final diagnosis.  ``isolation_accuracy`` is the fraction of
  faulty episodes isolated that way;
  ``classification_accuracy`` also counts fault-free episodes that end at ``no_fault``.
* **classification error**: the Hamming distance between the final diagnosed and true sets.

Delays are in seconds; undefined figures (no episode to average) are ``None``.  Every rate comes
with its 95 % interval (``<name>_ci95``, ``[low, high]``): Wilson's for a share of episodes,
Garwood's exact Poisson interval for alarms per hour.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest, chi2
from sklearn.metrics import confusion_matrix

from rover_fdir_env.diagnosis import CORRECT, FALSE_ALARM, step_outcomes
from rover_fdir_env.fault_classes import CLASSES_WITH_NO_FAULT, FAULT_CLASSES, NO_FAULT

UNKNOWN = "unknown"
DECISION_LABELS: tuple[str, ...] = (*CLASSES_WITH_NO_FAULT, UNKNOWN)
"""Columns of the confusion matrix: no fault, every class, unknown."""


def wilson_interval(successes: int, trials: int) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion (``(nan, nan)`` without trials)."""
    if trials == 0:
        return math.nan, math.nan
    interval = binomtest(int(successes), int(trials)).proportion_ci(0.95, method="wilson")
    return float(interval.low), float(interval.high)


def poisson_rate_interval(events: int, exposure: float) -> tuple[float, float]:
    """95 % exact (Garwood) interval of a rate: ``events`` counted over ``exposure`` (e.g. h)."""
    if exposure <= 0:
        return math.nan, math.nan
    low = 0.0 if events == 0 else chi2.ppf(0.025, 2 * events) / 2.0
    high = chi2.ppf(0.975, 2 * events + 2) / 2.0
    return float(low / exposure), float(high / exposure)


def share_with_interval(flags: Sequence[bool]) -> tuple[float | None, list[float] | None]:
    """A share of episodes and its Wilson interval (None, None without episodes)."""
    if not flags:
        return None, None
    return float(np.mean(flags)), list(wilson_interval(int(sum(flags)), len(flags)))


@dataclass(frozen=True)
class EpisodeRecord:
    """One scored episode.

    ``decisions`` ``(T,)`` holds ``no_fault``, ``unknown`` or a name of
    :data:`~rover_fdir_env.fault_classes.FAULT_CLASSES` per step of ``time`` ``(T,)`` [s].
    ``true_classes`` is empty for a fault-free episode; ``onset`` [s] is then None.
    ``diagnosed_sets`` ``(T, C)`` (bool over ``FAULT_CLASSES``), when given, is the diagnosed
    fault set per step (multiple faults); otherwise the set is the decision's class, if any.
    """

    time: np.ndarray
    decisions: np.ndarray
    true_classes: tuple[str, ...] = ()
    onset: float | None = None
    diagnosed_sets: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "time", np.asarray(self.time, dtype=np.float64))
        object.__setattr__(self, "decisions", np.asarray(self.decisions, dtype=str))
        object.__setattr__(self, "true_classes", tuple(self.true_classes))
        if self.time.ndim != 1 or self.decisions.shape != self.time.shape:
            raise ValueError("EpisodeRecord.time and .decisions must be (T,) arrays of one length")
        if not np.all(np.diff(self.time) > 0):  # so the fault-free steps are a prefix
            raise ValueError("EpisodeRecord.time must increase from step to step")
        unknown = set(np.unique(self.decisions)) - set(DECISION_LABELS)
        if unknown:
            raise ValueError(f"EpisodeRecord.decisions holds unknown labels {sorted(unknown)}")
        if set(self.true_classes) - set(FAULT_CLASSES):
            raise ValueError(
                f"EpisodeRecord.true_classes must be FAULT_CLASSES names, got {self.true_classes}"
            )
        if bool(self.true_classes) != (self.onset is not None):
            raise ValueError("EpisodeRecord.onset is needed exactly when there is a true fault")
        if self.diagnosed_sets is not None and np.shape(self.diagnosed_sets) != (
            len(self.time),
            len(FAULT_CLASSES),
        ):
            raise ValueError(f"EpisodeRecord.diagnosed_sets must be (T, {len(FAULT_CLASSES)})")

    @property
    def faulty(self) -> bool:
        """Whether a fault acts in the episode."""
        return bool(self.true_classes)

    @property
    def true_label(self) -> str:
        """The row of the confusion matrix: ``no_fault``, the class, or (several faults) the
        first class."""
        return self.true_classes[0] if self.faulty else NO_FAULT

    def fault_free_mask(self) -> np.ndarray:
        """Steps at which no fault acts."""
        return np.ones(len(self.time), bool) if self.onset is None else self.time < self.onset

    def fault_free_s(self) -> float:
        """Fault-free driving time [s]: the fault-free steps times the median step."""
        dt = float(np.median(np.diff(self.time))) if len(self.time) > 1 else 0.0
        return float(np.sum(self.fault_free_mask())) * dt

    def diagnosed(self) -> np.ndarray:
        """``(T, C)`` diagnosed fault set per step."""
        if self.diagnosed_sets is not None:
            return np.asarray(self.diagnosed_sets, dtype=bool)
        return self.decisions[:, None] == np.array(FAULT_CLASSES)[None, :]

    def true_set(self) -> np.ndarray:
        """``(C,)`` the true fault set."""
        return np.isin(np.array(FAULT_CLASSES), self.true_classes)


@dataclass(frozen=True)
class EpisodeScore:
    """What one episode contributes (delays in s, None where undefined)."""

    false_alarm: bool
    false_alarm_events: int
    fault_free_s: float
    detected: bool | None  # None for a fault-free episode
    detection_delay_s: float | None
    isolated: bool | None
    isolation_delay_s: float | None
    hamming: int
    final_label: str


def score_episode(record: EpisodeRecord) -> EpisodeScore:
    """Score one episode by the rules of the module docstring, built on the per-step outcomes of
    :func:`rover_fdir_env.diagnosis.step_outcomes` (the env's tasks reward the same outcomes)."""
    time = record.time
    alarm = record.decisions != NO_FAULT
    quiet = record.fault_free_mask()
    rising = alarm & ~np.concatenate([[False], alarm[:-1]])
    sets = record.diagnosed()
    truth = record.true_set()
    outcomes = step_outcomes(alarm, sets, truth[None, :] & ~quiet[:, None])
    false_alarms = outcomes == FALSE_ALARM
    hamming = int(np.sum(sets[-1] != truth)) if len(time) else int(truth.sum())
    detected = isolated = None
    detection_delay = isolation_delay = None
    if record.faulty:
        after = ~quiet
        hits = np.flatnonzero(alarm & after)
        detected = bool(hits.size)
        first_after = int(np.argmax(after)) if after.any() else len(time)
        quiet_at_onset = first_after == 0 or not alarm[first_after - 1]
        if detected and quiet_at_onset:
            detection_delay = float(time[hits[0]] - record.onset)
        right = outcomes == CORRECT
        isolated = bool(right[-1]) if len(time) else False
        if isolated:
            wrong = np.flatnonzero(~right)
            start = wrong[-1] + 1 if wrong.size else 0
            held_before_onset = (
                start == first_after > 0
                and alarm[first_after - 1]
                and bool(np.array_equal(sets[first_after - 1], truth))
            )
            if not held_before_onset:
                isolation_delay = max(0.0, float(time[start] - record.onset))
    return EpisodeScore(
        false_alarm=bool(np.any(false_alarms)),
        false_alarm_events=int(np.sum(rising & false_alarms)),
        fault_free_s=record.fault_free_s(),
        detected=detected,
        detection_delay_s=detection_delay,
        isolated=isolated,
        isolation_delay_s=isolation_delay,
        hamming=hamming,
        final_label=str(record.decisions[-1]) if len(time) else NO_FAULT,
    )


def _summary(values: Sequence[float], prefix: str) -> dict[str, float | None]:
    if not values:
        return {f"mean_{prefix}_s": None, f"median_{prefix}_s": None, f"p95_{prefix}_s": None}
    array = np.asarray(values, dtype=np.float64)
    return {
        f"mean_{prefix}_s": float(array.mean()),
        f"median_{prefix}_s": float(np.median(array)),
        f"p95_{prefix}_s": float(np.percentile(array, 95)),
    }


def evaluate(records: Sequence[EpisodeRecord]) -> dict:
    """Every metric over a set of episodes, as JSON-serialisable numbers (and the confusion
    matrix as nested lists, rows = true label, columns = :data:`DECISION_LABELS`)."""
    if not records:
        raise ValueError("evaluate needs at least one episode")
    scores = [score_episode(r) for r in records]
    faulty = [s for s in scores if s.detected is not None]
    n_faulty = len(faulty)
    detection = [s.detection_delay_s for s in faulty if s.detection_delay_s is not None]
    isolation = [s.isolation_delay_s for s in faulty if s.isolation_delay_s is not None]
    fault_free_hours = sum(s.fault_free_s for s in scores) / 3600.0
    truth = [r.true_label for r in records]
    final = [s.final_label for s in scores]
    correct = [
        (s.isolated if s.detected is not None else s.final_label == NO_FAULT) for s in scores
    ]
    matrix = confusion_matrix(truth, final, labels=list(DECISION_LABELS))
    false_alarm_rate, false_alarm_rate_ci = share_with_interval([s.false_alarm for s in scores])
    missed, missed_ci = share_with_interval([not s.detected for s in faulty])
    isolated, isolated_ci = share_with_interval([bool(s.isolated) for s in faulty])
    events = sum(s.false_alarm_events for s in scores)
    return {
        "n_episodes": len(records),
        "n_faulty": n_faulty,
        "false_alarm_rate": false_alarm_rate,
        "false_alarm_rate_ci95": false_alarm_rate_ci,
        "false_alarms_per_hour": None if fault_free_hours == 0 else events / fault_free_hours,
        "false_alarms_per_hour_ci95": (
            None if fault_free_hours == 0 else list(poisson_rate_interval(events, fault_free_hours))
        ),
        "n_false_alarm_events": events,
        "fault_free_hours": fault_free_hours,
        "missed_detection_rate": missed,
        "missed_detection_rate_ci95": missed_ci,
        "n_missed_detections": sum(1 for s in faulty if not s.detected),
        "n_delay_undefined": sum(1 for s in faulty if s.detected and s.detection_delay_s is None),
        **_summary(detection, "detection_delay"),
        "isolation_accuracy": isolated,
        "isolation_accuracy_ci95": isolated_ci,
        "n_not_isolated": sum(1 for s in faulty if not s.isolated),
        **_summary(isolation, "isolation_delay"),
        "classification_accuracy": float(np.mean(correct)),
        "mean_hamming_distance": float(np.mean([s.hamming for s in scores])),
        "confusion_labels": list(DECISION_LABELS),
        "confusion_matrix": matrix[: len(CLASSES_WITH_NO_FAULT)].tolist(),
    }


def tradeoff_curve(
    scores: Sequence[np.ndarray],
    records: Sequence[EpisodeRecord],
    thresholds: Sequence[float],
) -> dict[str, list[float | None]]:
    """Detection delay against false alarms as a threshold sweeps over per-step detection scores.

    ``scores[k]`` ``(T,)`` is episode ``k``'s detection score (the analytic baseline's
    ``detection_score``, a classifier's ``1 - p(no_fault)``); at threshold ``h`` the episode's
    decisions are "alarm" where the score reaches ``h`` (``>=``, the rule of the benchmark's own
    decisions, :func:`training.operating_point.decisions`) and from then on (latched; compared
    in float64, and a NaN score never reaches).  Only detection is swept; ``records`` give the
    time grids and the truth.

    The figures are :func:`evaluate`'s on those latched decisions, in closed form: a latched
    alarm is fixed by its first step, the first where the running maximum of the score reaches
    ``h`` (one ``searchsorted`` per episode for all thresholds), so the sweep costs no
    per-threshold scoring of every episode.  Before the onset it is one false alarm; at or after
    it, a detection after ``time[first] - onset``.
    """
    names = (
        "false_alarm_rate",
        "false_alarms_per_hour",
        "missed_detection_rate",
        "mean_detection_delay_s",
        "median_detection_delay_s",
    )
    if not records:
        raise ValueError("tradeoff_curve needs at least one episode")
    out: dict[str, list[float | None]] = {"threshold": [], **{name: [] for name in names}}
    levels = np.asarray(thresholds, dtype=np.float64)
    n_episodes = len(records)
    first = np.empty((n_episodes, len(levels)), dtype=np.int64)  # first alarm step (T: none)
    quiet_steps = np.empty(n_episodes, dtype=np.int64)  # the fault-free steps are a prefix
    lengths = np.empty(n_episodes, dtype=np.int64)
    for k, (score, record) in enumerate(zip(scores, records, strict=True)):
        score = np.asarray(score, dtype=np.float64)
        if score.shape != record.time.shape:
            raise ValueError(f"tradeoff_curve: scores[{k}] must be (T,) like its record's time")
        peak = np.maximum.accumulate(np.where(np.isnan(score), -np.inf, score))
        numbers = ~np.isnan(score)
        first_number = int(np.argmax(numbers)) if numbers.any() else len(score)
        # The first peak >= h, never at a NaN (a -inf threshold is reached at the first number).
        first[k] = np.maximum(np.searchsorted(peak, levels, side="left"), first_number)
        quiet_steps[k] = int(np.sum(record.fault_free_mask()))
        lengths[k] = len(record.time)
    fault_free_hours = sum(record.fault_free_s() for record in records) / 3600.0
    faulty = np.array([record.faulty for record in records], dtype=bool)
    for column, threshold in enumerate(levels):
        alarm_at = first[:, column]
        false_alarm = alarm_at < quiet_steps
        detected = np.maximum(alarm_at, quiet_steps) < lengths
        delays = [
            float(records[k].time[alarm_at[k]] - records[k].onset)
            for k in np.flatnonzero(faulty & detected & ~false_alarm)
        ]
        events = int(false_alarm.sum())
        out["threshold"].append(float(threshold))
        out["false_alarm_rate"].append(float(np.mean(false_alarm)))
        out["false_alarms_per_hour"].append(
            None if fault_free_hours == 0 else events / fault_free_hours
        )
        out["missed_detection_rate"].append(
            float(np.mean(~detected[faulty])) if faulty.any() else None
        )
        summary = _summary(delays, "detection_delay")
        out["mean_detection_delay_s"].append(summary["mean_detection_delay_s"])
        out["median_detection_delay_s"].append(summary["median_detection_delay_s"])
    return out
