"""The Ray Tune side of a sweep (``training.sweep``): search space, trainable, progress, fit.

Imported only once Ray is known to be installed (``training.sweep.run_sweep`` checks first).
Trials draw their hyper-parameters from Tune's ``BasicVariantGenerator`` seeded by the sweep's
seed, so the same sweep file draws the same trials; each trial is named by its index
(``trial-00003``), not by a time stamp, so ``trials.json`` repeats run to run.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Any

import torch
from ray import tune
from tqdm import tqdm

from rover_fdir_env import set_num_threads
from rover_fdir_env.plumbing import ProgressLines
from training.datasets import EpisodeArrays
from training.distributed import environment
from training.trials import REPORTED, SweepConfig, finished_trials, record_trial, run_trial

log = logging.getLogger(__name__)


def param_space(config: SweepConfig) -> dict[str, Any]:
    """The search space in Tune's terms: flat names, plain values passed through."""
    space: dict[str, Any] = {}
    for name, spec in config.space.items():
        if name not in config.drawn:
            space[name] = spec
            continue
        ((kind, values),) = spec.items()
        if kind == "uniform":
            space[name] = tune.uniform(float(values[0]), float(values[1]))
        elif kind == "loguniform":
            space[name] = tune.loguniform(float(values[0]), float(values[1]))
        elif kind == "randint":
            space[name] = tune.randint(values[0], values[1])
        elif kind == "choice":
            space[name] = tune.choice(values)
        else:  # "grid", the last of training.trials.DISTRIBUTIONS
            space[name] = tune.grid_search(values)
    return space


def sweep_trial(
    params: dict,
    sweep: dict,
    train: EpisodeArrays,
    validation: EpisodeArrays,
    finished: dict[str, dict[str, Any]],
) -> None:
    """The function trainable: one trial on its share of CPUs, one report of every metric (an
    earlier run's, where it ``finished`` this very trial)."""
    earlier = finished.get(trial_name(tune.get_context()))
    if earlier is not None and earlier["params"] == params:
        tune.report(earlier["metrics"])
        return
    config = SweepConfig.from_mapping(sweep)
    torch.set_num_threads(config.cpus_per_trial)
    set_num_threads(config.cpus_per_trial)
    # Arrays from Ray's object store are read-only views; the trial gets its own copies.
    train, validation = (
        dataclasses.replace(a, residuals=a.residuals.copy(), labels=a.labels.copy())
        for a in (train, validation)
    )
    out = Path(tune.get_context().get_trial_dir())
    tune.report(run_trial(config, params, train, validation, out))


def trial_name(trial: Any) -> str:
    """``trial-00003``: the index of a trial (or of a trial's ``TuneContext``)."""
    trial_id = trial.trial_id if hasattr(trial, "trial_id") else trial.get_trial_id()
    return f"trial-{trial_id.rsplit('_', 1)[-1]}"


class TrialProgress(tune.Callback):
    """A tqdm bar over finished trials with the best score so far (Tune's tables are off), or
    log lines where no bar shows."""

    def __init__(self, config: SweepConfig, out: Path, show: bool) -> None:
        self.out, self.total, self.show = out, config.n_trials, show
        self.metric, self.sign = config.metric, 1.0 if config.mode == "max" else -1.0
        self.best = -math.inf
        self.bar: tqdm | None = None
        self.finished = 0
        self.lines = ProgressLines(log, enabled=not show)

    def setup(self, **info: Any) -> None:
        # Made here, not in __init__: Tune pickles its callbacks, and a bar holds the terminal.
        self.bar = tqdm(total=self.total, unit="trial", desc="sweep", disable=not self.show)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "bar": None}

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        metrics = {name: trial.last_result.get(name, math.nan) for name in REPORTED}
        record_trial(self.out, trial_name(trial), trial.config, metrics)
        value = metrics[self.metric]
        if math.isfinite(value) and self.sign * value > self.best:
            self.best = self.sign * value
        if math.isfinite(self.best):
            self.bar.set_postfix({f"best {self.metric}": f"{self.sign * self.best:.3f}"})
        self._finished()

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._finished()

    def _finished(self) -> None:
        self.bar.update()
        self.finished += 1
        best = f"{self.sign * self.best:.3f}" if math.isfinite(self.best) else "none yet"
        self.lines.line(
            "sweep: %d of %d trials, best %s %s", self.finished, self.total, self.metric, best
        )

    def on_experiment_end(self, trials: list, **info: Any) -> None:
        self.bar.close()


def fit(
    config: SweepConfig,
    out: Path,
    train: EpisodeArrays,
    validation: EpisodeArrays,
    progress: bool,
) -> list[dict[str, Any]]:
    """Run every trial on the open Ray session (those finished by an earlier run in ``out``
    report their record); returns each trial's name, parameters, metrics and error (None if it
    ran)."""
    trainable = tune.with_resources(
        tune.with_parameters(
            sweep_trial,
            sweep=config.to_mapping(),
            train=train,
            validation=validation,
            finished=finished_trials(out),
        ),
        {"cpu": config.cpus_per_trial},
    )
    tuner = tune.Tuner(
        trainable,
        param_space=param_space(config),
        tune_config=tune.TuneConfig(
            metric=config.metric,
            mode=config.mode,
            num_samples=config.samples,
            search_alg=tune.search.BasicVariantGenerator(
                random_state=config.seed, max_concurrent=config.max_concurrent_trials or 0
            ),
            trial_name_creator=trial_name,
            trial_dirname_creator=trial_name,
        ),
        run_config=tune.RunConfig(
            name="sweep",
            storage_path=str(out / "tune"),
            verbose=0,
            callbacks=[TrialProgress(config, out, progress)],
            failure_config=tune.FailureConfig(max_failures=2),  # a lost trial worker
        ),
    )
    with environment(
        # Ctrl-C raises KeyboardInterrupt (as everywhere in rover-fdir) instead of going to
        # Tune's handler, which stops the trials and returns as if the sweep had finished.
        TUNE_DISABLE_SIGINT_HANDLER="1",
        # Tune's newer console output prints its configuration table even at verbose=0.
        RAY_AIR_NEW_OUTPUT="0",
    ):
        results = tuner.fit()
    trials = []
    for result in results:
        metrics = result.metrics or {}
        trials.append(
            {
                "trial": Path(result.path).name,
                "params": result.config,
                # empty when the trial never reported (it did not finish)
                "metrics": {name: metrics[name] for name in REPORTED if name in metrics},
                # the last line of a trial's traceback is its exception and message
                "error": None
                if result.error is None
                else str(result.error).strip().splitlines()[-1],
            }
        )
    return sorted(trials, key=lambda t: t["trial"])
