"""stable-baselines3 policies as isolators: the same held-out episodes the other methods see.

An RL agent acts on ``RoverFDIR-v0`` observations, which are the residual vectors at each
decision step, exactly the rows of a dataset sampled at the decision period (stacked over a
window, or turned into their causal features, as the env does: :func:`policy_observations`).
So a trained policy can be replayed offline on stored episodes: :class:`PolicyIsolator` turns
its action distribution into a *declaration score* per step (the probability of any declare
action; for DQN, of the Boltzmann distribution of its Q-values at temperature
:data:`Q_TEMPERATURE`) and the declared class (the most probable declare action).  Sweeping a
threshold on that score is how the benchmark matches false-alarm rates across methods.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.running_mean_std import RunningMeanStd

from rover_fdir_env.noise_adaptation import NominalNoise, RunNoiseRatio
from rover_fdir_env.observations import OBSERVATIONS, bounded, sanitise
from rover_fdir_env.plumbing import require_extra
from rover_fdir_env.residual_features import episode_features

from .run_level import CHUNK, chunks

ALGORITHMS = ("ppo", "dqn", "recurrent-ppo")
"""SB3's PPO and DQN, and sb3-contrib's ``RecurrentPPO`` (an LSTM policy: memory of the whole
episode; the optional extra ``rover-fdir[recurrent]``)."""
RECURRENT = "recurrent-ppo"


def algorithm_class(name: str) -> type[BaseAlgorithm]:
    """The SB3 class of an algorithm of :data:`ALGORITHMS`."""
    if name == RECURRENT:
        return require_extra("sb3_contrib", "recurrent", "algorithm 'recurrent-ppo'").RecurrentPPO
    return {"ppo": PPO, "dqn": DQN}[name]


def policy_kind(name: str) -> str:
    """The SB3 policy an algorithm of :data:`ALGORITHMS` takes on a vector observation."""
    return "MlpLstmPolicy" if name == RECURRENT else "MlpPolicy"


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


def stack_window(residuals: np.ndarray, window: int) -> np.ndarray:
    """Residual episodes ``(E, T, R)`` as the env observes them with ``window``: at each step
    the last ``window`` rows, oldest first, zeros before the first step (``(E, T, window R)``)."""
    if window == 1:
        return residuals
    episodes, steps, width = residuals.shape
    padding = np.zeros((episodes, window - 1, width), dtype=residuals.dtype)
    padded = np.concatenate([padding, residuals], axis=1)
    windows = np.lib.stride_tricks.sliding_window_view(padded, window, axis=1)  # (E, T, R, w)
    return windows.transpose(0, 1, 3, 2).reshape(episodes, steps, window * width)


def policy_observations(
    residuals: np.ndarray,
    window: int = 1,
    observation: str = OBSERVATIONS[0],
    decision_period: float = 0.1,
    nominal_noise: NominalNoise | None = None,
) -> np.ndarray:
    """Residual episodes ``(E, T, R)`` (one row per decision step) as the env observes them
    with ``window``, ``observation`` and ``nominal_noise``: sanitised, scaled by each run's noise
    ratio (with ``nominal_noise``: :mod:`rover_fdir_env.noise_adaptation`), then stacked
    (:func:`stack_window`) or turned into their causal features
    (:func:`~rover_fdir_env.residual_features.episode_features`, clipped to the bound); float32."""
    episodes, steps, width = residuals.shape
    values, _, _ = sanitise(residuals.reshape(-1, width).astype(np.float64))
    values = values.reshape(episodes, steps, width)
    if nominal_noise is not None:  # step by step, as the env scales them
        ratio = RunNoiseRatio(episodes, nominal_noise)
        values = np.stack(
            [bounded(ratio.update(values[:, step]))[0] for step in range(steps)], axis=1
        )
    if observation == "features":
        features = episode_features(values, decision_period)
        return bounded(features.reshape(episodes * steps, -1))[0].reshape(episodes, steps, -1)
    return stack_window(values, window)


class PolicyIsolator:
    """Replays an SB3 policy over residual episodes ``(E, T, R)`` (one row per decision step),
    each observed as the env observes it with the policy's ``window``, ``observation``,
    ``decision_period`` [s] and ``nominal_noise`` (:func:`policy_observations`)."""

    def __init__(
        self,
        model: BaseAlgorithm,
        normaliser: ObservationNormaliser | None,
        window: int = 1,
        observation: str = OBSERVATIONS[0],
        decision_period: float = 0.1,
        nominal_noise: NominalNoise | None = None,
    ) -> None:
        self.model = model
        self.normaliser = normaliser
        self.window = window
        self.observation = observation
        self.decision_period = decision_period
        self.nominal_noise = nominal_noise

    def action_probabilities(self, residuals: np.ndarray) -> np.ndarray:
        """Probabilities ``(E, T, 1 + classes)`` of each action (0 = keep watching).

        Episodes go through in chunks of :data:`~classifiers.run_level.CHUNK`: each is
        observed and scored on its own, so the result is the same up to the rounding of the
        network's batched products (bit for bit on the development machine, chunk or none), and
        the feature arrays (a few kB per step and episode) stay small enough to reuse their
        memory (a 1,200-episode validation set took 16 s at once, 7.5 s in chunks, for a
        features-observing DQN)."""
        return np.concatenate(
            [
                self._chunk_probabilities(residuals[part])
                for part in chunks(len(residuals), CHUNK) or [slice(0, 0)]  # an empty set: once
            ]
        )

    @torch.no_grad()
    def _chunk_probabilities(self, residuals: np.ndarray) -> np.ndarray:
        rows = policy_observations(
            residuals, self.window, self.observation, self.decision_period, self.nominal_noise
        )
        episodes, steps, width = rows.shape
        flat = rows.reshape(-1, width)
        if self.normaliser is not None:
            flat = self.normaliser(flat)
        observations = torch.as_tensor(flat, device=self.model.device)
        policy = self.model.policy
        policy.set_training_mode(False)
        if isinstance(self.model, DQN):
            probabilities = torch.softmax(policy.q_net(observations) / Q_TEMPERATURE, dim=-1)
        elif hasattr(policy, "lstm_actor"):  # sb3-contrib's recurrent policy: step by step
            return self._recurrent_probabilities(observations.reshape(episodes, steps, -1))
        else:
            probabilities = policy.get_distribution(observations).distribution.probs
        return probabilities.cpu().numpy().reshape(episodes, steps, -1)

    def _recurrent_probabilities(self, observations: torch.Tensor) -> np.ndarray:
        """Run the LSTM through each episode from a zero state, as the env's episodes start."""
        policy = self.model.policy
        episodes, steps, _ = observations.shape
        lstm = policy.lstm_actor
        zeros = torch.zeros(lstm.num_layers, episodes, lstm.hidden_size, device=self.model.device)
        state = (zeros, zeros.clone())
        starts = torch.ones(episodes, device=self.model.device)
        probabilities = []
        for step in range(steps):
            distribution, state = policy.get_distribution(observations[:, step], state, starts)
            probabilities.append(distribution.distribution.probs)
            starts = torch.zeros_like(starts)
        return torch.stack(probabilities, dim=1).cpu().numpy()

    def scores(self, residuals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Declaration score ``(E, T)`` in [0, 1] and declared class index ``(E, T)`` (into
        ``FAULT_CLASSES``) at each step."""
        probabilities = self.action_probabilities(residuals)
        return 1.0 - probabilities[..., 0], probabilities[..., 1:].argmax(axis=-1)
