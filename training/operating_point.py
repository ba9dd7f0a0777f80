"""The benchmark's operating point: every isolator's score turned into decisions the same way.

1. The score is held: an alarm needs ``persistence`` consecutive samples above the threshold
   (:func:`persistent`).
2. **Operating point.**  The threshold is the lowest one whose alarm onsets on the validation
   driving stay within ``target`` per hour of fault-free driving (:func:`match_alarm_rate`):
   the rate a rover operator lives with, not a share of episodes.
3. **Decisions** (:func:`decisions`): ``no_fault`` until the first alarm, then the class the
   method names at each sample (or, with ``declares_once``, the class at the alarm, latched).

One threshold per method, not one per class named: most false alarms on the validation driving
name a torque class (9 of the ensemble's 12 on the quick run), so thresholds per class, matched
jointly to the same alarm budget by coordinate search on the validation episodes, were tried.
They moved the quick run's ensemble (before the CUSUM feature of ``41b9fd4``) from 0.8875 to
0.8888: the faults a method misses peak a median 2.8 log-odds below its threshold (11 of 71
within one), so no allocation reaches them.  Nor does a sequential test on the score: on the
tuning split (``classifiers.ensemble``; 1,400 faulty episodes, default training) the ensemble
isolates 0.879 as it stands, 0.879 with its log-odds averaged over a further 0.3-1 s, and
0.859-0.876 with a CUSUM of its log-odds (drift -4 to 0) in place of the held score.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from classifiers.protocol import Episodes, IsolatorOutput
from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT
from training.metrics import EpisodeRecord


def persistent(scores: np.ndarray, persistence: int) -> np.ndarray:
    """Causal minimum of ``scores (E, T)`` over the last ``persistence`` samples."""
    padded = np.concatenate([np.full((scores.shape[0], persistence - 1), -np.inf), scores], axis=1)
    windows = np.lib.stride_tricks.sliding_window_view(padded, persistence, axis=1)
    return windows.min(axis=-1)


def fault_free_mask(arrays: Episodes) -> np.ndarray:
    """``(E, T)``: samples at which no fault acts (the whole of a fault-free episode)."""
    onsets = np.array(
        [e["onset"] if e["fault_class"] != NO_FAULT else math.inf for e in arrays.episodes]
    )
    return arrays.time[None, :] < onsets[:, None]


def fault_free_hours(arrays: Episodes) -> float:
    """Hours of fault-free driving in a set of episodes."""
    period = float(arrays.time[1] - arrays.time[0]) if len(arrays.time) > 1 else 0.0
    return float(fault_free_mask(arrays).sum()) * period / 3600.0


@dataclass(frozen=True)
class OperatingPoint:
    """A threshold matched to a false-alarm rate on validation driving."""

    threshold: float
    target_per_hour: float
    validation_hours: float
    validation_alarms: int  # alarm onsets on the validation driving at this threshold

    @property
    def validation_per_hour(self) -> float:
        """Alarms per hour on the validation driving at this threshold."""
        return self.validation_alarms / self.validation_hours


def match_alarm_rate(
    held_scores: list[np.ndarray], sets: list[Episodes], target_per_hour: float
) -> OperatingPoint:
    """The lowest threshold whose alarm onsets stay within ``target_per_hour`` of fault-free
    driving over the validation ``sets`` (each with its held scores ``(E, T)``).

    A decision latches, so an episode alarms falsely at most once: when its held score reaches
    the threshold while no fault acts.  The threshold sits just above the ``(n + 1)``-th highest
    fault-free peak, with ``n = floor(target x hours)`` alarms allowed.
    """
    peaks, hours = [], 0.0
    for scores, arrays in zip(held_scores, sets, strict=True):
        quiet = fault_free_mask(arrays)
        peaks.append(np.where(quiet, scores, -np.inf).max(axis=1))
        hours += fault_free_hours(arrays)
    ordered = np.sort(np.concatenate(peaks))[::-1]
    allowed = int(math.floor(target_per_hour * hours + 1e-9))
    threshold = (
        -math.inf if allowed >= len(ordered) else float(np.nextafter(ordered[allowed], np.inf))
    )
    alarms = int(np.sum(ordered >= threshold))
    return OperatingPoint(threshold, target_per_hour, hours, alarms)


def decisions(
    output: IsolatorOutput, threshold: float, persistence: int, declares_once: bool
) -> np.ndarray:
    """Per-sample decisions ``(E, T)`` str: ``no_fault`` until the held score first reaches
    ``threshold``, then the named class at each sample (or, ``declares_once``, the one named at
    the alarm)."""
    held = persistent(output.score, persistence)
    alarm = np.logical_or.accumulate(held >= threshold, axis=1)
    classes = output.fault_class
    if declares_once:
        first = np.where(alarm.any(axis=1), alarm.argmax(axis=1), 0)
        classes = np.repeat(classes[np.arange(len(classes)), first][:, None], classes.shape[1], 1)
    return np.where(alarm, np.array(FAULT_CLASSES)[classes], NO_FAULT)


def episode_records(arrays: Episodes, decided: np.ndarray) -> list[EpisodeRecord]:
    """Decisions ``(E, T)`` on a set of episodes as scored records (``training.metrics``)."""
    records = []
    for episode, row in zip(arrays.episodes, decided, strict=True):
        faulty = episode["fault_class"] != NO_FAULT
        records.append(
            EpisodeRecord(
                time=arrays.time,
                decisions=row,
                true_classes=(episode["fault_class"],) if faulty else (),
                onset=float(episode["onset"]) if faulty else None,
            )
        )
    return records
