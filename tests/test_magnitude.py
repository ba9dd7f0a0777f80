"""Fault magnitudes from the InvSim residuals: simulated voltage and torque steps read back at
their injected size, whichever isolator names them; a run's own offset is not a fault."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from classifiers.features import FeatureConfig, FeatureIsolator
from classifiers.magnitude import (
    TORQUE_ESTIMATE,
    VOLTAGE_ESTIMATE,
    MagnitudeConfig,
    MagnitudeEstimator,
    class_magnitude,
)
from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT
from training.datasets import DatasetConfig, EpisodeArrays, generate_dataset, load_dataset
from training.presets import TRAIN_SAMPLER, with_overrides

TIME = np.arange(1, 301) * 0.1
NAMES = (
    "output.gyro_z:measured-forward",
    f"input.voltage_left:{VOLTAGE_ESTIMATE}",
    f"process.torque_1:{TORQUE_ESTIMATE}",
    f"process.torque_2:{TORQUE_ESTIMATE}",
)


def _synthetic(rng: np.random.Generator, faults: list[tuple[str, float] | None]) -> EpisodeArrays:
    """White noise of 0.01 plus a per-run offset of N(0, 1) on every residual; a fault from
    10 s adds ``size`` to the voltage residual, or ``size`` to each of the two torque
    residuals of wheels 1 and 2."""
    residuals = 0.01 * rng.standard_normal((len(faults), len(TIME), len(NAMES)))
    residuals += rng.standard_normal((len(faults), 1, len(NAMES)))
    labels = np.zeros((len(faults), len(TIME)), dtype=np.int64)
    episodes = []
    for k, fault in enumerate(faults):
        if fault is None:
            episodes.append({"fault_class": NO_FAULT, "onset": None, "magnitude": 0.0})
            continue
        fault_class, size = fault
        acting = TIME >= 10.0
        rows = [1] if fault_class.startswith("input") else [2, 3]
        residuals[k][np.ix_(acting, rows)] += size
        labels[k, acting] = FAULT_CLASSES.index(fault_class) + 1
        episodes.append({"fault_class": fault_class, "onset": 10.0, "magnitude": size})
    classes = ("no_fault", *FAULT_CLASSES)
    return EpisodeArrays(residuals.astype(np.float32), labels, TIME, NAMES, classes, episodes)


def test_run_offsets_are_removed_and_the_step_read_back() -> None:
    """Per-run offsets 100x the noise persist through each run, so the run's early level is
    subtracted whole (weight 1) and the late 5-s mean reads the step to the noise's precision."""
    rng = np.random.default_rng(0)
    train = _synthetic(rng, [None] * 60 + [("input.voltage_left", 0.5)] * 4)
    estimator = MagnitudeEstimator()
    estimator.fit(train)
    np.testing.assert_allclose(estimator.level.weight, 1.0, atol=0.02)
    faults = [("input.voltage_left", 0.3), ("process.torque_left", -0.02), None]
    test = _synthetic(rng, faults)
    named = np.array([FAULT_CLASSES.index(f[0]) if f else 0 for f in faults])
    size = estimator.estimate(test, np.repeat(named[:, None], len(TIME), axis=1))
    # 5 s mean of 0.01 noise minus a 2 s level: about 0.0026 per row
    assert size[0, -1] == pytest.approx(0.3, abs=0.012)
    assert size[1, -1] == pytest.approx(-0.04, abs=0.012)  # two rows of -0.02: the side's sum
    assert np.isnan(size[2]).all()  # a sensor class (output.position_x) has no size
    assert abs(size[0, 90]) < 0.012  # before the onset (9.1 s), the run's offset reads as nothing


def test_a_suite_without_invsim_residuals_estimates_nothing() -> None:
    rng = np.random.default_rng(1)
    train = _synthetic(rng, [None] * 10)
    narrow = dataclasses.replace(
        train, residuals=train.residuals[..., :1], residual_names=NAMES[:1]
    )
    estimator = MagnitudeEstimator()
    estimator.fit(narrow)
    size = estimator.estimate(narrow, np.full((10, len(TIME)), 16))
    assert np.isnan(size).all()
    with pytest.raises(ValueError, match="residuals it was fitted on"):
        estimator.estimate(train, np.zeros((10, len(TIME)), dtype=int))


@pytest.mark.parametrize(
    ("field", "value"),
    [("warmup_s", -1.0), ("reference_end_s", 0.5), ("response_window_s", 0.0), ("warmup_s", "1")],
)
def test_config_names_the_bad_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        MagnitudeConfig(**{field: value})


def test_a_whole_side_torque_fault_reads_twice_its_wheel_magnitude() -> None:
    assert class_magnitude("process.torque_left", 0.01) == 0.02
    assert class_magnitude("process.torque_3", 0.01) == 0.01
    assert class_magnitude("input.voltage_left", -0.4) == -0.4


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> tuple[EpisodeArrays, EpisodeArrays]:
    """Training and test sets of the benchmark's conditions (noise, 5 % mismatch, random paths;
    no loads), input and process steps of 0.5-1.5 x their scale from 7-15 s, once the nominal
    fit's change test is armed (an earlier fault is partly learnt as normal: module docstring
    of ``classifiers.magnitude``)."""
    sampler = with_overrides(
        TRAIN_SAMPLER,
        {
            "locations": ("input", "process"),
            "profiles": ("step",),
            "input_magnitude": (0.5, 1.5),
            "process_magnitude": (0.5, 1.5),
            "no_fault_probability": 0.4,
            "disturbance_probability": 0.0,
            "onset": (7.0, 15.0),
        },
    )
    sets = []
    for seed, n_episodes in ((11, 96), (12, 48)):
        config = DatasetConfig(sampler=sampler, n_episodes=n_episodes, seed=seed, stride=10)
        folder = tmp_path_factory.mktemp(f"magnitude{seed}")
        generate_dataset(folder, config, workers=1, progress=False)
        sets.append(load_dataset(folder))
    return sets[0], sets[1]


def test_simulated_voltage_and_torque_steps_read_their_injected_size(simulated) -> None:
    """Given the true class, the estimate of every simulated step is its injected size (per
    wheel, or the sum of a side's two) to within 15 %, and to within 3 % in the median."""
    train, test = simulated
    estimator = MagnitudeEstimator()
    estimator.fit(train)
    truth = np.clip(test.labels[:, -1:] - 1, 0, None).repeat(len(test.time), axis=1)
    size = estimator.estimate(test, truth)
    errors = []
    for k, episode in enumerate(test.episodes):
        if episode["fault_class"] == NO_FAULT:
            continue
        true = class_magnitude(episode["fault_mode"], episode["magnitude"])
        errors.append(abs(size[k, -1] - true) / abs(true))
    assert len(errors) >= 20
    assert max(errors) < 0.15
    assert np.median(errors) < 0.03


def test_the_features_isolator_reports_the_size_of_the_class_it_names(simulated) -> None:
    """A learned method names the class; where it names a simulated step right, its output's
    magnitude is the injected size to within 15 %; sensor classes get none."""
    train, test = simulated
    isolator = FeatureIsolator(FeatureConfig(detector_max_iter=20, isolator_max_iter=20))
    isolator.fit(train, test)
    output = isolator.output(test)
    named_right = 0
    for k, episode in enumerate(test.episodes):
        if FAULT_CLASSES[output.fault_class[k, -1]] != episode["fault_class"]:
            continue  # fault-free, or named wrong
        true = class_magnitude(episode["fault_mode"], episode["magnitude"])
        assert abs(output.magnitude[k, -1] - true) < 0.15 * abs(true)
        named_right += 1
    assert named_right >= 10
    sensor = np.array([not FAULT_CLASSES[c].startswith(("input", "process")) for c in range(20)])
    assert np.isnan(output.magnitude[sensor[output.fault_class]]).all()
    assert np.isfinite(output.magnitude[~sensor[output.fault_class]]).all()


def test_a_failed_estimate_blanks_only_the_windows_that_hold_it() -> None:
    """A NaN residual (a failed InvSim step) at 20 s makes the size NaN for the 5 s whose
    window holds it, and no longer; a test set on another time grid is refused."""
    rng = np.random.default_rng(2)
    train = _synthetic(rng, [None] * 20)
    estimator = MagnitudeEstimator()
    estimator.fit(train)
    test = _synthetic(rng, [("input.voltage_left", 0.3)])
    test.residuals[0, 199, 1] = np.nan  # t = 20.0 s
    classes = np.full((1, len(TIME)), FAULT_CLASSES.index("input.voltage_left"))
    size = estimator.estimate(test, classes)
    blank = np.isnan(size[0])
    np.testing.assert_array_equal(np.flatnonzero(blank), np.arange(199, 249))
    assert size[0, -1] == pytest.approx(0.3, abs=0.012)
    coarse = dataclasses.replace(test, residuals=test.residuals[:, ::2], time=TIME[::2])
    with pytest.raises(ValueError, match="sample period"):
        estimator.estimate(coarse, classes[:, ::2])
