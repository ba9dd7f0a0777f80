"""stable-baselines3 policies as isolators: the same held-out episodes the other methods see.

An RL agent acts on ``RoverFDIR-v0`` observations, which are the residual vectors at each
decision step, exactly the rows of a dataset sampled at the decision period.  So a trained policy
can be replayed offline on stored episodes: :class:`PolicyIsolator` turns its action
distribution into a *declaration score* per step (the probability of any declare action; for
DQN, of the Boltzmann distribution of its Q-values at temperature :data:`Q_TEMPERATURE`) and
the declared class (the most probable declare action).  Sweeping a threshold on that score is
how the benchmark matches false-alarm rates across methods.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.running_mean_std import RunningMeanStd

from rover_fdir_env.observations import sanitise

ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "dqn": DQN}
Q_TEMPERATURE = 0.01
"""Temperature [reward units] of a DQN policy's Boltzmann distribution over its Q-values.  The
env's rewards differ by 0.05-1 between outcomes, so at 0.01 the declaration score follows the
best declaration's advantage over "no fault"; at 1 it would be near 20/21 everywhere, the sum
of all twenty classes' small advantages."""


@dataclass
class ObservationNormaliser:
    """``clip((obs - mean) / sqrt(var + eps), +-clip)``: SB3 ``VecNormalize``'s statistics."""

    mean: np.ndarray
    var: np.ndarray
    clip: float = 10.0
    epsilon: float = 1e-8

    @classmethod
    def from_running(cls, statistics: RunningMeanStd, clip: float) -> ObservationNormaliser:
        """Copy the statistics of a ``VecNormalize``."""
        return cls(statistics.mean.copy(), statistics.var.copy(), clip)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        scaled = (observations - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(scaled, -self.clip, self.clip).astype(np.float32)


class PolicyIsolator:
    """Replays an SB3 policy over residual episodes ``(E, T, R)`` (one row per decision step)."""

    def __init__(self, model: BaseAlgorithm, normaliser: ObservationNormaliser | None) -> None:
        self.model = model
        self.normaliser = normaliser

    @torch.no_grad()
    def action_probabilities(self, residuals: np.ndarray) -> np.ndarray:
        """Probabilities ``(E, T, 1 + classes)`` of each action (0 = keep watching)."""
        episodes, steps, width = residuals.shape
        flat, _, _ = sanitise(residuals.reshape(-1, width).astype(np.float64))
        if self.normaliser is not None:
            flat = self.normaliser(flat)
        observations = torch.as_tensor(flat, device=self.model.device)
        policy = self.model.policy
        policy.set_training_mode(False)
        if isinstance(self.model, DQN):
            probabilities = torch.softmax(policy.q_net(observations) / Q_TEMPERATURE, dim=-1)
        else:
            probabilities = policy.get_distribution(observations).distribution.probs
        return probabilities.cpu().numpy().reshape(episodes, steps, -1)

    def scores(self, residuals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Declaration score ``(E, T)`` in [0, 1] and declared class index ``(E, T)`` (into
        ``FAULT_CLASSES``) at each step."""
        probabilities = self.action_probabilities(residuals)
        return 1.0 - probabilities[..., 0], probabilities[..., 1:].argmax(axis=-1)
