"""The benchmark's operating point (training.operating_point) on hand-made scores."""

from __future__ import annotations

import math

import numpy as np
import pytest

from classifiers.protocol import IsolatorOutput, detection_score
from rover_fdir_env.fault_classes import CLASSES_WITH_NO_FAULT, FAULT_CLASSES, NO_FAULT
from training.datasets import EpisodeArrays
from training.metrics import evaluate
from training.operating_point import (
    decisions,
    episode_records,
    fault_free_hours,
    match_alarm_rate,
    persistent,
)

TIME = np.arange(1, 301) * 0.1  # one 30 s episode at 0.1 s


def hand_made(onsets: list[float | None]) -> EpisodeArrays:
    """Episodes on TIME, fault-free where the onset is None (residuals are not used)."""
    n = len(onsets)
    episodes = [
        {
            "episode": k,
            "fault_class": NO_FAULT if onset is None else FAULT_CLASSES[k % len(FAULT_CLASSES)],
            "onset": math.nan if onset is None else onset,
        }
        for k, onset in enumerate(onsets)
    ]
    return EpisodeArrays(
        np.zeros((n, len(TIME), 1), np.float32),
        np.zeros((n, len(TIME)), np.int64),
        TIME,
        ("r",),
        CLASSES_WITH_NO_FAULT,
        episodes,
    )


def brute_force_alarms(scores: np.ndarray, arrays: EpisodeArrays, threshold: float) -> int:
    """Episodes whose score reaches ``threshold`` while no fault acts, one by one."""
    alarms = 0
    for row, episode in zip(scores, arrays.episodes, strict=True):
        faulty = episode["fault_class"] != NO_FAULT
        quiet = episode["onset"] > TIME if faulty else np.ones(len(TIME), dtype=bool)
        alarms += bool(np.any(row[quiet] >= threshold))
    return alarms


def test_fault_free_hours_count_only_the_quiet_samples():
    arrays = hand_made([None, 10.0, None])
    # two whole episodes (2 x 300 samples) and the 99 samples before 10.0 s, at 0.1 s each
    assert fault_free_hours(arrays) == pytest.approx((600 + 99) * 0.1 / 3600)


@pytest.mark.parametrize("ties", [False, True], ids=["continuous", "tied"])
def test_matched_threshold_meets_the_hourly_target_and_is_the_lowest(ties):
    rng = np.random.default_rng(3)
    onsets = [None] * 120 + list(rng.uniform(3.0, 20.0, 200)) + [0.05]  # last: no quiet sample
    arrays = hand_made(onsets)
    scores = rng.gamma(2.0, 1.0, (len(onsets), len(TIME)))
    if ties:
        scores = np.round(scores)
    hours = fault_free_hours(arrays)
    classes = rng.integers(0, len(FAULT_CLASSES), scores.shape)
    for target in (0.5, 1.0, 5.0, 20.0, 100.0):
        point = match_alarm_rate([scores], [arrays], target)
        alarms = brute_force_alarms(scores, arrays, point.threshold)
        assert alarms == point.validation_alarms
        assert alarms / hours <= target + 1e-12, (target, point)
        assert point.validation_hours == pytest.approx(hours)
        # the same count as the metrics make of the benchmark's own decisions
        output = IsolatorOutput(scores, classes)
        records = episode_records(arrays, decisions(output, point.threshold, 1, False))
        assert evaluate(records)["n_false_alarm_events"] == alarms
        if not ties:  # any lower threshold (down to the next quiet peak) breaks the target
            lower = np.nextafter(point.threshold, -np.inf)
            assert brute_force_alarms(scores, arrays, lower) / hours > target


def test_matched_threshold_can_be_split_over_several_sets():
    rng = np.random.default_rng(4)
    first, second = hand_made([None] * 30 + [5.0] * 10), hand_made([None] * 50)
    a, b = rng.normal(size=(40, len(TIME))), rng.normal(size=(50, len(TIME)))
    both = match_alarm_rate([a, b], [first, second], 30.0)
    alarms = brute_force_alarms(a, first, both.threshold)
    alarms += brute_force_alarms(b, second, both.threshold)
    assert alarms == both.validation_alarms <= 30.0 * both.validation_hours


def test_matched_threshold_ignores_scores_after_the_onset():
    arrays = hand_made([None] * 119 + [10.0])  # about 1 h of fault-free driving
    scores = np.zeros((120, len(TIME)))
    scores[-1, TIME >= 10.0] = 100.0  # the fault: not a false alarm
    scores[0, 4] = 0.5
    point = match_alarm_rate([scores], [arrays], 0.5)  # 0.5/h over ~1 h: no alarm allowed
    assert 0.5 < point.threshold < 0.5 + 1e-9 and point.validation_alarms == 0
    decided = decisions(
        IsolatorOutput(scores, np.zeros_like(scores, int)), point.threshold, 1, True
    )
    assert np.all(decided[0] == NO_FAULT)
    assert np.all(decided[-1][TIME < 10.0] == NO_FAULT)
    assert np.all(decided[-1][TIME >= 10.0] == FAULT_CLASSES[0])


def test_decisions_follow_or_latch_the_class():
    scores = np.array([[0.1, 0.2, 0.9, 0.3, 0.95, 0.4], [0.0, 0.1, 0.2, 0.3, 0.4, 0.45]])
    classes = np.array([[0, 1, 2, 3, 4, 5], [5, 4, 3, 2, 1, 0]])
    names = np.array(FAULT_CLASSES)
    output = IsolatorOutput(scores, classes)
    latched = decisions(output, 0.5, 1, declares_once=True)
    followed = decisions(output, 0.5, 1, declares_once=False)
    # episode 0 first passes 0.5 at sample 2, and stays alarmed where the score drops
    assert list(latched[0]) == [NO_FAULT, NO_FAULT, *[names[2]] * 4]
    assert list(followed[0]) == [NO_FAULT, NO_FAULT, *names[[2, 3, 4, 5]]]
    assert list(latched[1]) == list(followed[1]) == [NO_FAULT] * 6
    held = decisions(output, 0.5, 2, declares_once=False)  # 0.9 then 0.3: not held
    assert list(held[0]) == [NO_FAULT] * 6


def brute_force_persistent(scores: np.ndarray, persistence: int) -> np.ndarray:
    out = np.full(scores.shape, -np.inf)
    for t in range(persistence - 1, scores.shape[1]):
        out[:, t] = scores[:, t - persistence + 1 : t + 1].min(axis=1)
    return out


@pytest.mark.parametrize("persistence", [1, 2, 3, 7])
def test_persistent_is_the_causal_sliding_minimum(persistence):
    rng = np.random.default_rng(persistence)
    scores = rng.normal(size=(4, 15))
    result = persistent(scores, persistence)
    np.testing.assert_array_equal(result, brute_force_persistent(scores, persistence))
    changed = scores.copy()
    changed[:, 9:] = 50.0  # the future does not move the past
    np.testing.assert_array_equal(persistent(changed, persistence)[:, :9], result[:, :9])


@pytest.mark.parametrize(
    ("score", "classes", "message"),
    [
        (np.zeros(5), np.zeros(5, int), "must be \\(episodes, samples\\) arrays"),
        (np.zeros((2, 5)), np.zeros((2, 4), int), "of one shape"),
        (np.zeros((2, 5)), np.full((2, 5), len(FAULT_CLASSES)), "indices 0..19"),
        (np.zeros((2, 5)), np.zeros((2, 5)), "indices 0..19"),
        (np.full((2, 5), np.nan), np.zeros((2, 5), int), "holds NaN"),
    ],
)
def test_isolator_outputs_are_checked(score, classes, message):
    with pytest.raises(ValueError, match=message):
        IsolatorOutput(score, classes)


class _ScoreOnly:
    """A user's isolator: ``output`` and, optionally, a cheaper ``detection_score``."""

    name = "score-only"

    def fit(self, train, validation) -> None:
        pass

    def output(self, arrays) -> IsolatorOutput:
        score = np.linspace(0.0, 1.0, arrays.labels.size).reshape(arrays.labels.shape)
        return IsolatorOutput(score, np.zeros(arrays.labels.shape, int))


def test_detection_score_falls_back_to_the_output_and_is_checked():
    arrays = hand_made([None, 5.0])
    plain = _ScoreOnly()
    np.testing.assert_array_equal(detection_score(plain, arrays), plain.output(arrays).score)
    own = _ScoreOnly()
    own.detection_score = lambda episodes: np.full(episodes.labels.shape, 0.25, np.float32)
    score = detection_score(own, arrays)
    assert score.dtype == np.float64 and (score == 0.25).all()
    own.detection_score = lambda episodes: np.zeros(3)
    with pytest.raises(ValueError, match="detection_score must be \\(episodes, samples\\)"):
        detection_score(own, arrays)
    own.detection_score = lambda episodes: np.full(episodes.labels.shape, np.nan)
    with pytest.raises(ValueError, match="detection_score holds NaN"):
        detection_score(own, arrays)
