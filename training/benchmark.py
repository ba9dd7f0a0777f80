"""Learned against analytic isolation on the same held-out episodes, and the report.

The story in four steps (``rover-fdir benchmark --out DIR``):

1. **Data.**  Training and validation episodes come from one sampler (``train``); the held-out
   test episodes come from *conditions* the training never saw, each a set of overrides of the
   training sampler: fault magnitudes below and above the training range, late onsets on the
   paper's path, twice the sensor noise, +-10 % parameter mismatch, external disturbances on
   every run, and the fault profile left out of training (intermittent), besides an
   in-distribution set.  Splits are by episode; each set is a resumable dataset
   (``training.datasets``) sampled at the decision period.
2. **Methods.**  The analytic baseline (``classifiers.analytic``) is calibrated on fault-free
   training episodes; the supervised classifier (``training.supervised``) is trained on the
   training set with early stopping on the validation set; the RL policy
   (``training.reinforcement``) is cloned from the training episodes, then fine-tuned by PPO on
   ``RoverFDIR-v0`` episodes from the training sampler.
3. **Matched false alarms.**  Every method turns its per-step output into one declaration per
   episode through a threshold (analytic: its detection statistic; supervised: one minus the
   probability of ``no_fault``; RL: the probability of declaring) held for ``persistence``
   samples.  Each threshold is chosen on the *validation* episodes as the lowest one whose
   false-alarm rate stays within ``target_false_alarm_rate``; test faults never tune anything.
4. **Scoring.**  ``training.metrics`` scores every method on every test episode;
   ``metrics.json`` holds the numbers and ``report.md`` the tables and plots (confusion matrices,
   delay against false-alarm curves from a threshold sweep on the test set, accuracy against
   fault-to-noise ratio, and one example episode per method).

``--scenarios FILE`` takes a TOML file: a ``[train]`` table of ``SamplerConfig`` fields for the
training sampler, and ``[test.NAME]`` tables of overrides, each a held-out condition (when any is
given, they replace the default conditions).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from classifiers.analytic import AnalyticConfig, AnalyticIsolator
from classifiers.signatures import EmpiricalConfig, empirical_signature, structural_signature
from rover_fdir_env.envs.episodes import RewardConfig
from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT
from rover_fdir_env.scenarios import FAULT_SCALES, SamplerConfig
from rover_fdir_env.storage import json_ready, read_toml, write_json
from training.datasets import (
    DatasetConfig,
    EpisodeArrays,
    LocalBackend,
    ShardBackend,
    generate_dataset,
    load_dataset,
)
from training.metrics import EpisodeRecord, evaluate, tradeoff_curve
from training.reinforcement import RLConfig, train_policy
from training.supervised import SupervisedConfig, train_classifier

TRAIN_SAMPLER = SamplerConfig(
    profiles=("step", "ramp", "stuck", "gain"),
    output_magnitude=(0.2, 1.5),
    input_magnitude=(0.2, 1.5),
    process_magnitude=(0.2, 1.5),
    gain_magnitude=(0.05, 0.3),
    onset=(3.0, 20.0),
    noise_level=1.0,
    mismatch_level=0.05,
    disturbance_probability=0.2,
    disturbance_level=1.0,
)
"""The training (and validation) distribution; intermittent faults are left out on purpose."""

FINE_TUNING = RLConfig(
    total_timesteps=100_000, num_envs=32, learning_rate=3e-5, clip_range=0.1, ent_coef=0.0
)
"""PPO after cloning the training episodes: small steps (``training.reinforcement``)."""

DEFAULT_CONDITIONS: dict[str, dict[str, Any]] = {
    "in_distribution": {},
    "smaller_faults": {
        "output_magnitude": (0.05, 0.2),
        "input_magnitude": (0.05, 0.2),
        "process_magnitude": (0.05, 0.2),
        "gain_magnitude": (0.02, 0.05),
    },
    "larger_faults": {
        "output_magnitude": (1.5, 4.0),
        "input_magnitude": (1.5, 3.0),
        "process_magnitude": (1.5, 3.0),
        "gain_magnitude": (0.3, 0.6),
    },
    "late_onset_paper_path": {"onset": (20.0, 27.0), "random_paths": False},
    "double_noise": {"noise_level": 2.0},
    "mismatch_10_percent": {"mismatch_level": 0.10},
    "disturbances": {"disturbance_probability": 1.0, "disturbance_level": 2.0},
    "unseen_profile_intermittent": {"profiles": ("intermittent",)},
}
"""Held-out test conditions, as overrides of the training sampler."""


CONDITION_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
"""A held-out condition's name: it becomes a folder name, so no separators, dots or spaces."""


@dataclass(frozen=True)
class BenchmarkConfig:
    """Sizes and settings of one benchmark run."""

    train_episodes: int = 1024
    validation_episodes: int = 256
    test_episodes_per_condition: int = 48
    target_false_alarm_rate: float = 0.05  # share of validation episodes with a false alarm
    persistence: int = 3  # samples a score must stay above threshold to declare
    seed: int = 0
    supervised: SupervisedConfig = field(default_factory=SupervisedConfig)
    rl: RLConfig = dataclasses.replace(FINE_TUNING, total_timesteps=400_000)
    rl_reward: RewardConfig = field(default_factory=RewardConfig)  # the env's, while PPO trains
    train_sampler: SamplerConfig = TRAIN_SAMPLER
    conditions: Mapping[str, Mapping[str, Any]] = field(
        default_factory=lambda: dict(DEFAULT_CONDITIONS)
    )

    def __post_init__(self) -> None:
        if not 0.0 <= self.target_false_alarm_rate <= 1.0:
            raise ValueError(
                f"target_false_alarm_rate must be in [0, 1], got {self.target_false_alarm_rate!r}"
            )
        for name in (
            "train_episodes",
            "validation_episodes",
            "test_episodes_per_condition",
            "persistence",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(
                    f"BenchmarkConfig.{name} must be >= 1, got {getattr(self, name)!r}"
                )
        if not self.conditions:
            raise ValueError("BenchmarkConfig.conditions must name at least one held-out condition")
        self.rl.check_episodes(self.train_sampler)  # now, not after datasets and training
        for name in self.conditions:
            if not isinstance(name, str) or not CONDITION_NAME.fullmatch(name):
                raise ValueError(
                    f"BenchmarkConfig.conditions: {name!r} is not a condition name; allowed: "
                    "1-64 letters, digits, '_' or '-', starting with a letter or digit (it names "
                    "a folder under --out)"
                )
            self.rl.check_episodes(self.condition_sampler(name))  # every override, now

    @classmethod
    def quick(cls, **changes: Any) -> BenchmarkConfig:
        """The small default ``make demo`` runs (under 10 minutes on 2 cores)."""
        base = dict(
            train_episodes=256,
            validation_episodes=64,
            test_episodes_per_condition=13,
            supervised=SupervisedConfig(epochs=20, patience=5),
            rl=FINE_TUNING,
        )
        return cls(**{**base, **changes})

    def condition_sampler(self, name: str) -> SamplerConfig:
        """The sampler of one held-out condition."""
        overrides = dict(self.conditions[name])
        return SamplerConfig.from_mapping({**_sampler_mapping(self.train_sampler), **overrides})

    @property
    def test_episodes(self) -> int:
        """Held-out episodes over all conditions."""
        return self.test_episodes_per_condition * len(self.conditions)


def _sampler_mapping(sampler: SamplerConfig) -> dict[str, Any]:
    return {f.name: getattr(sampler, f.name) for f in dataclasses.fields(sampler)}


def read_scenarios_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``BenchmarkConfig`` changes from a TOML file (``[train]`` and ``[test.NAME]`` tables)."""
    document = read_toml(path)
    unknown = sorted(set(document) - {"train", "test"})
    if unknown:
        raise ValueError(f"{path}: unknown tables {unknown}; allowed: train, test")
    changes: dict[str, Any] = {}
    train = TRAIN_SAMPLER
    if "train" in document:
        if not isinstance(document["train"], dict):
            raise ValueError(f"{path}: train must be a [train] table of SamplerConfig fields")
        train = SamplerConfig.from_mapping({**_sampler_mapping(TRAIN_SAMPLER), **document["train"]})
        changes["train_sampler"] = train
    if "test" in document:
        tests = document["test"]
        if not isinstance(tests, dict) or not all(isinstance(t, dict) for t in tests.values()):
            raise ValueError(f"{path}: test conditions must be [test.NAME] tables of overrides")
        for name, table in tests.items():
            try:
                SamplerConfig.from_mapping({**_sampler_mapping(train), **table})
            except ValueError as error:
                raise ValueError(f"{path}: [test.{name}]: {error}") from None
        changes["conditions"] = {name: dict(table) for name, table in tests.items()}
    return changes


# --- data -------------------------------------------------------------------------------------


def dataset_split(
    folder: Path,
    sampler: SamplerConfig,
    n_episodes: int,
    seed: int,
    backend: ShardBackend,
    progress: bool,
) -> EpisodeArrays:
    """One split (train, validation, a test condition): generated or resumed in ``folder`` at
    the decision period, then loaded."""
    config = DatasetConfig(
        sampler=sampler, n_episodes=n_episodes, seed=seed, stride=10, shard_size=32
    )
    generate_dataset(folder, config, progress=progress, backend=backend)
    return load_dataset(folder)


def _records(arrays: EpisodeArrays, decisions: np.ndarray) -> list[EpisodeRecord]:
    records = []
    for episode, row in zip(arrays.episodes, decisions, strict=True):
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


# --- thresholds at a matched false-alarm rate -------------------------------------------------


def persistent(scores: np.ndarray, persistence: int) -> np.ndarray:
    """Causal minimum of ``scores (E, T)`` over the last ``persistence`` samples."""
    padded = np.concatenate([np.full((scores.shape[0], persistence - 1), -np.inf), scores], axis=1)
    windows = np.lib.stride_tricks.sliding_window_view(padded, persistence, axis=1)
    return windows.min(axis=-1)


def _pre_fault_peaks(scores: np.ndarray, arrays: EpisodeArrays) -> np.ndarray:
    """Largest score of each episode while no fault acts (whole episode when fault-free)."""
    peaks = np.empty(len(scores))
    for k, episode in enumerate(arrays.episodes):
        quiet = (
            arrays.time < episode["onset"] if episode["fault_class"] != NO_FAULT else slice(None)
        )
        values = scores[k][quiet]
        peaks[k] = values.max() if values.size else -np.inf
    return peaks


def matched_threshold(scores: np.ndarray, arrays: EpisodeArrays, target: float) -> float:
    """The lowest threshold whose false-alarm rate on these (validation) episodes is <= target;
    an episode alarms falsely when its score exceeds the threshold while no fault acts."""
    peaks = np.sort(np.nan_to_num(_pre_fault_peaks(scores, arrays), nan=np.inf))[::-1]
    allowed = int(math.floor(target * len(peaks) + 1e-9))
    if allowed >= len(peaks):
        return -np.inf
    return float(np.nextafter(peaks[allowed], np.inf))


def latched_decisions(
    scores: np.ndarray, classes: np.ndarray, threshold: float, follow: bool
) -> np.ndarray:
    """Per-step decisions: ``no_fault`` until the score first exceeds ``threshold``, then the
    class at that step (``follow=False``: latched, as an env declaration) or at each step."""
    alarm = np.logical_or.accumulate(scores >= threshold, axis=1)
    names = np.array(FAULT_CLASSES)
    if not follow:
        first = np.where(alarm.any(axis=1), alarm.argmax(axis=1), 0)
        classes = np.repeat(
            classes[np.arange(len(classes)), first][:, None], classes.shape[1], axis=1
        )
    return np.where(alarm, names[classes], NO_FAULT)


# --- the three methods ------------------------------------------------------------------------


@dataclass
class MethodOutput:
    """What a method produced on one set of episodes."""

    scores: np.ndarray  # (E, T) detection score, compared with ``threshold``
    decisions: np.ndarray  # (E, T) str


class Method(Protocol):
    """What the benchmark needs of a diagnoser."""

    name: str
    threshold: float

    def calibrate(self, validation: EpisodeArrays, target: float) -> None:
        """Choose the threshold on validation episodes."""
        ...

    def run(self, arrays: EpisodeArrays) -> MethodOutput:
        """Scores and decisions on a set of episodes."""
        ...


class AnalyticMethod:
    """The signature-matrix baseline, with its threshold scale matched on validation."""

    name = "analytic"

    def __init__(self, train: EpisodeArrays, sample_period: float, progress: bool) -> None:
        structural = structural_signature(train.residual_names)
        empirical = empirical_signature(EmpiricalConfig()).for_residuals(train.residual_names)
        config = AnalyticConfig(
            dt=sample_period,
            persistence_steps=1,
            isolation_persistence_steps=max(1, int(round(0.5 / sample_period))),
        )
        self.isolator = AnalyticIsolator(structural.union(empirical), config, response=empirical)
        nominal = [
            r
            for r, e in zip(train.residuals, train.episodes, strict=True)
            if e["fault_class"] == NO_FAULT
        ]
        self.isolator.fit(nominal, train.residual_names)
        self.threshold = 1.0  # the detector alarms where its score exceeds 1
        self.threshold_scale = 1.0

    def raw_scores(self, arrays: EpisodeArrays) -> np.ndarray:
        return np.stack([self.isolator.detection_score(r) for r in arrays.residuals])

    def calibrate(self, validation: EpisodeArrays, target: float) -> None:
        """Scale the detector's thresholds so validation false alarms meet the target."""
        scale = max(matched_threshold(self.raw_scores(validation), validation, target), 1e-300)
        self.isolator.thresholds = self.isolator.thresholds * scale
        self.threshold_scale = scale  # the score is now relative to the scaled thresholds

    def run(self, arrays: EpisodeArrays) -> MethodOutput:
        diagnoses = [self.isolator.diagnose(r) for r in arrays.residuals]
        scores = np.stack([d.score for d in diagnoses])
        return MethodOutput(
            scores, np.stack([np.asarray(d.decisions, dtype=str) for d in diagnoses])
        )


class SupervisedMethod:
    """A torch classifier: score ``1 - p(no_fault)``, class the most probable fault."""

    name = "supervised"

    def __init__(
        self,
        train: EpisodeArrays,
        validation: EpisodeArrays,
        config: SupervisedConfig,
        out: Path,
        persistence: int,
        progress: bool,
    ) -> None:
        self.classifier = train_classifier(
            train, validation, config, log_dir=out / "tensorboard", progress=progress
        )
        self.classifier.save(out / f"classifier-{config.model}.pt")
        self.persistence = persistence
        self.threshold = 0.5

    def raw(self, arrays: EpisodeArrays) -> tuple[np.ndarray, np.ndarray]:
        probabilities = self.classifier.probabilities(arrays.residuals)
        score = persistent(1.0 - probabilities[..., 0], self.persistence)
        return score, probabilities[..., 1:].argmax(axis=-1)

    def calibrate(self, validation: EpisodeArrays, target: float) -> None:
        self.threshold = matched_threshold(self.raw(validation)[0], validation, target)

    def run(self, arrays: EpisodeArrays) -> MethodOutput:
        scores, classes = self.raw(arrays)
        return MethodOutput(scores, latched_decisions(scores, classes, self.threshold, follow=True))


class ReinforcementMethod:
    """An SB3 policy replayed offline: score P(declare), class its most probable declaration.

    The policy is cloned from the training episodes, then fine-tuned by PPO on the env.
    """

    name = "rl"

    def __init__(
        self,
        sampler: SamplerConfig,
        config: RLConfig,
        out: Path,
        persistence: int,
        progress: bool,
        demonstrations: EpisodeArrays | None = None,
        reward: RewardConfig | None = None,
    ) -> None:
        self.policy = train_policy(
            sampler, config, out, progress=progress, demonstrations=demonstrations, reward=reward
        )
        self.persistence = persistence
        self.threshold = 0.5

    def raw(self, arrays: EpisodeArrays) -> tuple[np.ndarray, np.ndarray]:
        score, classes = self.policy.isolator.scores(arrays.residuals)
        return persistent(score, self.persistence), classes

    def calibrate(self, validation: EpisodeArrays, target: float) -> None:
        self.threshold = matched_threshold(self.raw(validation)[0], validation, target)

    def run(self, arrays: EpisodeArrays) -> MethodOutput:
        scores, classes = self.raw(arrays)
        return MethodOutput(
            scores, latched_decisions(scores, classes, self.threshold, follow=False)
        )


def calibrated_metrics(method: Method, validation: EpisodeArrays, target: float) -> dict:
    """Match the method's threshold on the validation episodes to the target false-alarm rate,
    then score it on them (``training.metrics.evaluate``)."""
    method.calibrate(validation, target)
    return evaluate(_records(validation, method.run(validation).decisions))


# --- the run ----------------------------------------------------------------------------------


def fault_to_noise_ratio(episode: dict, noise_level: float) -> float:
    """An additive fault's size against the sensor noise floor: its magnitude in units of the
    sampler's fault scale, over the 0.05 multiple that sits at the noise floor of
    ``SensorNoise.realistic()``, over the noise level (NaN for gain and stuck faults)."""
    if episode["fault_class"] == NO_FAULT or episode["profile"] in ("gain", "stuck"):
        return math.nan
    scale = FAULT_SCALES[episode["fault_mode"]]
    return abs(episode["magnitude"]) / scale / 0.05 / max(noise_level, 1e-9)


def run_benchmark(
    out_dir: str | os.PathLike[str],
    config: BenchmarkConfig,
    workers: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the whole benchmark into ``out_dir``; returns what ``metrics.json`` holds.

    Datasets are kept under ``out_dir/datasets`` and reused (resumed) by a later run with the
    same settings.
    """
    out = Path(out_dir)
    if out.is_dir() and any(out.iterdir()) and not (out / "datasets").is_dir():
        raise ValueError(
            f"{out} is not empty and holds no benchmark run; choose an empty folder (a folder a "
            "benchmark wrote is reused: its datasets are kept)"
        )
    started = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        now = time.perf_counter()
        timings[name] = round(now - since, 1)
        return now

    clock = started
    data = out / "datasets"
    backend = LocalBackend(workers)
    train = dataset_split(
        data / "train", config.train_sampler, config.train_episodes, config.seed, backend, progress
    )
    validation = dataset_split(
        data / "validation",
        config.train_sampler,
        config.validation_episodes,
        config.seed + 1,
        backend,
        progress,
    )
    tests = {
        name: dataset_split(
            data / f"test-{name}",
            config.condition_sampler(name),
            config.test_episodes_per_condition,
            config.seed + 2 + k,
            backend,
            progress,
        )
        for k, name in enumerate(config.conditions)
    }
    clock = lap("datasets", clock)
    sample_period = float(train.time[1] - train.time[0])

    methods = [AnalyticMethod(train, sample_period, progress)]
    clock = lap("analytic_calibration", clock)
    methods.append(
        SupervisedMethod(
            train, validation, config.supervised, out / "supervised", config.persistence, progress
        )
    )
    clock = lap("supervised_training", clock)
    methods.append(
        ReinforcementMethod(
            config.train_sampler,
            config.rl,
            out / "rl",
            config.persistence,
            progress,
            demonstrations=train,
            reward=config.rl_reward,
        )
    )
    clock = lap("rl_training", clock)

    results: dict[str, Any] = {
        "methods": {},
        "conditions": {},
        "operating_points": {},
        "tradeoff_curves": {},
        "accuracy_by_fault_to_noise": {},
    }
    outputs: dict[str, dict[str, MethodOutput]] = {}
    for method in methods:
        validation_metrics = calibrated_metrics(method, validation, config.target_false_alarm_rate)
        outputs[method.name] = {name: method.run(arrays) for name, arrays in tests.items()}
        records = {
            name: _records(tests[name], o.decisions) for name, o in outputs[method.name].items()
        }
        every = [r for name in tests for r in records[name]]
        results["methods"][method.name] = evaluate(every)
        results["conditions"][method.name] = {name: evaluate(r) for name, r in records.items()}
        results["operating_points"][method.name] = {
            "threshold": method.threshold,
            "validation_false_alarm_rate": validation_metrics["false_alarm_rate"],
            **({"threshold_scale": method.threshold_scale} if method.name == "analytic" else {}),
        }
        scores = np.concatenate([outputs[method.name][name].scores for name in tests])
        finite = scores[np.isfinite(scores)]
        sweep = np.unique(np.quantile(finite, np.linspace(0.0, 1.0, 41))) if finite.size else []
        results["tradeoff_curves"][method.name] = tradeoff_curve(list(scores), every, sweep)
        results["accuracy_by_fault_to_noise"][method.name] = _accuracy_by_ratio(
            tests, records, config
        )
    lap("evaluation", clock)
    timings["total"] = round(time.perf_counter() - started, 1)
    results = {
        "test_episodes": sum(len(a.episodes) for a in tests.values()),
        "target_false_alarm_rate": config.target_false_alarm_rate,
        "matched_on": "validation episodes",
        **results,
        "timings_s": timings,
        "config": dataclasses.asdict(config),
    }
    results = json_ready(results)
    write_json(out / "metrics.json", results)
    from training.report import write_report

    write_report(out, results, tests, outputs)
    return results


RATIO_BINS = (0.0, 2.0, 5.0, 10.0, 20.0, 50.0, math.inf)


def _accuracy_by_ratio(
    tests: dict[str, EpisodeArrays],
    records: dict[str, list[EpisodeRecord]],
    config: BenchmarkConfig,
) -> dict[str, list]:
    ratios, isolated = [], []
    for name, arrays in tests.items():
        level = config.condition_sampler(name).noise_level
        for episode, record in zip(arrays.episodes, records[name], strict=True):
            ratio = fault_to_noise_ratio(episode, level)
            if math.isfinite(ratio):
                ratios.append(ratio)
                isolated.append(bool(evaluate([record])["isolation_accuracy"]))
    ratios_array, isolated_array = np.array(ratios), np.array(isolated)
    out: dict[str, list] = {"bin_low": [], "bin_high": [], "episodes": [], "isolation_accuracy": []}
    for low, high in zip(RATIO_BINS[:-1], RATIO_BINS[1:], strict=True):
        inside = (ratios_array >= low) & (ratios_array < high)
        out["bin_low"].append(low)
        out["bin_high"].append(high)
        out["episodes"].append(int(inside.sum()))
        out["isolation_accuracy"].append(
            float(isolated_array[inside].mean()) if inside.any() else None
        )
    return out
