"""Hyper-parameter sweeps on Ray Tune (``rover-fdir sweep --config FILE``, the ``ray`` extra).

A sweep trains one method (the supervised classifier or the RL policy) once per trial, each
with hyper-parameters drawn from a search space, and scores every trial the way the benchmark
scores a method: its threshold is matched on the *validation* episodes to the target false-alarm
rate, then ``training.metrics.evaluate`` scores those episodes, and ``metric`` picks the best
trial.  The same episodes stop the supervised training early, so the best score is optimistic;
the benchmark's test conditions are never touched, so a sweep cannot tune on them.

The sweep file (TOML)::

    method = "supervised"            # or "rl"
    samples = 8                      # trials; with grid entries, trials per grid point
    metric = "isolation_accuracy"    # one of METRICS (each has its direction)
    seed = 0                         # draws of the search and the data
    cpus_per_trial = 1
    max_concurrent_trials = 2        # default: as many as the cluster's CPUs allow
    target_false_alarm_rate = 0.05
    persistence = 3

    [data]                           # episodes, generated once and shared by every trial
    train_episodes = 128
    validation_episodes = 64
    [data.sampler]                   # SamplerConfig overrides of the benchmark's TRAIN_SAMPLER
    duration = 20.0

    [fixed]                          # fields held fixed (SupervisedConfig or RLConfig)
    epochs = 10

    [search]                         # fields drawn per trial
    learning_rate = { loguniform = [1e-4, 1e-2] }
    model = { choice = ["cnn", "gru"] }
    batch_size = { grid = [8, 16] }
    [search.reward]                  # rl only: RewardConfig weights, fixed or drawn
    false_alarm_penalty = { uniform = [0.5, 2.0] }

A distribution is one of ``uniform``, ``loguniform``, ``randint`` (``[low, high)``) with two
bounds, or ``choice``, ``grid`` with a list; a plain value is held fixed.  Every field name and
bound is checked before Ray starts.  The RL method starts from the benchmark's ``FINE_TUNING``
config (cloned from the training episodes, then PPO with small steps).

Written into the output folder: ``sweep.json`` (the sweep, so a folder holds one), ``datasets/``
(resumable), ``trials/`` (one JSON record per finished trial), ``tune/`` (Ray Tune's experiment:
each trial's folder with its checkpoint and TensorBoard log), ``trials.json`` (every trial's
parameters and scores), ``best.json`` (the best trial's full config) and ``summary.png``.
Resuming: trials are drawn from a seeded generator, so a rerun draws the same ones; a trial
with a record of the same parameters reports it instead of training again.  (Ray Tune's own
``Tuner.restore`` would unpickle files from the folder, which rover-fdir never does.)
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

import numpy as np

from rover_fdir_env.checks import check_count, replace_checked
from rover_fdir_env.envs.episodes import REWARD_FIELDS, RewardConfig
from rover_fdir_env.errors import ClusterError, require_extra
from rover_fdir_env.plots import new_figure, save_figure
from rover_fdir_env.scenarios import SamplerConfig
from rover_fdir_env.storage import json_ready, read_json, read_toml, write_json
from training.benchmark import (
    FINE_TUNING,
    TRAIN_SAMPLER,
    ReinforcementMethod,
    SupervisedMethod,
    calibrated_metrics,
    dataset_split,
)
from training.datasets import EpisodeArrays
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
    target_false_alarm_rate: float = 0.05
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
        rate = self.target_false_alarm_rate
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0.0 <= rate <= 1.0:
            raise ValueError(
                f"sweep target_false_alarm_rate must be in [0, 1], "
                f"got {self.target_false_alarm_rate!r}"
            )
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

    def trial_configs(self, params: Mapping[str, Any]) -> tuple[Any, RewardConfig | None]:
        """The method's config and (RL) reward weights of one trial's drawn ``params``."""
        plain = {k: v for k, v in self.space.items() if not isinstance(v, Mapping)}
        values = {**_flat(self.fixed), **plain, **params}
        config_cls = METHODS[self.method]
        base = SupervisedConfig() if self.method == "supervised" else FINE_TUNING
        allowed = [f.name for f in dataclasses.fields(config_cls) if f.name not in NON_SWEEPABLE]
        if self.method == "rl":
            allowed += [REWARD_PREFIX + name for name in REWARD_FIELDS]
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
            reward = replace_checked(RewardConfig(), reward_values, "sweep reward")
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
    return SweepConfig.from_mapping(read_toml(path))


def _table(name: str, value: Any) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"sweep {name} must be a table, got {value!r}")
    return value


def _flat(table: Mapping[str, Any]) -> dict[str, Any]:
    """``[search]`` with its ``[search.reward]`` subtable as ``reward.NAME`` keys."""
    flat = {k: v for k, v in table.items() if k != "reward"}
    reward = _table("reward (a table of RewardConfig weights)", table.get("reward", {}))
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
        method = SupervisedMethod(
            train, validation, method_config, out, config.persistence, progress=False
        )
    else:
        method = ReinforcementMethod(
            config.sampler,
            method_config,
            out,
            config.persistence,
            progress=False,
            demonstrations=train,
            reward=reward,
        )
    metrics = calibrated_metrics(method, validation, config.target_false_alarm_rate)
    return {name: math.nan if metrics[name] is None else float(metrics[name]) for name in REPORTED}


# --- the sweep --------------------------------------------------------------------------------


def run_sweep(
    out_dir: str | os.PathLike[str],
    config: SweepConfig,
    address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or finish) a sweep into ``out_dir`` on the Ray cluster at ``address`` (default: the
    session open in this process, ``RAY_ADDRESS``, or a new local instance); returns
    ``best.json``'s content."""
    require_extra("ray.tune", "ray", "rover-fdir sweep")
    from training import tuning
    from training.distributed import RayBackend, ray_session

    if (address or os.environ.get("RAY_ADDRESS", "")).startswith("ray://"):
        # Through Ray Client, Tune's driver runs on the head node and would keep the trial
        # records there, out of reach of the rerun that resumes from them.
        raise ValueError(
            "rover-fdir sweep does not run through Ray Client (ray://); run it on a node of "
            "the cluster with --address auto"
        )
    out = Path(out_dir).resolve()
    with ray_session(address):  # connect before writing anything
        _claim(out, config)
        # Sweep data: seeds apart from the benchmark's splits (seed, seed + 1, ...), so a sweep
        # on the benchmark's training sampler never draws its test episodes.
        backend = RayBackend(address=address)
        data = out / "datasets"
        train = dataset_split(
            data / "train",
            config.sampler,
            config.train_episodes,
            1000 + config.seed,
            backend,
            progress,
        )
        validation = dataset_split(
            data / "validation",
            config.sampler,
            config.validation_episodes,
            2000 + config.seed,
            backend,
            progress,
        )
        trials = tuning.fit(config, out, train, validation, progress)
    write_json(out / "trials.json", trials)
    unfinished = [t["trial"] for t in trials if t["error"] is None and not t["metrics"]]
    if unfinished:
        raise ClusterError(
            f"{len(unfinished)} of {len(trials)} trials did not finish ({', '.join(unfinished)}); "
            "run the sweep again to finish them"
        )
    scored = [t for t in trials if t["error"] is None and _finite(t["metrics"].get(config.metric))]
    if not scored:
        errors = [t["error"] for t in trials if t["error"]]
        raise ClusterError(
            f"no trial produced a finite {config.metric}"
            + (f" (first error: {errors[0]})" if errors else "")
            + f"; Ray Tune's logs are in {out / 'tune'}"
        )
    sign = 1.0 if config.mode == "max" else -1.0
    best = max(scored, key=lambda t: sign * t["metrics"][config.metric])
    method_config, reward = config.trial_configs(best["params"])
    summary = {
        "method": config.method,
        "metric": config.metric,
        "mode": config.mode,
        "value": best["metrics"][config.metric],
        "trial": best["trial"],
        "params": best["params"],
        "config": dataclasses.asdict(method_config),
        "reward": None if reward is None else dataclasses.asdict(reward),
        "metrics": best["metrics"],
        "n_trials": len(trials),
        "n_failed": sum(t["error"] is not None for t in trials),
        "sweep": config.to_mapping(),
    }
    write_json(out / "best.json", summary)
    summary_plot(trials, config, best, out / "summary.png")
    return summary


@dataclass(frozen=True)
class BestConfig:
    """What a sweep's ``best.json`` gives a training command: the winner's config, its reward
    weights (RL), the sampler its episodes came from, and the sweep's training episodes."""

    config: Any
    reward: RewardConfig | None
    sampler: SamplerConfig | None
    train_dataset: Path | None


def read_best(path: str | os.PathLike[str], method: str) -> BestConfig:
    """The ``method``'s winner in a sweep's ``best.json``, to train with it
    (``rover-fdir train-supervised --config best.json``)."""
    path = Path(path)
    best = read_json(path, "a sweep's best.json")
    name = best.get("method") if isinstance(best, dict) else None
    if not isinstance(name, str) or name not in METHODS or not isinstance(best.get("config"), dict):
        raise ValueError(f"{path} is not a sweep's best.json (it names no method and config)")
    if name != method:
        raise ValueError(f"{path} holds the best {name} config; this command trains {method}")
    config = replace_checked(METHODS[method](), best["config"], f"{path} config")
    reward = best.get("reward")
    if reward is not None and not isinstance(reward, dict):
        raise ValueError(f"{path} reward must be a table of RewardConfig weights")
    sweep = best.get("sweep")
    data = sweep.get("data") if isinstance(sweep, dict) else None
    sampler = data.get("sampler") if isinstance(data, dict) else None
    if sampler is not None and not isinstance(sampler, dict):
        raise ValueError(f"{path} sweep.data.sampler must be a table of SamplerConfig fields")
    train = path.parent / "datasets" / "train"
    return BestConfig(
        config,
        None if reward is None else replace_checked(RewardConfig(), reward, f"{path} reward"),
        None if sampler is None else SamplerConfig.from_mapping(sampler),
        train if (train / "manifest.json").exists() else None,
    )


SWEEP_FILE = "sweep.json"
RECORDS = "trials"


def _claim(out: Path, config: SweepConfig) -> None:
    """Mark ``out`` as this sweep's folder, or refuse one that holds another sweep."""
    path = out / SWEEP_FILE
    if path.exists():
        try:
            existing = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise ValueError(f"{path} is corrupted; choose an empty folder") from None
        if existing != config.to_mapping():
            raise ValueError(
                f"{out} holds another sweep (its {SWEEP_FILE} differs); choose an empty folder"
            )
    elif out.is_dir() and any(out.iterdir()):
        raise ValueError(f"{out} is not empty and holds no sweep; choose an empty folder")
    else:
        write_json(path, config.to_mapping())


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


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def summary_plot(trials: list[dict], config: SweepConfig, best: dict, path: Path) -> Path:
    """The metric of every trial with the best so far, then the metric against each drawn
    parameter (best trial in red, failed or undefined trials left out)."""
    from matplotlib.ticker import MaxNLocator, NullFormatter

    drawn = config.drawn
    figure = new_figure(4.2 * (1 + len(drawn)), 3.8)
    axes = figure.subplots(1, 1 + len(drawn), squeeze=False)
    values = np.array(
        [
            t["metrics"][config.metric] if _finite(t["metrics"].get(config.metric)) else np.nan
            for t in trials
        ]
    )
    colours = ["tab:red" if t is best else "tab:blue" for t in trials]
    order = axes[0, 0]
    running = np.fmax.accumulate(values) if config.mode == "max" else np.fmin.accumulate(values)
    order.step(range(len(trials)), running, where="post", color="grey", label="best so far")
    order.scatter(range(len(trials)), values, c=colours, zorder=3)
    order.xaxis.set_major_locator(MaxNLocator(integer=True))
    order.set_xlabel("trial")
    order.set_ylabel(config.metric)
    order.legend(fontsize=8)
    order.set_title(f"{config.method}: {config.metric} ({config.mode}) on validation", fontsize=9)
    for axis, name in zip(axes[0, 1:], drawn, strict=True):
        x = [t["params"][name] for t in trials]
        ((kind, choices),) = config.space[name].items()
        if kind in ("choice", "grid"):  # categories, in the file's order
            labels = [str(v) for v in choices]
            positions = np.array([labels.index(str(v)) for v in x], dtype=float)
            axis.set_xticks(range(len(labels)), labels)
            axis.set_xlim(-0.5, len(labels) - 0.5)
        else:
            positions = np.asarray(x, dtype=float)
            if kind == "loguniform":
                axis.set_xscale("log")
                axis.xaxis.set_minor_formatter(NullFormatter())
        axis.scatter(positions, values, c=colours)
        axis.set_xlabel(name)
        axis.set_ylabel(config.metric)
    figure.suptitle(
        f"{len(trials)} trials; best {best['trial']}: {config.metric} "
        f"{best['metrics'][config.metric]:.3f}",
        fontsize=10,
    )
    return save_figure(figure, path)
