"""The benchmark's presets: the training distribution, the frozen test split, the default sizes.

The **test split** is frozen and versioned: a named set of held-out conditions (overrides of the
training sampler), each sized to hold at least ``faulty_per_condition`` faulty episodes from a
fixed seed that no training setting moves.  Its fingerprint (name, version, every condition's
sampler, seed and size) goes into ``metrics.json``, so two runs with one fingerprint scored the
very same episodes.  Episode ``k`` of a condition is a function of the split seed and ``k``
alone, so the quick split (100 faulty per condition) is a prefix of the default one (350).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from rover_fdir_env.scenarios import SamplerConfig
from training.datasets import DatasetConfig, episode_scenario
from training.reinforcement import RLConfig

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
    total_timesteps=100_000,
    num_envs=32,
    learning_rate=3e-5,
    clip_range=0.1,
    ent_coef=0.0,
    observation="features",
    demonstration_stride=4,
)
"""PPO after cloning the training episodes: small steps (``training.reinforcement``).

The policy observes the residuals' causal window features, as ``FROM_REWARD``'s DQN does: an MLP
has no memory, and cloned on one step's residuals it was held by what it saw.  The clone learns
every fourth decision step (0.4 s apart), of every training episode the benchmark has: steps
0.1 s apart say nearly the same, and more episodes is what pays.  Measured on the benchmark
(version 0.2.0, 2026-12-25, isolation accuracy of 2,800 faulty episodes): the default run 0.722
on one step's residuals, 0.766 on the features from 4,096 demonstrations, 0.807 [0.792, 0.821]
from 8,192, and **0.844 [0.830, 0.857]** from all 16,384 at stride 4 (the visible faults 0.784,
0.833, 0.878, 0.913; in distribution 0.751, 0.811, 0.860, 0.886).  On the quick run (4,096
training episodes) 0.590, 0.666 from 1,024 demonstrations, 0.719 from 2,048, and from all 4,096
at stride 1, 2, 4 and 8: 0.748, 0.753, 0.774, 0.766, so a stride costs nothing measurable where
it divides the features' memory and the clone's time (the RL training 985 s at stride 1, 480 s
at 2 and 165-168 s at 4 and 8, 2 cores shared with other work).  The default run's RL training
takes 358 s (369-388 s from 8,192 demonstrations at stride 1), the clone's features 3.2 GB
(6.4 GB before; ``training.reinforcement.CLONE_CHUNK``).  Tried and not better: a 256x256 net
cloned for 20 epochs (quick, 1,024 demonstrations: 0.643 against 0.650 for the clone alone,
before any PPO step)."""

FROM_REWARD = RLConfig(
    algorithm="dqn",
    total_timesteps=2_000_000,
    num_envs=256,
    batch_size=256,
    learning_rate=1e-3,
    buffer_size=500_000,
    gradient_steps=4,
    exploration_fraction=0.2,
    exploration_final_eps=0.05,
    observation="features",
)
"""RL from the env's reward alone on the ``diagnose`` task (gamma 0, the task's): DQN on the
residuals' causal window features.  With gamma 0 the task is a contextual bandit and DQN
regresses each action's expected reward from a replay of past steps, every action tried with
probability at least epsilon / 21; an on-policy learner (PPO) sees a class's reward only while
its own policy still names that class.  On one step's residuals that held PPO at 0.45-0.60
where DQN learnt; on the features both learn (``FROM_REWARD_PPO``), DQN faster.

The policy is an MLP, with no memory of its own, so it observes ``observation="features"``
(:mod:`rover_fdir_env.residual_features`: each residual's level, 3-s mean, shift from the run's
start level, recent and episode-long extremes of its 1-s change, 1-s spread).  On the training
sampler (noise, mismatch, loads; ``benchmarks/rl_training.py --sampler training``, greedy, 367
faulty held-out episodes) it reaches 0.687 [0.637, 0.732] after 500k steps, 0.790 after 1M and
0.823 [0.781, 0.859] after 2M (on an earlier residual suite, before its nominal fit), and in the
default benchmark on the current suite, at 1 false alarm per hour, 0.689 [0.638, 0.735] in
distribution (0.75x the features isolator's 0.917) and 0.635 overall (0.757 and 0.678 before).
Observing one step's residuals the same DQN reached 0.640, 0.703 and 0.692 (0.666 in the
benchmark), about what a classifier trained by labels on that single observation reaches (0.76
from 2,048 episodes, against 0.87 on the features): a memoryless policy was held there by what
it saw, not by the reward.  A 256x256 net on the residuals learnt no better (0.63 after 500k),
nor a window of 5 decision steps (0.64 after 1M).  On the easy sampler: 0.924 [0.892, 0.947]
after 120k steps and 1.000 [0.990, 1.000] after 250k (observing the residuals: 0.733 after 120k,
0.888 after 500k, 1.000 after 2M).  The env's share of the training time, features included,
was 19-22 % there.

Tried and not better, on the quick benchmark's datasets (``--method rl_from_reward``, 500k steps,
800 faulty test episodes; these settings give 0.615 [0.58, 0.65], version 0.2.0, 2026-12-25):
a uniformly random behaviour policy (``exploration_final_eps=1``: the env's states do not depend
on the actions, so exploring costs nothing but the greedy action's share of the replay) 0.438;
``exploration_final_eps=0.01`` 0.584; four times the replay ratio (``gradient_steps=16``)
0.591; ``learning_rate`` 3e-4 0.548 and 3e-3 0.158 (diverged: 0.79 of the faults missed).  More
steps paid up to a point: 0.673 after 1M and 0.638 after 2M on the same quick datasets (the env
draws new episodes, so this is no shortage of data; another training seed moves DQN by about
+-0.03), and 0.683 after 2M on the default benchmark."""

FROM_REWARD_PPO = RLConfig(
    total_timesteps=1_000_000,
    num_envs=256,
    n_steps=16,
    batch_size=1024,
    n_epochs=10,
    learning_rate=1e-3,
    observation="features",
)
"""PPO from the reward alone (``benchmarks/rl_training.py --algorithm ppo``).  Observing the
residuals' causal window features, on the easy sampler (greedy, 367 faulty held-out episodes):
0.659 after 120k steps, 0.850 [0.810, 0.883] after 250k, 0.861 after 500k and 0.886 [0.849,
0.914] after 1M, with no false alarm and the env at 16-20 % of the training time.  It stops
there: carried on to 2M at the same constant learning rate, the greedy policy named a fault at
every fault-free step of the 512 test episodes (isolation accuracy 0.918, but false alarms in
all of them); a decaying learning rate is the next thing to try.

Observing one step's residuals instead, every setting tried plateaued at 0.45-0.60 from about
250k steps on: SB3's 4 epochs at 3e-4 gave 0.48 after 2M steps, 10 epochs at 1e-3 (these)
0.54-0.57, a 256x256 net with no entropy bonus 0.60 at 1.6x the time; bigger rollouts (64
steps, batches of 4096) 0.44, an entropy bonus of 0.05 (clip 0.3) 0.47 after 1M; an
``undetected_cost`` of 0.15 (saying "no fault" after the onset costs more than a wrong class)
0.47 after 500k with an entropy bonus of 0.01, 0.46 with 0.03; ReLU in place of SB3's Tanh 0.35
after 250k; no advantage normalisation 0.45 after 250k; clip 0.5 with 20 epochs 0.35 after
250k, with false alarms in 0.67 of the episodes.  Why the features help PPO far more than DQN
(which learnt from the residuals too, ``FROM_REWARD``) is not established; a guess: an onset
held for the rest of the episode (the extremes of the 1-s change) makes each class's steps look
alike, so the few steps where the policy names a class generalise to the others."""


def rl_preset(algorithm: str, task: str, cloned: bool) -> RLConfig:
    """The settings that learn for a set-up, as the benchmark trains it: ``FINE_TUNING`` for a
    PPO policy cloned from demonstrations, ``FROM_REWARD`` (DQN) or ``FROM_REWARD_PPO`` for a
    diagnosis from the reward alone; SB3's defaults (``RLConfig``) for the rest (the ``declare``
    task, the recurrent policy), with ``algorithm`` and ``task`` set."""
    if task == "diagnose" and cloned and algorithm == "ppo":
        return FINE_TUNING
    if task == "diagnose" and not cloned and algorithm in ("dqn", "ppo"):
        return FROM_REWARD if algorithm == "dqn" else FROM_REWARD_PPO
    return RLConfig(algorithm=algorithm, task=task)


EASY_SAMPLER = SamplerConfig(
    profiles=("step",),
    output_magnitude=(1.0, 2.0),
    input_magnitude=(1.0, 2.0),
    process_magnitude=(1.0, 2.0),
    noise_level=0.0,
    mismatch_level=0.0,
    disturbance_probability=0.0,
)
"""Exact sensors, the nominal rover, no loads, step faults of 1-2x their scale: the sampler on
which an RL set-up must first show that it learns at all."""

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

SPLIT_SEED = 20_171_017
"""The test split's seed (the paper's conference date); no training setting moves it."""


def sampler_mapping(sampler: SamplerConfig) -> dict[str, Any]:
    """A sampler's fields as a plain mapping (to apply overrides to)."""
    return {f.name: getattr(sampler, f.name) for f in dataclasses.fields(sampler)}


def with_overrides(sampler: SamplerConfig, overrides: Mapping[str, Any]) -> SamplerConfig:
    """``sampler`` with some fields replaced (validated as any ``SamplerConfig``)."""
    return SamplerConfig.from_mapping({**sampler_mapping(sampler), **dict(overrides)})


@functools.lru_cache(maxsize=64)
def episodes_for_faulty(config: DatasetConfig, n_faulty: int) -> int:
    """The fewest leading episodes of ``config``'s seed that hold ``n_faulty`` faulty ones
    (scenarios only are drawn, nothing is simulated; remembered per config, since the split's
    fingerprint and its datasets both ask)."""
    count = episode = 0
    while count < n_faulty:
        if episode_scenario(config, episode).faults:
            count += 1
        episode += 1
        if episode > 100 * n_faulty + 1000:
            raise ValueError(
                f"the sampler draws almost no faulty episodes; {n_faulty} need more than "
                f"{episode} (raise 1 - no_fault_probability)"
            )
    return episode


@dataclass(frozen=True)
class TestSplit:
    """A frozen, versioned set of held-out conditions (see the module docstring)."""

    __test__ = False  # not a pytest class

    name: str = "rover-fdir-test"
    version: int = 1
    faulty_per_condition: int = 350
    conditions: Mapping[str, Mapping[str, Any]] = field(
        default_factory=lambda: dict(DEFAULT_CONDITIONS)
    )
    seed: int = SPLIT_SEED

    def __post_init__(self) -> None:
        if not self.conditions:
            raise ValueError("TestSplit.conditions must name at least one held-out condition")
        for name in self.conditions:
            if not isinstance(name, str) or not CONDITION_NAME.fullmatch(name):
                raise ValueError(
                    f"TestSplit.conditions: {name!r} is not a condition name; allowed: 1-64 "
                    "letters, digits, '_' or '-', starting with a letter or digit (it names a "
                    "folder under --out)"
                )
        if int(self.faulty_per_condition) < 1:
            raise ValueError(
                f"TestSplit.faulty_per_condition must be >= 1, got {self.faulty_per_condition!r}"
            )

    def dataset_config(self, condition: str, train_sampler: SamplerConfig) -> DatasetConfig:
        """The dataset of one condition: its sampler, the split seed (one stream per
        condition), and enough episodes for ``faulty_per_condition`` faulty ones."""
        sampler = with_overrides(train_sampler, self.conditions[condition])
        index = list(self.conditions).index(condition)
        base = DatasetConfig(sampler=sampler, n_episodes=1, seed=self.seed + index, stride=10)
        n_episodes = episodes_for_faulty(base, self.faulty_per_condition)
        return dataclasses.replace(base, n_episodes=n_episodes, shard_size=64)

    def fingerprint(self, train_sampler: SamplerConfig) -> str:
        """Hash of every episode the split holds (name, version, samplers, seeds, sizes)."""
        text = json.dumps(
            {
                "name": self.name,
                "version": self.version,
                "conditions": {
                    c: self.dataset_config(c, train_sampler).to_mapping() for c in self.conditions
                },
            },
            sort_keys=True,
            default=str,
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]
