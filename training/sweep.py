"""Hyper-parameter sweeps on Ray Tune (``rover-fdir sweep --config FILE``, the ``ray`` extra).

A sweep trains one method (the supervised classifier or the RL policy) once per trial, each
with hyper-parameters drawn from a search space, and scores every trial the way the benchmark
scores a method: its threshold is matched on the *validation* episodes to the target alarms per
hour, then ``training.metrics.evaluate`` scores those episodes, and ``metric`` picks the best
trial.  The same episodes stop the supervised training early, so the best score is optimistic;
the benchmark's test conditions are never touched, so a sweep cannot tune on them.

The sweep file (TOML)::

    method = "supervised"            # or "rl"
    samples = 8                      # trials; with grid entries, trials per grid point
    metric = "isolation_accuracy"    # one of METRICS (each has its direction)
    seed = 0                         # draws of the search and the data
    cpus_per_trial = 1
    max_concurrent_trials = 2        # default: as many as the cluster's CPUs allow
    false_alarms_per_hour = 1.0      # alarm onsets per hour of fault-free validation driving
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
    [search.reward]                  # rl only: the task's reward weights, fixed or drawn
    false_alarm_cost = { uniform = [0.1, 0.6] }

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rover_fdir_env.envs.tasks import REWARDS, DeclareReward, DiagnoseReward
from rover_fdir_env.plots import new_figure, save_figure
from rover_fdir_env.plumbing import (
    ClusterError,
    read_json,
    replace_checked,
    require_extra,
    write_json,
)
from rover_fdir_env.scenarios import SamplerConfig
from training.benchmark import (
    dataset_split,
)
from training.trials import METHODS, SweepConfig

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
    reward: DiagnoseReward | DeclareReward | None
    sampler: SamplerConfig | None
    train_dataset: Path | None


def read_best(path: str | os.PathLike[str], method: str) -> BestConfig:
    """The ``method``'s winner in a sweep's ``best.json``, to train with it
    (``rover-fdir train-supervised --config best.json``)."""
    path = Path(path)
    try:
        best = read_json(path, "a sweep's best.json")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (a sweep's best.json)") from None
    except OSError as error:  # a folder, unreadable
        raise ValueError(f"{path}: {error.strerror or error} (a sweep's best.json)") from None
    name = best.get("method") if isinstance(best, dict) else None
    if not isinstance(name, str) or name not in METHODS or not isinstance(best.get("config"), dict):
        raise ValueError(f"{path} is not a sweep's best.json (it names no method and config)")
    if name != method:
        raise ValueError(f"{path} holds the best {name} config; this command trains {method}")
    config = replace_checked(METHODS[method](), best["config"], f"{path} config")
    reward = best.get("reward")
    if reward is not None and not isinstance(reward, dict):
        raise ValueError(f"{path} reward must be a table of reward weights")
    sweep = best.get("sweep")
    data = sweep.get("data") if isinstance(sweep, dict) else None
    sampler = data.get("sampler") if isinstance(data, dict) else None
    if sampler is not None and not isinstance(sampler, dict):
        raise ValueError(f"{path} sweep.data.sampler must be a table of SamplerConfig fields")
    train = path.parent / "datasets" / "train"
    return BestConfig(
        config,
        None
        if reward is None
        else replace_checked(REWARDS[config.task](), reward, f"{path} reward"),
        None if sampler is None else SamplerConfig.from_mapping(sampler),
        train if (train / "manifest.json").exists() else None,
    )


SWEEP_FILE = "sweep.json"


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
