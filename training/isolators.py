"""The built-in isolators the benchmark scores, each behind ``classifiers.protocol.Isolator``.

* ``analytic``: the structured-residual baseline (``classifiers.analytic.AnalyticBaseline``).
* ``features``: gradient boosting on causal window features (``classifiers.features``).
* ``supervised``: a torch classifier trained here (:class:`SupervisedIsolator`).
* ``rl``: an SB3 policy on the residuals' window features, cloned from the training episodes,
  then fine-tuned by PPO on ``RoverFDIR-v0`` (:class:`ReinforcementIsolator`,
  ``training.presets.FINE_TUNING``).
* ``rl_from_reward``: an SB3 policy that learns from the env's reward alone, no cloning.
* ``ensemble``: the mean of the ``features`` and ``supervised`` probabilities
  (``classifiers.ensemble.EnsembleIsolator``); in a run that scores those two as well, it
  reuses their fitted models.

Both RL methods solve the env's default task, ``diagnose``: their per-step diagnosis is scored
like a classifier's (``1 - P(no fault)`` and the most probable class).  Every method gives the
magnitude of an input or process class it names from that class's InvSim residuals
(``classifiers.magnitude``).

:func:`build_isolator` makes one by name from the settings of each method
(:class:`MethodSettings`, which ``training.benchmark.BenchmarkConfig`` satisfies); anything
else ``benchmark --method`` names is loaded as ``module:Class``
(:func:`classifiers.protocol.load_isolator`).
"""

from __future__ import annotations

from collections.abc import MutableMapping
from pathlib import Path
from typing import Protocol

import numpy as np

from classifiers.analytic import AnalyticBaseline, AnalyticConfig
from classifiers.ensemble import EnsembleIsolator
from classifiers.features import FeatureConfig, FeatureIsolator
from classifiers.magnitude import MagnitudeEstimator, probability_output
from classifiers.protocol import (
    Episodes,
    Isolator,
    IsolatorOutput,
    load_isolator,
    remembered,
)
from rover_fdir_env.envs.tasks import DeclareReward, DiagnoseReward
from rover_fdir_env.noise_adaptation import REFERENCE_S, NominalNoise, reference_window
from rover_fdir_env.scenarios import SamplerConfig
from training.reinforcement import RLConfig, TrainedPolicy, train_policy
from training.supervised import SupervisedConfig, TrainedClassifier, train_classifier

BUILT_IN = ("analytic", "features", "supervised", "rl", "rl_from_reward", "ensemble")
"""The methods ``rover-fdir benchmark`` runs unless told otherwise."""
ENSEMBLE_MEMBERS = ("features", "supervised")
"""The built-in methods whose probabilities ``ensemble`` averages."""
OUTPUT_BATCH = 256
"""Episodes per forward pass when a torch model reads a test set (bounds memory)."""


class SupervisedIsolator:
    """A torch classifier (``training.supervised``): score ``1 - p(no_fault)``, class the most
    probable fault at each sample; the checkpoint is written to ``out``."""

    name = "supervised"

    def __init__(self, config: SupervisedConfig, out: Path | None, progress: bool) -> None:
        self.config, self.out, self.progress = config, out, progress
        self.classifier: TrainedClassifier | None = None
        self.magnitudes = MagnitudeEstimator()

    def fit(self, train: Episodes, validation: Episodes) -> None:
        self.magnitudes.fit(train)  # first: it can refuse the set, before the costly part
        log_dir = None if self.out is None else self.out / "tensorboard"
        state = None if self.out is None else self.out / "training-state.pt"
        self.classifier = train_classifier(
            train,
            validation,
            self.config,
            log_dir=log_dir,
            progress=self.progress,
            state_path=state,  # an interrupted benchmark resumes its training
        )
        if self.out is not None:
            self.classifier.save(self.out / f"classifier-{self.config.model}.pt")

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` has run."""
        return self.classifier is not None

    @remembered
    def class_probabilities(self, arrays: Episodes) -> tuple[np.ndarray, np.ndarray]:
        """Per sample, ``1 - p(no_fault)`` and ``p(class | fault)``: the fault classes'
        probabilities over their sum."""
        if self.classifier is None:
            raise RuntimeError("SupervisedIsolator.output before fit")
        probabilities = np.concatenate(
            [
                self.classifier.probabilities(arrays.residuals[start : start + OUTPUT_BATCH])
                for start in range(0, len(arrays.residuals), OUTPUT_BATCH)
            ]
        )
        faults = probabilities[..., 1:]
        total = faults.sum(-1, keepdims=True)
        return 1.0 - probabilities[..., 0], faults / np.maximum(total, np.finfo(total.dtype).tiny)

    def output(self, arrays: Episodes) -> IsolatorOutput:
        """Per sample, ``1 - p(no_fault)``, the most probable fault class and its size."""
        return probability_output(self, arrays)


class ReinforcementIsolator:
    """An SB3 policy replayed offline: score ``1 - P(action 0)``, class its most probable other
    action.

    ``fit`` clones the policy from (at most ``demonstrations``) training episodes, then PPO
    trains it on the env with ``sampler`` and ``reward``; with ``demonstrations = 0`` it learns
    from the reward alone.  A ``declare`` policy declares once (its first declaration stands).
    Like the other built-in methods it adapts to each run's sensor noise: the env observes every
    run scaled by its noise ratio against the training episodes' fault-free runs
    (:class:`~rover_fdir_env.noise_adaptation.NominalNoise`).
    """

    def __init__(
        self,
        sampler: SamplerConfig,
        config: RLConfig,
        reward: DiagnoseReward | DeclareReward,
        out: Path | None,
        progress: bool,
        demonstrations: int,
        name: str = "rl",
    ) -> None:
        self.name, self.declares_once = name, config.task == "declare"
        self.sampler, self.config, self.reward = sampler, config, reward
        self.out, self.progress, self.demonstrations = out, progress, demonstrations
        self.policy: TrainedPolicy | None = None
        self.magnitudes = MagnitudeEstimator()

    def fit(self, train: Episodes, validation: Episodes) -> None:
        self.magnitudes.fit(train)  # first: it can refuse the set, before the costly part
        shown = None
        if 0 < self.demonstrations < len(train.residuals):
            shown = train.subset(np.arange(self.demonstrations))
        elif self.demonstrations > 0:
            shown = train  # all of them: no copy (1.9 GB on the default run)
        self.policy = train_policy(
            self.sampler,
            self.config,
            self.out,
            progress=self.progress,
            demonstrations=shown,
            reward=self.reward,
            nominal_noise=nominal_noise(train),
        )

    def output(self, arrays: Episodes) -> IsolatorOutput:
        if self.policy is None:
            raise RuntimeError("ReinforcementIsolator.output before fit")
        score, classes = self.policy.isolator.scores(arrays.residuals)
        return IsolatorOutput(score, classes, self.magnitudes.estimate(arrays, classes))


def nominal_noise(train: Episodes) -> NominalNoise:
    """The noise reference of the training episodes fault-free through the reference window
    (a fault acting there would count as noise)."""
    period_s = float(train.time[1] - train.time[0])
    stop = reference_window(REFERENCE_S, period_s)[1]
    clean = ~(train.labels[:, :stop] != 0).any(axis=1)
    return NominalNoise.from_runs(train.residuals[clean], train.residual_names, period_s)


class MethodSettings(Protocol):
    """What :func:`build_isolator` reads: each built-in method's config (a structural type, so
    this module need not import the benchmark that uses it)."""

    analytic: AnalyticConfig
    features: FeatureConfig
    supervised: SupervisedConfig
    train_sampler: SamplerConfig
    rl: RLConfig
    rl_reward: DiagnoseReward | DeclareReward
    rl_demonstrations: int
    rl_from_reward: RLConfig


def build_isolator(
    method: str,
    config: MethodSettings,
    out: Path | None,
    progress: bool,
    built: MutableMapping[str, Isolator] | None = None,
) -> Isolator:
    """A built-in isolator by name, or a user's ``module:Class``.  ``built``: isolators this
    run has made already, by method name; ``ensemble`` takes its members from there and puts
    there those it makes (in ``out``'s parent, as the benchmark places each method)."""
    if method == "ensemble":
        built = {} if built is None else built
        for name in ENSEMBLE_MEMBERS:
            if name not in built:
                folder = None if out is None else out.parent / name
                built[name] = build_isolator(name, config, folder, progress)
        return EnsembleIsolator([built[name] for name in ENSEMBLE_MEMBERS])
    if method == "analytic":
        return AnalyticBaseline(config.analytic)
    if method == "features":
        return FeatureIsolator(config.features)
    if method == "supervised":
        return SupervisedIsolator(config.supervised, out, progress)
    if method == "rl":
        return ReinforcementIsolator(
            config.train_sampler,
            config.rl,
            config.rl_reward,
            out,
            progress,
            config.rl_demonstrations,
        )
    if method == "rl_from_reward":
        return ReinforcementIsolator(
            config.train_sampler,
            config.rl_from_reward,
            config.rl_reward,
            out,
            progress,
            demonstrations=0,
            name=method,
        )
    if ":" in method:
        return load_isolator(method)
    raise ValueError(
        f"unknown method {method!r}; allowed: {', '.join(BUILT_IN)}, or module:Class for your own"
    )
