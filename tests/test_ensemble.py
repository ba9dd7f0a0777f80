"""The ``ensemble`` isolator (classifiers.ensemble): the mean of its members' scores and class
probabilities, members fitted once, and the benchmark's reuse of the members it scored."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from classifiers.ensemble import EnsembleIsolator
from classifiers.protocol import Isolator, ProbabilisticIsolator, remember_outputs, remembered
from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT
from training.benchmark import BenchmarkConfig
from training.datasets import EpisodeArrays
from training.isolators import ENSEMBLE_MEMBERS, build_isolator

N_CLASSES = len(FAULT_CLASSES)


def episodes(n_episodes: int = 3, n_samples: int = 40) -> EpisodeArrays:
    """Fault-free noise; the ensemble's stubs below do not read it, its magnitude fit does."""
    rng = np.random.default_rng(0)
    residuals = rng.normal(size=(n_episodes, n_samples, 2)).astype(np.float32)
    labels = np.zeros((n_episodes, n_samples), dtype=np.int64)
    labels[0, 20:] = 1
    time = 0.1 * np.arange(1, n_samples + 1)
    records = [{"fault_class": NO_FAULT, "onset": None, "magnitude": 0.0}] * n_episodes
    classes = ("no_fault", *FAULT_CLASSES)
    return EpisodeArrays(residuals, labels, time, ("r0", "r1"), classes, records)


class Stub:
    """A probabilistic isolator with fixed outputs: ``score`` everywhere and class
    probabilities ``probabilities`` (one row, broadcast to every sample)."""

    def __init__(self, score: float, probabilities: list[float]) -> None:
        self.name = "stub"
        self.score, self.probabilities = score, np.array(probabilities)
        self.fits = 0

    @property
    def fitted(self) -> bool:
        return self.fits > 0

    def fit(self, train, validation) -> None:
        self.fits += 1

    def class_probabilities(self, arrays):
        shape = np.shape(arrays.residuals)[:2]
        return np.full(shape, self.score), np.broadcast_to(self.probabilities, (*shape, N_CLASSES))

    def output(self, arrays):
        raise AssertionError("the ensemble reads class_probabilities, not output")


def one_hot_ish(weights: dict[int, float]) -> list[float]:
    row = [0.0] * N_CLASSES
    for index, weight in weights.items():
        row[index] = weight
    return row


def test_score_is_the_geometric_mean_of_odds_and_classes_the_mean_probabilities() -> None:
    """Scores 0.5 and 0.9 (odds 1 and 9) give odds 3, a score of 0.75 (the arithmetic mean
    would be 0.7).  A names class 0 (0.5 against 0.4), B ties classes 1 and 2 (0.45 each): the
    mean, 0.3 / 0.425 / 0.275, names class 1."""
    first = Stub(0.5, one_hot_ish({0: 0.5, 1: 0.4, 2: 0.1}))
    second = Stub(0.9, one_hot_ish({0: 0.1, 1: 0.45, 2: 0.45}))
    ensemble = EnsembleIsolator([first, second])
    arrays = episodes()
    ensemble.fit(arrays, arrays)
    output = ensemble.output(arrays)
    np.testing.assert_allclose(output.score, 0.75, rtol=1e-14)
    assert (output.fault_class == 1).all()
    np.testing.assert_array_equal(ensemble.detection_score(arrays), output.score)
    assert isinstance(ensemble, Isolator) and isinstance(ensemble, ProbabilisticIsolator)


def test_members_are_fitted_once() -> None:
    """A member fitted before is reused; the other is fitted by the ensemble's fit."""
    ready, fresh = Stub(0.1, one_hot_ish({0: 1.0})), Stub(0.3, one_hot_ish({1: 1.0}))
    ready.fit(None, None)
    ensemble = EnsembleIsolator([ready, fresh])
    arrays = episodes()
    ensemble.fit(arrays, arrays)
    assert (ready.fits, fresh.fits) == (1, 1)


def test_refuses_too_few_or_non_probabilistic_members_and_output_before_fit() -> None:
    with pytest.raises(ValueError, match="EnsembleIsolator.members"):
        EnsembleIsolator([Stub(0.1, one_hot_ish({0: 1.0}))])

    class PlainIsolator:
        name = "plain"

        def fit(self, train, validation) -> None: ...

        def output(self, arrays): ...

    with pytest.raises(ValueError, match="ProbabilisticIsolator"):
        EnsembleIsolator([Stub(0.1, one_hot_ish({0: 1.0})), PlainIsolator()])
    ensemble = EnsembleIsolator(
        [Stub(0.1, one_hot_ish({0: 1.0})), Stub(0.2, one_hot_ish({1: 1.0}))]
    )
    with pytest.raises(RuntimeError, match="before fit"):
        ensemble.output(episodes())


def test_the_benchmark_builds_it_from_the_members_it_already_has(tmp_path) -> None:
    """``build_isolator("ensemble", ...)`` takes the run's features and supervised isolators
    and registers those it has to make, so neither is built (or fitted) twice."""
    config = BenchmarkConfig.quick()
    built: dict = {"features": build_isolator("features", config, None, False)}
    ensemble = build_isolator("ensemble", config, tmp_path / "ensemble", False, built)
    assert set(built) == set(ENSEMBLE_MEMBERS)
    assert ensemble.members == tuple(built[name] for name in ENSEMBLE_MEMBERS)
    assert built["supervised"].out == tmp_path / "supervised"


def test_remembered_reads_are_kept_per_episodes_object_once_asked_for():
    """Before ``remember_outputs`` every read computes afresh; after it, a second read of the
    same episodes object returns the first result itself, and another object (even an equal
    one) is read again."""

    class Counting:
        def __init__(self) -> None:
            self.reads = 0

        @remembered
        def class_probabilities(self, arrays):
            self.reads += 1
            return np.array([self.reads, len(arrays.residuals)])

    isolator = Counting()
    first = SimpleNamespace(residuals=[1, 2])
    isolator.class_probabilities(first)
    isolator.class_probabilities(first)
    assert isolator.reads == 2  # not asked to remember
    remember_outputs(isolator)
    kept = isolator.class_probabilities(first)
    assert isolator.class_probabilities(first) is kept and isolator.reads == 3
    other = SimpleNamespace(residuals=[1, 2])
    assert isolator.class_probabilities(other)[0] == 4
    assert isolator.class_probabilities(first) is kept
