"""The analytic baseline: calibration, evaluation, both decision rules, the paper's faults."""

from __future__ import annotations

import json

import numpy as np
import pytest

from classifiers.analytic import AnalyticConfig, AnalyticIsolator
from classifiers.signatures import SignatureMatrix, empirical_signature, structural_signature
from rover_fdir_env import Fault, ResidualSuite, Scenario, SensorNoise, SuiteConfig, simulate_batch
from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT, fault_class
from training.metrics import EpisodeRecord, evaluate

NAMES = ResidualSuite().names
MODEL_NAMES = tuple(n for n in NAMES if not n.endswith("-redundant"))
"""The model-based residuals alone: the synthetic tests below exercise the decision logic on
them, with the redundant estimator's rows (which also see encoder faults) left out."""
PAPER_FAULTS = (
    Fault("output", "accel_x", 0.5, onset=15.0),
    Fault("input", "voltage_left", 1.0, onset=15.0),
    Fault("process", "torque_left", 0.05, onset=15.0),
)
# Stated figures (realistic sensor noise, 10 fault-free calibration runs, 30 s episodes).
DETECTION_DELAY_S = 0.2
ISOLATION_DELAY_S = 1.0


@pytest.fixture(scope="module")
def signatures() -> tuple[SignatureMatrix, SignatureMatrix]:
    empirical = empirical_signature()
    return structural_signature(NAMES).union(empirical), empirical


@pytest.fixture(scope="module")
def noisy_runs():
    noise = SensorNoise.realistic()
    calibration = [Scenario(duration=30.0, seed=s, noise=noise) for s in range(1, 11)]
    nominal = [Scenario(duration=30.0, seed=500 + s, noise=noise) for s in range(6)]
    faulty = [
        Scenario(faults=(f,), duration=30.0, seed=300 + 10 * k + s, noise=noise)
        for k, f in enumerate(PAPER_FAULTS)
        for s in range(2)
    ]
    # The paper's suite on filtered derivatives: the residual list the signatures are made for.
    runs = simulate_batch(calibration + nominal + faulty, SuiteConfig(derivatives="filter"))
    return runs[:10], runs[10:]


def _record(run, diagnosis) -> EpisodeRecord:
    faults = run.scenario.faults
    classes = tuple(fault_class(f) for f in faults)
    return EpisodeRecord(
        run.time, diagnosis.decisions, classes, faults[0].onset if faults else None
    )


@pytest.mark.parametrize("statistic", ["threshold", "cusum"])
def test_paper_faults_are_detected_and_isolated_with_noise(signatures, noisy_runs, statistic):
    may, empirical = signatures
    calibration, tests = noisy_runs
    config = AnalyticConfig(statistic=statistic, target_false_alarms_per_hour=1.0)
    isolator = AnalyticIsolator(may, config, response=empirical)
    isolator.fit([r.residuals for r in calibration], NAMES)
    records = [_record(run, isolator.diagnose(run.residuals)) for run in tests]
    metrics = evaluate(records)
    json.dumps(metrics, allow_nan=False)
    assert metrics["false_alarm_rate"] == 0.0
    assert metrics["missed_detection_rate"] == 0.0
    assert metrics["p95_detection_delay_s"] <= DETECTION_DELAY_S
    assert metrics["isolation_accuracy"] == 1.0
    assert metrics["p95_isolation_delay_s"] <= ISOLATION_DELAY_S + (
        2.5 if statistic == "cusum" else 0.0  # CUSUM: accel_x needs the exoneration delay
    )
    torque = [r for r in records if r.true_classes == ("process.torque_left",)]
    assert all(r.decisions[-1] == "process.torque_left" for r in torque)


def _synthetic(rng, n_steps=1500, offset=0.0):
    return rng.standard_normal((n_steps, len(MODEL_NAMES))) + offset


@pytest.fixture(scope="module")
def structural_isolator() -> AnalyticIsolator:
    rng = np.random.default_rng(0)
    structural = structural_signature(MODEL_NAMES)
    runs = [_synthetic(rng, offset=rng.normal(0.0, 0.5, len(MODEL_NAMES))) for _ in range(8)]
    return AnalyticIsolator(structural, AnalyticConfig(decision="consistency")).fit(
        runs, MODEL_NAMES
    )


def _inject(residuals, signature_rows, onset_step, size=12.0):
    out = residuals.copy()
    out[onset_step:, signature_rows] += size
    return out


def test_calibration_meets_its_own_runs_and_tolerates_offsets(structural_isolator) -> None:
    iso = structural_isolator
    assert np.all(np.isfinite(iso.thresholds)) and np.all(iso.thresholds > 0)
    assert np.all(iso.allowance > 0)
    rng = np.random.default_rng(1)
    # A new run with per-residual offsets as spread as the calibration's stays quiet.
    run = _synthetic(rng, offset=rng.normal(0.0, 0.5, len(MODEL_NAMES)))
    diagnosis = iso.diagnose(run)
    assert not diagnosis.detected.any()
    assert set(diagnosis.decisions) == {NO_FAULT}
    assert diagnosis.score.max() <= 1.0


def test_consistency_rule_single_fault_and_minimal_hitting_sets(structural_isolator) -> None:
    iso = structural_isolator
    rng = np.random.default_rng(2)
    column = iso.may[:, FAULT_CLASSES.index("input.voltage_left")]
    diagnosis = iso.diagnose(_inject(_synthetic(rng), column, 600))
    assert not diagnosis.detected[:600].any()
    assert diagnosis.decisions[-1] == "input.voltage_left"
    # Two faults no single class explains: the minimal hitting set is the pair.
    pair = [FAULT_CLASSES.index(c) for c in ("output.position_z", "output.gyro_x")]
    both = iso.may[:, pair[0]] | iso.may[:, pair[1]]
    diagnosis = iso.diagnose(_inject(_synthetic(rng), both, 600))
    assert np.flatnonzero(diagnosis.candidates[-1]).tolist() == sorted(pair)
    assert diagnosis.decisions[-1] == "unknown"


def test_column_matching_exonerates_after_its_delay() -> None:
    rng = np.random.default_rng(3)
    structural = structural_signature(MODEL_NAMES)
    runs = [_synthetic(rng) for _ in range(4)]
    matching = AnalyticIsolator(
        structural, AnalyticConfig(decision="column_matching", exoneration_delay_s=1.0)
    ).fit(runs, MODEL_NAMES)
    consistency = AnalyticIsolator(structural, AnalyticConfig(decision="consistency")).fit(
        runs, MODEL_NAMES
    )
    # Only encoder_2's forward residual fires: both an encoder_2 sensor fault and a left
    # voltage fault explain it.  Once voltage_left's many other residuals have stayed silent
    # for the exoneration delay, it is exonerated; the consistency rule never exonerates.
    rows = np.array([n == "output.encoder_2:measured-forward" for n in MODEL_NAMES])
    residuals = _inject(_synthetic(rng), rows, 300)
    diagnosis = matching.diagnose(residuals)
    first = diagnosis.detection_step
    both = {"output.encoder_2", "input.voltage_left"}
    assert {FAULT_CLASSES[i] for i in np.flatnonzero(diagnosis.candidates[first])} == both
    assert diagnosis.decisions[first + 50] == "unknown"
    assert diagnosis.decisions[-1] == "output.encoder_2"
    exonerated = first + int(round(1.0 / 0.01))
    classes = [{FAULT_CLASSES[i] for i in np.flatnonzero(c)} for c in diagnosis.candidates]
    assert classes[exonerated - 1] == both and classes[exonerated] == {"output.encoder_2"}
    late = consistency.diagnose(residuals).candidates[-1]
    assert {FAULT_CLASSES[i] for i in np.flatnonzero(late)} == both


def test_isolator_rejects_bad_input() -> None:
    structural = structural_signature(MODEL_NAMES)
    iso = AnalyticIsolator(structural)
    with pytest.raises(RuntimeError):
        iso.diagnose(np.zeros((10, len(MODEL_NAMES))))
    with pytest.raises(ValueError):
        iso.fit([np.zeros((500, 3))], MODEL_NAMES)
    with pytest.raises(ValueError):
        AnalyticConfig(statistic="glr")
    with pytest.raises(ValueError):
        AnalyticIsolator(structural, response=structural)  # no strength, no scale
