"""Learned against analytic isolation on one frozen test split, at one false-alarm rate.

The story in four steps (``rover-fdir benchmark --out DIR``):

1. **Data.**  Training episodes (``train_episodes``, simulated on the fly from their manifest,
   never stored) and validation episodes come from the training sampler; the operating point
   also sees ``validation_driving_hours`` of fault-free driving.  The test episodes are the
   frozen split of ``training.presets``: held-out conditions (smaller and larger faults, late
   onsets on the paper's path, twice the noise, +-10 % mismatch, loads on every run, the
   intermittent profile training never saw, and an in-distribution set), each with at least
   ``faulty_per_condition`` faulty episodes, from a seed no training setting moves.
2. **Methods.**  Every method is an isolator (``classifiers.protocol``): it is fitted on the
   training and validation episodes and gives causal per-sample scores and classes.  The built-in
   ones are in ``training.isolators``; ``--method module:Class`` adds a user's.
3. **One operating point.**  Each method's threshold is matched on the validation driving to
   ``false_alarms_per_hour`` alarm onsets per hour of fault-free driving
   (``training.operating_point``); test faults never tune anything.
4. **Scoring.**  ``training.metrics`` scores every method on every test episode, with 95 %
   intervals, and on the faults the residuals show at all (``training.visibility``: each test
   fault against its fault-free twin); ``metrics.json`` holds the numbers and ``report.md`` the
   tables and plots.

``--scenarios FILE`` takes a TOML file: a ``[train]`` table of ``SamplerConfig`` fields for the
training sampler, and ``[test.NAME]`` tables of overrides, each a held-out condition (when any is
given, they replace the default conditions and the split is named ``custom``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from classifiers.analytic import AnalyticConfig
from classifiers.features import FeatureConfig
from classifiers.magnitude import class_magnitude
from classifiers.protocol import (
    Isolator,
    IsolatorOutput,
    detection_score,
    load_isolator,
    remember_outputs,
)
from rover_fdir_env.envs.tasks import DiagnoseReward
from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT
from rover_fdir_env.plumbing import is_finite_number, json_ready, read_toml, write_json
from rover_fdir_env.scenarios import FAULT_SCALES, SamplerConfig
from training.datasets import (
    DatasetConfig,
    EpisodeArrays,
    LocalBackend,
    ShardBackend,
    fingerprint,
    generate_dataset,
    load_dataset,
)
from training.isolators import BUILT_IN, ENSEMBLE_MEMBERS, build_isolator
from training.metrics import evaluate, score_episode, share_with_interval, tradeoff_curve
from training.operating_point import (
    OperatingPoint,
    decisions,
    episode_records,
    match_alarm_rate,
    persistent,
)
from training.presets import (
    DEFAULT_CONDITIONS,
    FINE_TUNING,
    FROM_REWARD,
    TRAIN_SAMPLER,
    TestSplit,
    sampler_mapping,
    with_overrides,
)
from training.reinforcement import RLConfig
from training.supervised import SupervisedConfig
from training.visibility import (
    RESPONSE_DELAY_S,
    RESPONSE_WINDOW_S,
    VISIBLE_RATIO,
    fault_visibility,
    visible,
)

SUPERVISED = SupervisedConfig(
    model="gru",
    width=128,
    epochs=10,
    patience=3,
    batch_size=32,
    schedule="cosine",
    fresh_episodes=True,
)
"""The benchmark's classifier: a GRU of 128 units over the 0.1 s block means (a measured choice:
on 4,096 training episodes it isolated 0.78 with 64 units and 8 epochs, 0.87 with 128 and 14).
Its learning rate falls along half a cosine over the 10 epochs: at a constant 3e-3 the
validation loss jumped between 0.256 and 0.303 over epochs 3-9 and the best stood at 0.256;
with the cosine it fell to 0.241 (chosen on that validation loss; on the default split the
GRU then isolated 0.894 [0.882, 0.905], from 0.856).  Given each residual's shift from its run's
start level (the mean over 1-3 s) as a second input beside it, as the gradient boosting has it,
the same GRU isolated 0.842 on the ensemble's tuning split against 0.844 without (1,400 faulty
episodes, :mod:`classifiers.ensemble`): it learns the start level itself, so that input is not
kept.  On the same 16,384 episodes every epoch its training loss fell to 0.198 while the
validation loss stayed at 0.240: it learnt those episodes.  With ``fresh_episodes`` (each epoch
after the first on 16,384 new ones, 163,840 in all) the validation loss fell to 0.221, the
training loss staying above it (0.259), and the GRU isolated 0.857 on the tuning split against
0.844, the ensemble 0.881 against 0.879; simulating the new episodes takes about 150 s an
epoch.  ``--quick`` keeps one set: its 10-minute budget has no room for the simulation."""

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BenchmarkConfig:
    """Sizes and settings of one benchmark run (the default; :meth:`quick` is ``make demo``)."""

    train_episodes: int = 16_384
    validation_episodes: int = 512
    validation_driving_hours: float = 10.0  # fault-free driving the operating point sees
    false_alarms_per_hour: float = 1.0  # every method's operating point
    persistence: int = 3  # samples a score must stay above threshold to alarm
    faulty_per_condition: int = 350  # of the test split
    seed: int = 0  # training and validation data, and every method's own seed
    methods: tuple[str, ...] = BUILT_IN
    analytic: AnalyticConfig = field(default_factory=AnalyticConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    supervised: SupervisedConfig = field(default_factory=lambda: SUPERVISED)
    rl: RLConfig = dataclasses.replace(FINE_TUNING, total_timesteps=400_000)
    rl_reward: DiagnoseReward = field(default_factory=DiagnoseReward)  # the env's, while PPO trains
    rl_demonstrations: int = 16_384  # training episodes the policy is cloned from (FINE_TUNING)
    rl_from_reward: RLConfig = FROM_REWARD  # DQN from the reward alone, no cloning
    train_sampler: SamplerConfig = TRAIN_SAMPLER
    conditions: Mapping[str, Mapping[str, Any]] = field(
        default_factory=lambda: dict(DEFAULT_CONDITIONS)
    )

    def __post_init__(self) -> None:
        for name in (
            "train_episodes",
            "validation_episodes",
            "persistence",
            "faulty_per_condition",
            "rl_demonstrations",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"BenchmarkConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("validation_driving_hours", "false_alarms_per_hour"):
            value = getattr(self, name)
            if not is_finite_number(value) or value <= 0:
                raise ValueError(f"BenchmarkConfig.{name} must be a number > 0, got {value!r}")
        if not self.methods or len(set(self.methods)) != len(self.methods):
            raise ValueError(
                f"BenchmarkConfig.methods must name one or more distinct methods ({BUILT_IN} "
                f"or module:Class), got {self.methods!r}"
            )
        for method in self.methods:
            if method not in BUILT_IN and ":" not in method:
                raise ValueError(
                    f"BenchmarkConfig.methods: unknown method {method!r}; allowed: "
                    f"{', '.join(BUILT_IN)}, or module:Class for your own"
                )
        self.split  # noqa: B018  (checks the condition names now)
        for method, rl in (("rl", self.rl), ("rl_from_reward", self.rl_from_reward)):
            if method in self.methods:
                if rl.task != "diagnose":
                    raise ValueError(
                        f"BenchmarkConfig.{method}.task must be 'diagnose': the benchmark "
                        f"replays per-step diagnoses on stored episodes, got {rl.task!r}"
                    )
                rl.reward(self.rl_reward)  # refuses a reward of the other task
                rl.check_episodes(self.train_sampler)  # now, not after datasets and training
                for name in self.conditions:
                    rl.check_episodes(self.condition_sampler(name))

    @classmethod
    def quick(cls, **changes: Any) -> BenchmarkConfig:
        """The small default ``make demo`` runs (6-10 minutes on 2 cores).

        Its 4,096 training episodes are the fewest at which the best method's accuracy comes
        within 0.05 of the default run's (``features``: 0.829 from 2,048, 0.859 from 4,096,
        0.889 from the default 16,384); the GRU sees each of them 4 times, as many gradient
        steps as 8 epochs of 2,048.
        """
        base = dict(
            train_episodes=4096,
            faulty_per_condition=100,
            supervised=dataclasses.replace(SUPERVISED, epochs=4, fresh_episodes=False),
            rl=dataclasses.replace(FINE_TUNING, total_timesteps=50_000),
            rl_demonstrations=4096,
            rl_from_reward=dataclasses.replace(FROM_REWARD, total_timesteps=500_000),
        )
        return cls(**{**base, **changes})

    @property
    def split(self) -> TestSplit:
        """The frozen test split these settings score on."""
        default = dict(self.conditions) == DEFAULT_CONDITIONS
        return TestSplit(
            name="rover-fdir-test" if default else "custom",
            faulty_per_condition=self.faulty_per_condition,
            conditions=dict(self.conditions),
        )

    def condition_sampler(self, name: str) -> SamplerConfig:
        """The sampler of one held-out condition."""
        return with_overrides(self.train_sampler, self.conditions[name])

    @property
    def driving_episodes(self) -> int:
        """Fault-free validation episodes that make up ``validation_driving_hours``."""
        return math.ceil(self.validation_driving_hours * 3600.0 / self.train_sampler.duration)


def read_scenarios_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``BenchmarkConfig`` changes from a TOML file (``[train]`` and ``[test.NAME]`` tables)."""
    document = read_toml(path, "scenarios file")
    unknown = sorted(set(document) - {"train", "test"})
    if unknown:
        raise ValueError(
            f"{path}: unknown top-level entries {unknown}; allowed: the tables [train] (sampler "
            "fields, e.g. noise_level = 1.0 under [train]) and [test.NAME]"
        )
    changes: dict[str, Any] = {}
    train = TRAIN_SAMPLER
    if "train" in document:
        if not isinstance(document["train"], dict):
            raise ValueError(f"{path}: train must be a [train] table of SamplerConfig fields")
        try:
            train = SamplerConfig.from_mapping(
                {**sampler_mapping(TRAIN_SAMPLER), **document["train"]}
            )
        except ValueError as error:
            raise ValueError(f"{path}: [train]: {error}") from None
        changes["train_sampler"] = train
    if "test" in document:
        tests = document["test"]
        if not isinstance(tests, dict) or not all(isinstance(t, dict) for t in tests.values()):
            raise ValueError(f"{path}: test conditions must be [test.NAME] tables of overrides")
        if not tests:
            raise ValueError(f"{path}: [test] holds no [test.NAME] table; name at least one")
        for name, table in tests.items():
            try:
                with_overrides(train, table)
            except ValueError as error:
                raise ValueError(f"{path}: [test.{name}]: {error}") from None
        changes["conditions"] = {name: dict(table) for name, table in tests.items()}
    return changes


# --- data -------------------------------------------------------------------------------------


def split_config(
    sampler: SamplerConfig, n_episodes: int, seed: int, scenarios_only: bool = False
) -> DatasetConfig:
    """One split's dataset at the decision period (``scenarios_only``: only the manifest is
    stored, the episodes are simulated on loading)."""
    return DatasetConfig(
        sampler=sampler,
        n_episodes=n_episodes,
        seed=seed,
        stride=10,
        shard_size=64,
        scenarios_only=scenarios_only,
    )


def dataset_split(
    folder: Path,
    sampler: SamplerConfig,
    n_episodes: int,
    seed: int,
    backend: ShardBackend,
    progress: bool,
    scenarios_only: bool = False,
) -> EpisodeArrays:
    """One split (:func:`split_config`) generated or resumed in ``folder``, then loaded."""
    config = split_config(sampler, n_episodes, seed, scenarios_only)
    return stored_split(folder, config, backend, progress)


def stored_split(
    folder: Path, config: DatasetConfig, backend: ShardBackend, progress: bool
) -> EpisodeArrays:
    """A dataset generated or resumed in ``folder``, then loaded."""
    generate_dataset(folder, config, progress=progress, backend=backend)
    return load_dataset(folder, progress=progress)


def split_folder(data: Path, name: str, config: DatasetConfig) -> Path:
    """``data/<name>-<fingerprint>``: the benchmark's folder for one split.

    Keyed by the dataset's fingerprint (its settings and the project's version), so a run with
    other settings or after an upgrade generates its splits beside the ones already there instead
    of refusing them, and a run back on the old settings finds its splits again (an hour of
    simulation on the default settings)."""
    return data / f"{name}-{fingerprint(config)}"


def note_other_splits(data: Path, used: list[Path]) -> None:
    """Log the folders under ``data`` this run did not use, with their size: splits of other
    settings or versions (or of the layout before :func:`split_folder`), kept until deleted."""
    others = sorted(p for p in data.iterdir() if p.is_dir() and p not in used)
    if not others:
        return
    size = sum(f.stat().st_size for p in others for f in p.rglob("*") if f.is_file())
    log.info(
        "%s also holds %d dataset%s of other settings or versions (%.0f MB), not used by this "
        "run: %s; delete what you no longer need",
        data,
        len(others),
        "" if len(others) == 1 else "s",
        size / 1e6,
        ", ".join(p.name for p in others),
    )


def fault_to_noise_ratio(episode: dict, noise_level: float) -> float:
    """An additive fault's size against the sensor noise floor: its magnitude in units of the
    sampler's fault scale, over the 0.05 multiple that sits at the noise floor of
    ``SensorNoise.realistic()``, over the noise level (NaN for gain and stuck faults)."""
    if episode["fault_class"] == NO_FAULT or episode["profile"] in ("gain", "stuck"):
        return math.nan
    scale = FAULT_SCALES[episode["fault_mode"]]
    return abs(episode["magnitude"]) / scale / 0.05 / max(noise_level, 1e-9)


# --- one method -------------------------------------------------------------------------------


@dataclass
class MethodResult:
    """One method on the test split: its operating point, outputs and decisions per condition."""

    point: OperatingPoint
    outputs: dict[str, IsolatorOutput]
    decisions: dict[str, np.ndarray]
    fit_s: float
    output_s: float  # its outputs on the validation and test sets, and the operating point
    trip_levels: list[dict] | None = None  # an analytic scheme's trips (``trip_levels()``)


def score_method(
    isolator: Isolator,
    train: EpisodeArrays,
    validation: list[EpisodeArrays],
    tests: Mapping[str, EpisodeArrays],
    config: BenchmarkConfig,
) -> MethodResult:
    """Fit one isolator (unless its ``fitted`` says it is: an ensemble's member scored before, or
    one a caller fitted), match its threshold on the validation sets, decide on every test set."""
    started = time.perf_counter()
    if not getattr(isolator, "fitted", False):
        isolator.fit(train, validation[0])
    fit_s = time.perf_counter() - started
    held = [persistent(detection_score(isolator, v), config.persistence) for v in validation]
    point = match_alarm_rate(held, validation, config.false_alarms_per_hour)
    once = bool(getattr(isolator, "declares_once", False))
    outputs = {name: isolator.output(arrays) for name, arrays in tests.items()}
    decided = {
        name: decisions(output, point.threshold, config.persistence, once)
        for name, output in outputs.items()
    }
    trips = isolator.trip_levels() if hasattr(isolator, "trip_levels") else None
    output_s = time.perf_counter() - started - fit_s
    return MethodResult(point, outputs, decided, fit_s, output_s, trips)


def magnitude_errors(arrays: EpisodeArrays, output: IsolatorOutput, decided: np.ndarray) -> list:
    """Relative errors ``|estimate - true| / |true|`` of the final magnitude estimate, on the
    step faults the method isolated and estimated (``true``: what the estimate should read,
    ``classifiers.magnitude.class_magnitude``).  The estimate is that of the class the output
    names at the last sample, which must be the class decided (a ``declares_once`` method's
    decision is the class it named at its alarm)."""
    if output.magnitude is None:
        return []
    errors = []
    for k, episode in enumerate(arrays.episodes):
        estimate = output.magnitude[k, -1]
        if (
            episode["profile"] == "step"
            and decided[k, -1] == episode["fault_class"]
            and FAULT_CLASSES[output.fault_class[k, -1]] == episode["fault_class"]
            and math.isfinite(estimate)
            and episode["magnitude"]
        ):
            true = class_magnitude(episode["fault_mode"], episode["magnitude"])
            errors.append(abs(estimate - true) / abs(true))
    return errors


MAGNITUDE_TOLERANCE = 0.1
"""Relative error within which a magnitude estimate counts as right (``within_10_percent``)."""


def _magnitude_summary(errors: list) -> dict[str, Any]:
    """How many step faults were isolated and estimated, the median relative error, and the
    share within ``MAGNITUDE_TOLERANCE`` with its Wilson interval."""
    within, interval = share_with_interval([e <= MAGNITUDE_TOLERANCE for e in errors])
    return {
        "n_estimated": len(errors),
        "median_relative_error": float(np.median(errors)) if errors else None,
        "within_10_percent": within,
        "within_10_percent_ci95": interval,
    }


# --- the run ----------------------------------------------------------------------------------


def run_benchmark(
    out_dir: str | os.PathLike[str],
    config: BenchmarkConfig,
    workers: int | None = None,
    progress: bool = True,
    isolators: Mapping[str, Isolator] | None = None,
) -> dict[str, Any]:
    """Run the whole benchmark into ``out_dir``; returns what ``metrics.json`` holds.

    Stored datasets are kept under ``out_dir/datasets``, one folder per split and settings
    (:func:`split_folder`), and reused (resumed) by a later run with the same settings.
    ``isolators`` gives ready-made isolators by name (e.g. from a notebook); the others of
    ``config.methods`` are built (:func:`training.isolators.build_isolator`).
    """
    out = Path(out_dir)
    if out.is_dir() and any(out.iterdir()) and not (out / "datasets").is_dir():
        raise ValueError(
            f"{out} is not empty and holds no benchmark run; choose an empty folder (a folder a "
            "benchmark wrote is reused: its datasets are kept)"
        )
    for method in config.methods:
        if method not in BUILT_IN and method not in (isolators or {}):
            load_isolator(method)  # a bad module:Class is refused now, not after the datasets
    started = time.perf_counter()
    timings: dict[str, float] = {}
    split = config.split
    split_fingerprint = split.fingerprint(config.train_sampler)
    data = out / "datasets"
    backend = LocalBackend(workers)
    driving_sampler = dataclasses.replace(config.train_sampler, no_fault_probability=1.0)
    configs = {
        "validation": split_config(
            config.train_sampler, config.validation_episodes, config.seed + 1
        ),
        "validation-driving": split_config(
            driving_sampler, config.driving_episodes, config.seed + 2
        ),
        **{
            f"test-{name}": split.dataset_config(name, config.train_sampler)
            for name in split.conditions
        },
        "train": split_config(
            config.train_sampler, config.train_episodes, config.seed, scenarios_only=True
        ),
    }
    folders = {name: split_folder(data, name, c) for name, c in configs.items()}
    # One line a phase, so a run without a terminal (no bars) says what it is doing.
    log.info("datasets: %d splits under %s, generating what is missing", len(configs), data)
    loaded = {
        name: stored_split(folders[name], c, backend, progress) for name, c in configs.items()
    }
    note_other_splits(data, list(folders.values()))
    validation = [loaded["validation"], loaded["validation-driving"]]
    tests = {name: loaded[f"test-{name}"] for name in split.conditions}
    train = loaded["train"]
    timings["datasets"] = round(time.perf_counter() - started, 1)
    log.info("datasets ready in %.0f s", timings["datasets"])
    clock = time.perf_counter()
    visibility = {
        name: fault_visibility(
            split.dataset_config(name, config.train_sampler),
            arrays,
            validation[1].residuals,
            progress,
        )
        for name, arrays in tests.items()
    }
    timings["visibility"] = round(time.perf_counter() - clock, 1)

    built = dict(isolators or {})
    results: dict[str, MethodResult] = {}
    for number, method in enumerate(
        tqdm(config.methods, desc="methods", unit="method", disable=not progress), start=1
    ):
        log.info("method %d of %d: %s", number, len(config.methods), method)
        if method not in built:
            built[method] = build_isolator(method, config, out / method, progress, built)
            if method in ENSEMBLE_MEMBERS and "ensemble" in config.methods:
                remember_outputs(built[method])  # the ensemble reads the same sets again
        isolator = built[method]
        results[isolator.name] = score_method(isolator, train, validation, tests, config)
        timings[f"{isolator.name}_fit"] = round(results[isolator.name].fit_s, 1)
        timings[f"{isolator.name}_outputs"] = round(results[isolator.name].output_s, 1)
        log.info(
            "%s: fitted in %.0f s, scored on validation and test in %.0f s",
            isolator.name,
            results[isolator.name].fit_s,
            results[isolator.name].output_s,
        )
    clock = time.perf_counter()
    metrics = _metrics(results, tests, config, visibility)
    timings["evaluation"] = round(time.perf_counter() - clock, 1)
    timings["total"] = round(time.perf_counter() - started, 1)
    metrics = json_ready(
        {
            "test_episodes": sum(len(a.episodes) for a in tests.values()),
            "n_faulty": sum(
                e["fault_class"] != NO_FAULT for a in tests.values() for e in a.episodes
            ),
            **metrics,
            "operating_point": {
                "target_false_alarms_per_hour": config.false_alarms_per_hour,
                "validation_hours": next(iter(results.values())).point.validation_hours,
                "persistence_samples": config.persistence,
                "split": {
                    "name": split.name,
                    "version": split.version,
                    "fingerprint": split_fingerprint,
                    "faulty_per_condition": split.faulty_per_condition,
                },
                "methods": {
                    name: {
                        "threshold": r.point.threshold,
                        "validation_false_alarms": r.point.validation_alarms,
                        "validation_false_alarms_per_hour": r.point.validation_per_hour,
                    }
                    for name, r in results.items()
                },
            },
            "timings_s": timings,
            "config": dataclasses.asdict(config),
        }
    )
    write_json(out / "metrics.json", metrics)
    from training.report import write_report

    write_report(out, metrics, tests, results)
    return metrics


def _metrics(
    results: Mapping[str, MethodResult],
    tests: Mapping[str, EpisodeArrays],
    config: BenchmarkConfig,
    visibility: Mapping[str, np.ndarray],
) -> dict[str, Any]:
    """``methods``, ``conditions``, the trade-off curves, the accuracy by fault-to-noise and the
    faults the residuals show (``visibility``, per test set: each episode's, NaN if fault-free)."""
    out: dict[str, Any] = {
        "methods": {},
        "conditions": {name: {} for name in tests},
        "tradeoff_curves": {},
        "accuracy_by_fault_to_noise": {},
        "visibility": _visibility_summary(tests, visibility),
    }
    for method, result in results.items():
        records = {name: episode_records(tests[name], result.decisions[name]) for name in tests}
        isolated = {
            name: np.array([bool(score_episode(r).isolated) for r in records[name]])
            for name in tests
        }
        errors = {
            name: magnitude_errors(tests[name], result.outputs[name], result.decisions[name])
            for name in tests
        }
        every = [r for name in tests for r in records[name]]
        out["methods"][method] = {
            **evaluate(every),
            **_visible_accuracy(
                np.concatenate([isolated[name] for name in tests]),
                np.concatenate([visibility[name] for name in tests]),
            ),
            "magnitude": _magnitude_summary([e for name in tests for e in errors[name]]),
            **({"trip_levels": result.trip_levels} if result.trip_levels else {}),
        }
        for name in tests:
            out["conditions"][name][method] = {
                **evaluate(records[name]),
                **_visible_accuracy(isolated[name], visibility[name]),
                "magnitude": _magnitude_summary(errors[name]),
            }
        held = np.concatenate(
            [persistent(result.outputs[name].score, config.persistence) for name in tests]
        )
        finite = held[np.isfinite(held)]
        sweep = np.unique(np.quantile(finite, np.linspace(0.0, 1.0, 41))) if finite.size else []
        out["tradeoff_curves"][method] = tradeoff_curve(list(held), every, sweep)
        out["accuracy_by_fault_to_noise"][method] = _accuracy_by_ratio(tests, isolated, config)
    return out


def _visible_accuracy(isolated: np.ndarray, visibility: np.ndarray) -> dict[str, Any]:
    """Isolation accuracy on the visible faults (``training.visibility``) and its interval."""
    shown = visible(visibility)
    accuracy, interval = share_with_interval(list(isolated[shown]))
    return {
        "n_visible": int(shown.sum()),
        "visible_isolation_accuracy": accuracy,
        "visible_isolation_accuracy_ci95": interval,
    }


def _visibility_summary(
    tests: Mapping[str, EpisodeArrays], visibility: Mapping[str, np.ndarray]
) -> dict[str, Any]:
    """The criterion, and the buried share of the test faults overall and per true class."""
    by_class: dict[str, list[bool]] = {}
    for name, arrays in tests.items():
        for episode, shown in zip(arrays.episodes, visible(visibility[name]), strict=True):
            if episode["fault_class"] != NO_FAULT:
                by_class.setdefault(episode["fault_class"], []).append(not shown)
    buried = [flag for flags in by_class.values() for flag in flags]
    return {
        "visible_ratio": VISIBLE_RATIO,
        "response_window_s": [RESPONSE_DELAY_S, RESPONSE_DELAY_S + RESPONSE_WINDOW_S],
        "n_faulty": len(buried),
        "n_buried": int(sum(buried)),
        "buried_share": sum(buried) / len(buried) if buried else None,
        "buried_share_by_class": {
            label: sum(flags) / len(flags) for label, flags in sorted(by_class.items())
        },
    }


RATIO_BINS = (0.0, 2.0, 5.0, 10.0, 20.0, 50.0, math.inf)


def _accuracy_by_ratio(
    tests: Mapping[str, EpisodeArrays],
    isolated_by_set: Mapping[str, np.ndarray],
    config: BenchmarkConfig,
) -> dict[str, list]:
    ratios, isolated = [], []
    for name, arrays in tests.items():
        level = config.condition_sampler(name).noise_level
        for episode, hit in zip(arrays.episodes, isolated_by_set[name], strict=True):
            ratio = fault_to_noise_ratio(episode, level)
            if math.isfinite(ratio):
                ratios.append(ratio)
                isolated.append(bool(hit))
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
