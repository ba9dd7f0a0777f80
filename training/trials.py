"""The trials of a sweep: the sweep file's schema (:class:`SweepConfig`), one trial
(:func:`run_trial`) and the record each finished trial leaves (:func:`record_trial`).

:mod:`training.sweep` runs the sweep and :mod:`training.tuning` hands trials to Ray Tune; both
build on this module, which imports neither (the file format is documented in
:mod:`training.sweep`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rover_fdir_env.envs.tasks import REWARD_FIELDS, REWARDS, DeclareReward, DiagnoseReward
from rover_fdir_env.plumbing import check_count, json_ready, read_toml, replace_checked, write_json
from rover_fdir_env.scenarios import SamplerConfig
from training.datasets import EpisodeArrays
from training.isolators import ReinforcementIsolator, SupervisedIsolator
from training.metrics import evaluate
from training.operating_point import decisions, episode_records, match_alarm_rate, persistent
from training.presets import FINE_TUNING, TRAIN_SAMPLER
from training.reinforcement import RLConfig
from training.supervised import SupervisedConfig

METHODS: dict[str, type] = {"supervised": SupervisedConfig, "rl": RLConfig}
"""Sweepable methods and the config dataclass whose fields their search spaces name."""

METRICS: dict[str, str] = {
    "isolation_accuracy": "max",
    "classification_accuracy": "max",
    "missed_detection_rate": "min",
    "mean_hamming_distance": "min",
    "mean_detection_delay_s": "min",
    "mean_isolation_delay_s": "min",
}
"""Validation figures a sweep can optimise, each with its direction.  The false-alarm rate is
not one: every trial's threshold is matched to the same target on these episodes."""

REPORTED = (*METRICS, "false_alarm_rate")
"""What every trial reports."""

DISTRIBUTIONS = ("uniform", "loguniform", "randint", "choice", "grid")
MAX_TRIALS = 10_000
"""Most ``samples`` a sweep takes (each is a trial that trains a model)."""
REWARD_PREFIX = "reward."
NON_SWEEPABLE = ("seed", "net_arch")  # the seed is the sweep's; tuples do not come from TOML


@dataclass(frozen=True)
class SweepConfig:
    """One sweep: the method, its search space and how trials are scored (module docstring)."""

    method: str = "supervised"
    search: Mapping[str, Any] = field(default_factory=dict)
    fixed: Mapping[str, Any] = field(default_factory=dict)
    samples: int = 8
    metric: str = "isolation_accuracy"
    seed: int = 0
    cpus_per_trial: int = 1
    max_concurrent_trials: int | None = None
    false_alarms_per_hour: float = 1.0
    persistence: int = 3
    train_episodes: int = 128
    validation_episodes: int = 64
    sampler: SamplerConfig = TRAIN_SAMPLER

    def __post_init__(self) -> None:
        if not isinstance(self.method, str) or self.method not in METHODS:
            raise ValueError(
                f"sweep method must be one of {', '.join(METHODS)}; got {self.method!r}"
            )
        if not isinstance(self.metric, str) or self.metric not in METRICS:
            raise ValueError(
                f"sweep metric must be one of {', '.join(METRICS)}; got {self.metric!r}"
            )
        check_count("sweep samples", self.samples, maximum=MAX_TRIALS)
        for name in ("cpus_per_trial", "persistence", "train_episodes", "validation_episodes"):
            check_count(f"sweep {name}", getattr(self, name))
        if self.max_concurrent_trials is not None:
            check_count("sweep max_concurrent_trials", self.max_concurrent_trials)
        check_count("sweep seed", self.seed, minimum=0)
        rate = self.false_alarms_per_hour
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not rate > 0.0:
            raise ValueError(f"sweep false_alarms_per_hour must be a number > 0, got {rate!r}")
        if not self.drawn:
            raise ValueError(
                "sweep search must draw at least one field ({kind = [...]}); plain values "
                "belong in [fixed]"
            )
        overlap = sorted(set(self.space) & set(_flat(self.fixed)))
        if overlap:
            raise ValueError(f"sweep fields {overlap} are both in [search] and in [fixed]")
        for name, spec in self.space.items():
            for value in _spec_values(name, spec):
                self.trial_configs({name: value})  # every bound must make a valid config
        self.trial_configs({})

    @property
    def mode(self) -> str:
        """``max`` or ``min``: the metric's direction."""
        return METRICS[self.metric]

    @property
    def space(self) -> dict[str, Any]:
        """The search entries by flat name (``reward.NAME`` for reward weights)."""
        return _flat(self.search)

    @property
    def drawn(self) -> list[str]:
        """Names of the entries drawn per trial (the others are plain values)."""
        return [name for name, spec in self.space.items() if isinstance(spec, Mapping)]

    @property
    def n_trials(self) -> int:
        """Trials the sweep runs: ``samples`` per point of the grid entries."""
        return self.samples * math.prod(
            len(spec["grid"]) for spec in self.space.values() if "grid" in _as_table(spec)
        )

    def trial_configs(
        self, params: Mapping[str, Any]
    ) -> tuple[Any, DiagnoseReward | DeclareReward | None]:
        """The method's config and (RL) reward weights of one trial's drawn ``params``."""
        plain = {k: v for k, v in self.space.items() if not isinstance(v, Mapping)}
        values = {**_flat(self.fixed), **plain, **params}
        config_cls = METHODS[self.method]
        base = SupervisedConfig() if self.method == "supervised" else FINE_TUNING
        allowed = [f.name for f in dataclasses.fields(config_cls) if f.name not in NON_SWEEPABLE]
        task = values.get("task", base.task) if self.method == "rl" else None
        if task in REWARD_FIELDS:
            allowed += [REWARD_PREFIX + name for name in REWARD_FIELDS[task]]
        unknown = sorted(set(values) - set(allowed))
        if unknown:
            raise ValueError(
                f"sweep fields {unknown} are not {self.method} hyper-parameters; allowed: "
                f"{', '.join(allowed)}"
            )
        reward_values = {
            k.removeprefix(REWARD_PREFIX): v
            for k, v in values.items()
            if k.startswith(REWARD_PREFIX)
        }
        config_values = {k: v for k, v in values.items() if not k.startswith(REWARD_PREFIX)}
        config = replace_checked(base, {**config_values, "seed": self.seed}, "sweep")
        reward = None
        if self.method == "rl":
            reward = replace_checked(REWARDS[config.task](), reward_values, "sweep reward")
        return config, reward

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> SweepConfig:
        """A sweep from the TOML file's tables (module docstring), every key checked."""
        values = dict(_table("the sweep file", mapping))
        data = dict(_table("[data]", values.pop("data", {})))
        sampler = dict(_table("[data.sampler]", data.pop("sampler", {})))
        for name in ("search", "fixed"):
            _table(f"[{name}]", values.get(name, {}))
        allowed = {f.name for f in dataclasses.fields(cls)} - {
            "sampler",
            "train_episodes",
            "validation_episodes",
        }
        unknown = sorted(set(values) - allowed - {"data"})
        if unknown:
            raise ValueError(
                f"unknown sweep keys {unknown}; allowed: {', '.join(sorted(allowed | {'data'}))}"
            )
        unknown = sorted(set(data) - {"train_episodes", "validation_episodes"})
        if unknown:
            raise ValueError(
                f"unknown sweep [data] keys {unknown}; allowed: sampler, train_episodes, "
                "validation_episodes"
            )
        base = {f.name: getattr(TRAIN_SAMPLER, f.name) for f in dataclasses.fields(SamplerConfig)}
        return cls(**values, **data, sampler=SamplerConfig.from_mapping({**base, **sampler}))

    def to_mapping(self) -> dict[str, Any]:
        """The sweep file's form, JSON-ready (``from_mapping`` reads it back)."""
        values = json_ready(dataclasses.asdict(self))
        values["data"] = {
            "train_episodes": values.pop("train_episodes"),
            "validation_episodes": values.pop("validation_episodes"),
            "sampler": values.pop("sampler"),
        }
        return values


def read_sweep_file(path: str | os.PathLike[str]) -> SweepConfig:
    """Read and check a sweep file."""
    return SweepConfig.from_mapping(read_toml(path, "sweep file"))


def _table(name: str, value: Any) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"sweep {name} must be a table, got {value!r}")
    return value


def _flat(table: Mapping[str, Any]) -> dict[str, Any]:
    """``[search]`` with its ``[search.reward]`` subtable as ``reward.NAME`` keys."""
    flat = {k: v for k, v in table.items() if k != "reward"}
    reward = _table("reward (a table of the task's reward weights)", table.get("reward", {}))
    flat.update({REWARD_PREFIX + k: v for k, v in reward.items()})
    return flat


def _as_table(spec: Any) -> Mapping[str, Any]:
    return spec if isinstance(spec, Mapping) else {}


def _spec_values(name: str, spec: Any) -> list[Any]:
    """The values a search entry can take at its bounds (to check them), after checking its
    form."""
    if not isinstance(spec, Mapping):
        return [spec]
    if len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise ValueError(
            f"sweep search {name!r} must be one of {{{', '.join(DISTRIBUTIONS)} = [...]}} or a "
            f"plain value; got {dict(spec)!r}"
        )
    kind, values = next(iter(spec.items()))
    if not isinstance(values, list) or not values:
        raise ValueError(f"sweep search {name!r}: {kind} needs a non-empty list, got {values!r}")
    if kind in ("choice", "grid"):
        return values
    if len(values) != 2 or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in values
    ):
        raise ValueError(f"sweep search {name!r}: {kind} needs [low, high], got {values!r}")
    low, high = values
    if not low < high or (kind == "loguniform" and low <= 0):
        raise ValueError(
            f"sweep search {name!r}: {kind} needs low < high"
            + (" and low > 0" if kind == "loguniform" else "")
            + f", got {values!r}"
        )
    if kind == "randint":
        if not all(isinstance(v, int) and -(2**63) <= v < 2**63 for v in values):
            raise ValueError(
                f"sweep search {name!r}: randint needs integer bounds within 64 bits, "
                f"got {values!r}"
            )
        return [low, high - 1]
    return [float(low), float(high)]


# --- one trial --------------------------------------------------------------------------------


def run_trial(
    config: SweepConfig,
    params: Mapping[str, Any],
    train: EpisodeArrays,
    validation: EpisodeArrays,
    out: Path,
) -> dict[str, float]:
    """Train one method with the trial's ``params`` and score it on the validation episodes;
    returns every figure of ``REPORTED`` (NaN where undefined, e.g. no isolated fault)."""
    method_config, reward = config.trial_configs(params)
    if config.method == "supervised":
        isolator = SupervisedIsolator(method_config, out, progress=False)
    else:
        isolator = ReinforcementIsolator(
            config.sampler, method_config, reward, out, False, len(train.residuals)
        )
    isolator.fit(train, validation)
    output = isolator.output(validation)
    held = persistent(output.score, config.persistence)
    point = match_alarm_rate([held], [validation], config.false_alarms_per_hour)
    once = bool(getattr(isolator, "declares_once", False))
    decided = decisions(output, point.threshold, config.persistence, once)
    metrics = evaluate(episode_records(validation, decided))
    return {name: math.nan if metrics[name] is None else float(metrics[name]) for name in REPORTED}


RECORDS = "trials"


def record_trial(out: Path, trial: str, params: Mapping[str, Any], metrics: Mapping) -> None:
    """Keep a finished trial's parameters and scores (``trials/NAME.json``), so that a rerun of
    an interrupted sweep reports it without training it again."""
    write_json(
        out / RECORDS / f"{trial}.json", {"trial": trial, "params": params, "metrics": metrics}
    )


def finished_trials(out: Path) -> dict[str, dict[str, Any]]:
    """The trials an earlier run of the sweep in ``out`` finished, by name (JSON, no pickle)."""
    finished = {}
    for path in sorted((out / RECORDS).glob("trial-*.json")):
        try:
            record = json.loads(path.read_text())
            finished[record["trial"]] = {
                "params": record["params"],
                "metrics": {
                    k: math.nan if v is None else float(v) for k, v in record["metrics"].items()
                },
            }
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError):
            continue  # unreadable: the trial runs again
    return finished
