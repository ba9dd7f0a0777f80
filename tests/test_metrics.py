"""DX-style metrics on hand-made episodes whose answers are worked out by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rover_fdir_env.diagnosis import (
    CORRECT,
    FALSE_ALARM,
    QUIET,
    UNDETECTED,
    WRONG_CLASS,
    step_outcomes,
)
from rover_fdir_env.fault_classes import CLASSES_WITH_NO_FAULT, FAULT_CLASSES
from training.metrics import (
    DECISION_LABELS,
    EpisodeRecord,
    evaluate,
    poisson_rate_interval,
    score_episode,
    tradeoff_curve,
    wilson_interval,
)

TIME = np.arange(10.0)  # s, one step per second: steps 0..9
N, U = "no_fault", "unknown"
AX, VL, VR, TL, GZ = (
    "output.accel_x",
    "input.voltage_left",
    "input.voltage_right",
    "process.torque_left",
    "output.gyro_z",
)


def _record(decisions: list[str], truth: tuple[str, ...] = (), onset: float | None = None):
    return EpisodeRecord(TIME, np.array(decisions), truth, onset)


EPISODES = [
    # 1. fault-free, quiet.
    _record([N] * 10),
    # 2. fault-free, two false alarms (rising edges at 3 s and 7 s), ends on accel_x.
    _record([N, N, N, U, U, N, N, AX, AX, AX]),
    # 3. accel_x at 4 s: detected at 5 s (delay 1), right from 6 s on (isolation delay 2).
    _record([N] * 5 + [U, AX, AX, AX, AX], (AX,), 4.0),
    # 4. voltage_left at 2 s: detected at 6 s (delay 4), ends on the wrong side.
    _record([N] * 6 + [U, VL, VR, VR], (VL,), 2.0),
    # 5. torque_left at 5 s: never detected.
    _record([N] * 10, (TL,), 5.0),
    # 6. gyro_z at 5 s, alarm latched from 3 s (a false alarm, delay undefined), right from 6 s.
    _record([N, N, N, U, U, U, GZ, GZ, GZ, GZ], (GZ,), 5.0),
]


@pytest.fixture(scope="module")
def metrics() -> dict:
    return evaluate(EPISODES)


def test_false_alarms(metrics) -> None:
    assert metrics["n_episodes"] == 6 and metrics["n_faulty"] == 4
    assert metrics["false_alarm_rate"] == pytest.approx(2 / 6)  # episodes 2 and 6
    # Fault-free time: 10 + 10 + 4 + 2 + 5 + 5 s = 36 s; alarm onsets in it: 2 + 1.
    assert metrics["fault_free_hours"] == pytest.approx(36 / 3600)
    assert metrics["false_alarms_per_hour"] == pytest.approx(3 / (36 / 3600))


def test_detection(metrics) -> None:
    assert metrics["missed_detection_rate"] == pytest.approx(1 / 4)
    assert metrics["n_missed_detections"] == 1
    assert metrics["n_delay_undefined"] == 1  # episode 6
    assert metrics["mean_detection_delay_s"] == pytest.approx(2.5)  # delays 1 and 4
    assert metrics["median_detection_delay_s"] == pytest.approx(2.5)
    assert metrics["p95_detection_delay_s"] == pytest.approx(1.0 + 0.95 * 3.0)


def test_isolation_and_classification(metrics) -> None:
    assert metrics["isolation_accuracy"] == pytest.approx(2 / 4)  # episodes 3 and 6
    assert metrics["n_not_isolated"] == 2
    assert metrics["mean_isolation_delay_s"] == pytest.approx(1.5)  # delays 2 and 1
    assert metrics["p95_isolation_delay_s"] == pytest.approx(1.0 + 0.95 * 1.0)
    # Correct at the end: episodes 1 (no_fault), 3 and 6.
    assert metrics["classification_accuracy"] == pytest.approx(3 / 6)
    # Hamming distances of the final sets: 0, 1, 0, 2, 1, 0.
    assert metrics["mean_hamming_distance"] == pytest.approx(4 / 6)


def test_confusion_matrix(metrics) -> None:
    labels = metrics["confusion_labels"]
    assert labels == list(DECISION_LABELS) and labels[-1] == "unknown"
    matrix = np.array(metrics["confusion_matrix"])
    assert matrix.shape == (len(CLASSES_WITH_NO_FAULT), len(DECISION_LABELS))
    expected = {(N, N): 1, (N, AX): 1, (AX, AX): 1, (VL, VR): 1, (TL, N): 1, (GZ, GZ): 1}
    for (truth, final), count in expected.items():
        assert matrix[labels.index(truth), labels.index(final)] == count
    assert matrix.sum() == 6


def test_a_false_alarm_that_named_the_fault_is_isolated_without_a_delay() -> None:
    """gyro_z at 5 s, decided from 3 s on: a false alarm, isolated by its final diagnosis, and
    neither delay is zero: both are undefined."""
    score = score_episode(_record([N, N, N, GZ, GZ, GZ, GZ, GZ, GZ, GZ], (GZ,), 5.0))
    assert score.false_alarm and score.isolated
    assert score.detection_delay_s is None and score.isolation_delay_s is None
    switched = score_episode(_record([N, N, N, AX, AX, GZ, GZ, GZ, GZ, GZ], (GZ,), 5.0))
    assert switched.isolated and switched.isolation_delay_s == 0.0  # decided at the onset


def test_metrics_are_json_numbers_in_range(metrics) -> None:
    json.dumps(metrics, allow_nan=False)
    for key in (
        "false_alarm_rate",
        "missed_detection_rate",
        "isolation_accuracy",
        "classification_accuracy",
    ):
        assert 0.0 <= metrics[key] <= 1.0
    quiet = evaluate([EPISODES[0]])
    assert quiet["mean_detection_delay_s"] is None and quiet["isolation_accuracy"] is None
    json.dumps(quiet, allow_nan=False)


def test_multiple_faults_use_the_diagnosed_sets() -> None:
    sets = np.zeros((10, len(FAULT_CLASSES)), dtype=bool)
    sets[6:, FAULT_CLASSES.index(AX)] = True
    sets[8:, FAULT_CLASSES.index(GZ)] = True
    record = EpisodeRecord(TIME, np.array([N] * 6 + [U] * 4), (AX, GZ), 5.0, sets)
    result = evaluate([record])
    assert result["isolation_accuracy"] == 1.0
    assert result["mean_isolation_delay_s"] == pytest.approx(3.0)  # both from 8 s
    assert result["mean_hamming_distance"] == 0.0
    sets[9, FAULT_CLASSES.index(GZ)] = False
    result = evaluate([EpisodeRecord(TIME, record.decisions, (AX, GZ), 5.0, sets)])
    assert result["isolation_accuracy"] == 0.0 and result["mean_hamming_distance"] == 1.0


def test_tradeoff_curve_sweeps_the_detection_threshold() -> None:
    nominal = _record([N] * 10)
    faulty = _record([N] * 10, (AX,), 5.0)
    scores = [
        np.array([0, 0, 0.6, 0, 0, 0, 0, 0, 0, 0.0]),  # a nominal bump to 0.6 at 2 s
        np.array([0, 0, 0, 0, 0.3, 0.3, 0.5, 0.9, 0.9, 0.9]),  # rises after the 5 s onset
    ]
    curve = tradeoff_curve(scores, [nominal, faulty], [0.2, 0.55, 0.7, 1.0])
    assert curve["threshold"] == [0.2, 0.55, 0.7, 1.0]
    # 0.2: both alarm before 5 s (0.3 at 4 s); 0.55: the nominal bump alarms, the fault is
    # detected at 7 s; 0.7: no false alarm, delay 2 s; 1.0: the fault is missed.
    assert curve["false_alarm_rate"] == [1.0, 0.5, 0.0, 0.0]
    assert curve["missed_detection_rate"] == [0.0, 0.0, 0.0, 1.0]
    assert curve["mean_detection_delay_s"] == [None, 2.0, 2.0, None]


def test_tradeoff_curve_equals_evaluate_on_the_latched_decisions() -> None:
    """The closed form against its definition: every figure is evaluate()'s on the latched
    decisions at each threshold, bit for bit (NaN scores, a score equal to a threshold, onsets
    at the start, mid-run and past the end, fault-free runs, thresholds below and above every
    score)."""
    rng = np.random.default_rng(7)
    time = np.arange(1, 61) * 0.1
    records, scores = [], []
    for k in range(60):
        onset = [None, 0.05, float(rng.uniform(0.5, 5.5)), 7.0][k % 4]
        truth = () if onset is None else (FAULT_CLASSES[k % len(FAULT_CLASSES)],)
        records.append(EpisodeRecord(time, np.array([N] * len(time)), truth, onset))
        score = np.cumsum(rng.normal(0.0, 0.1, len(time))).astype(np.float32)
        score[rng.random(len(time)) < 0.05] = np.nan
        score[k % 7] = np.float32(0.1)  # a tie with a threshold: equal reaches it
        scores.append(score)
    thresholds = [-np.inf, -0.5, 0.0, float(np.float32(0.1)), 0.37, 1.0, np.inf]
    curve = tradeoff_curve(scores, records, thresholds)
    for column, threshold in enumerate(thresholds):
        latched = [
            EpisodeRecord(
                r.time,
                np.where(np.logical_or.accumulate(s.astype(np.float64) >= threshold), U, N),
                r.true_classes,
                r.onset,
            )
            for s, r in zip(scores, records, strict=True)
        ]
        expected = evaluate(latched)
        for key in list(curve)[1:]:
            assert curve[key][column] == expected[key], (key, threshold)


def test_records_are_validated() -> None:
    with pytest.raises(ValueError):
        _record([N] * 9)
    with pytest.raises(ValueError, match="increase"):
        EpisodeRecord(TIME[::-1], np.array([N] * 10))
    with pytest.raises(ValueError):
        _record(["output.bogus"] * 10)
    with pytest.raises(ValueError):
        _record([N] * 10, (AX,))  # a fault needs its onset
    with pytest.raises(ValueError):
        evaluate([])


# --- intervals -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("successes", "trials"), [(0, 10), (7, 13), (330, 350), (50, 50)])
def test_wilson_interval_against_its_closed_form(successes, trials):
    z = 1.959963984540054  # the 97.5 % normal quantile
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z / (1 + z * z / trials) * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials**2))
    low, high = wilson_interval(successes, trials)
    assert low == pytest.approx(max(0.0, centre - half), abs=1e-12)
    assert high == pytest.approx(min(1.0, centre + half), abs=1e-12)


def test_poisson_rate_interval_matches_known_values():
    # no event in 10 h: the upper bound is -ln(0.025) / 10 h, the textbook "rule of 3.69"
    assert poisson_rate_interval(0, 10.0) == pytest.approx((0.0, -math.log(0.025) / 10.0))
    # 10 events in 10 h: Garwood's interval for a count of 10 is [4.795, 18.39]
    low, high = poisson_rate_interval(10, 10.0)
    assert low == pytest.approx(0.4795, abs=1e-4) and high == pytest.approx(1.8390, abs=1e-4)


def test_evaluate_reports_each_rate_with_its_interval():
    time = np.arange(1, 11) * 1.0
    records = [
        EpisodeRecord(time, ["no_fault"] * 4 + ["output.yaw"] * 6, ("output.yaw",), 3.5)
        for _ in range(7)
    ] + [EpisodeRecord(time, ["no_fault"] * 10) for _ in range(3)]
    metrics = evaluate(records)
    assert metrics["isolation_accuracy"] == 1.0
    assert metrics["isolation_accuracy_ci95"] == pytest.approx(list(wilson_interval(7, 7)))
    assert metrics["false_alarm_rate_ci95"] == pytest.approx(list(wilson_interval(0, 10)))
    hours = (7 * 3 + 3 * 10) / 3600.0
    assert metrics["fault_free_hours"] == pytest.approx(hours)
    assert metrics["false_alarms_per_hour_ci95"] == pytest.approx(
        list(poisson_rate_interval(0, hours))
    )


def test_step_outcomes_follow_the_table_of_the_diagnosis_module():
    """Each case of ``rover_fdir_env.diagnosis``'s table, one row each, then the same cases as
    a (2, 4) batch."""
    one, none, both = [True, False], [False, False], [True, True]
    cases = [  # alarm, classes named, classes acting, outcome
        (False, none, none, QUIET),
        (False, one, none, QUIET),  # without an alarm what is named does not count
        (True, one, none, FALSE_ALARM),
        (True, none, none, FALSE_ALARM),  # an alarm of unknown cause
        (False, none, one, UNDETECTED),
        (False, one, one, UNDETECTED),
        (True, [False, True], one, WRONG_CLASS),
        (True, both, one, WRONG_CLASS),  # more than the acting set
        (True, none, one, WRONG_CLASS),
        (True, one, one, CORRECT),
        (True, both, both, CORRECT),
        (True, one, both, WRONG_CLASS),
    ]
    alarm, named, acting, expected = (np.array(column) for column in zip(*cases, strict=True))
    for k in range(len(cases)):
        assert step_outcomes(alarm[k], named[k], acting[k]) == expected[k], cases[k]
    batched = step_outcomes(
        alarm[:8].reshape(2, 4), named[:8].reshape(2, 4, 2), acting[:8].reshape(2, 4, 2)
    )
    assert batched.dtype == np.int64
    np.testing.assert_array_equal(batched, expected[:8].reshape(2, 4))
