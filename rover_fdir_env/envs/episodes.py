"""The batch of RoverFDIR episodes behind both the single env (N = 1) and the vector env.

One :class:`~rover_fdir_env.simulation.DiagnosedRover` (the rovers and their residual suite)
holds every episode; a decision step advances all of them ``decision_period / dt`` kernel steps
in one call, keeps the mean residual vector of each over that period
(:func:`~rover_fdir_env.observations.block_means`, sanitised), and scores declarations with
:class:`RewardConfig`.  Episodes restart row by row (:meth:`EpisodeBatch.start`), so a vector
env autoresets without rebuilding the batch.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..fault_classes import FAULT_CLASSES, NO_FAULT, fault_class
from ..observations import block_means, sanitise
from ..residuals import SuiteConfig
from ..scenarios import SAMPLER_FIELDS, SamplerConfig, Scenario, ScenarioSampler
from ..simulation import DiagnosedRover
from ..timing import KERNEL_STEP, steps_in

MAX_ENVS = 100_000
"""Most envs one batch may hold."""
OUTCOMES = ("watching", "correct", "wrong_class", "false_alarm", "missed", "no_alarm")
"""``info["outcome"]``: still running, or how the episode ended."""
WATCHING, CORRECT, WRONG_CLASS, FALSE_ALARM, MISSED, NO_ALARM = range(len(OUTCOMES))
NO_PROFILE = "none"
"""``info["fault_profile"]`` of a fault-free episode."""


@dataclass(frozen=True)
class RewardConfig:
    """Reward weights (all >= 0); see the reward table of :mod:`rover_fdir_env.envs.rover_fdir`."""

    correct_bonus: float = 1.0
    delay_penalty: float = 0.02  # per second from onset to declaration
    false_alarm_penalty: float = 1.0
    wrong_class_penalty: float = 0.5
    missed_fault_penalty: float = 1.0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if (
                not isinstance(value, int | float)
                or isinstance(value, bool)
                or not math.isfinite(value)
                or value < 0.0
            ):
                raise ValueError(
                    f"RewardConfig.{field.name} must be a finite number >= 0, got {value!r}"
                )


REWARD_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(RewardConfig))


def resolve_configs(
    sampler: SamplerConfig | Mapping[str, Any] | None,
    reward: RewardConfig | Mapping[str, Any] | None,
    overrides: Mapping[str, Any],
) -> tuple[SamplerConfig, RewardConfig]:
    """The sampler and reward configs from the env's kwargs: a config (or a mapping of its fields)
    plus single fields by name (``noise_level=0.5``, ``false_alarm_penalty=2``)."""
    unknown = sorted(set(overrides) - set(SAMPLER_FIELDS) - set(REWARD_FIELDS))
    if unknown:
        raise ValueError(
            f"unknown RoverFDIR options {unknown}; allowed: sampler, reward, decision_period, "
            f"window, suite_config, render_mode, and the fields of SamplerConfig "
            f"({', '.join(SAMPLER_FIELDS)}) and RewardConfig ({', '.join(REWARD_FIELDS)})"
        )
    sampler_config = _as_config(SamplerConfig, sampler, "sampler")
    reward_config = _as_config(RewardConfig, reward, "reward")
    sampler_config = dataclasses.replace(
        sampler_config, **{k: v for k, v in overrides.items() if k in SAMPLER_FIELDS}
    )
    reward_config = dataclasses.replace(
        reward_config, **{k: v for k, v in overrides.items() if k in REWARD_FIELDS}
    )
    return sampler_config, reward_config


def _as_config(cls: type, value: Any, name: str) -> Any:
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        if cls is SamplerConfig:
            return SamplerConfig.from_mapping(value)
        unknown = sorted(set(value) - set(REWARD_FIELDS))
        if unknown:
            raise ValueError(f"unknown RewardConfig keys {unknown}; allowed: {REWARD_FIELDS}")
        return RewardConfig(**value)
    raise ValueError(f"{name} must be a {cls.__name__}, a mapping of its fields or None")


def steps_per_decision(decision_period: float) -> int:
    """Kernel steps in one decision period (:func:`~rover_fdir_env.timing.steps_in`), with an
    error that names the field."""
    if not isinstance(decision_period, int | float) or isinstance(decision_period, bool):
        raise ValueError(f"decision_period must be a number of seconds, got {decision_period!r}")
    try:
        return steps_in(decision_period)
    except ValueError as error:
        raise ValueError(f"decision_period: {error}") from None


def episode_seed(rng: np.random.Generator) -> int:
    """The sampler seed of an env's next episode, drawn from its ``np_random``."""
    return int(rng.integers(2**63 - 1))


@dataclass
class StepResult:
    """One decision step of every episode; arrays are ``(N, ...)``."""

    observations: np.ndarray  # float32 (N, window * R)
    rewards: np.ndarray  # float64
    terminated: np.ndarray  # bool: a class was declared
    truncated: np.ndarray  # bool: the horizon was reached
    outcomes: np.ndarray  # int, index into OUTCOMES
    non_finite: np.ndarray  # int64, non-finite residual entries in the new observation
    clipped: np.ndarray  # int64, finite entries clipped to the bound


class EpisodeBatch:
    """``n_envs`` RoverFDIR episodes stepped together (see the module docstring)."""

    def __init__(
        self,
        n_envs: int,
        sampler_config: SamplerConfig,
        decision_period: float,
        window: int,
        reward: RewardConfig,
        suite_config: SuiteConfig | None = None,
        record_history: bool = False,
    ) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {n_envs!r}")
        if n_envs > MAX_ENVS:
            raise ValueError(
                f"num_envs {n_envs} is more than one batch holds; allowed: <= {MAX_ENVS} "
                f"(about {MAX_ENVS * 20_000 / 1e9:g} GB of batch state)"
            )
        if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1:
            raise ValueError(f"window must be a positive integer (decision steps), got {window!r}")
        self.n_envs = int(n_envs)
        self.steps_per_decision = steps_per_decision(decision_period)
        self.decision_period = float(decision_period)
        self.window = int(window)
        self.reward = reward
        self.sampler = ScenarioSampler(sampler_config)
        self.horizon_steps(sampler_config.duration)  # refuses a duration off the decision grid
        if suite_config is None:
            suite_config = SuiteConfig.for_measurements(sampler_config.noise_level > 0.0)
        if abs(suite_config.dt - KERNEL_STEP) > 1e-12:
            raise ValueError(
                f"suite_config.dt must be the kernel step {KERNEL_STEP} s, not {suite_config.dt}"
            )
        placeholder = [Scenario(duration=sampler_config.duration)] * self.n_envs
        self.rover = DiagnosedRover(placeholder, suite_config)
        self.step_names = self.rover.suite.names
        n, r = self.n_envs, len(self.step_names)
        self.observation_names = (
            self.step_names
            if self.window == 1
            else tuple(
                f"{name}@-{lag}"
                for lag in range(self.window - 1, -1, -1)
                for name in self.step_names
            )
        )
        self.windows = np.zeros((n, self.window, r), dtype=np.float32)
        self.decisions = np.zeros(n, dtype=np.int64)
        self.horizons = np.ones(n, dtype=np.int64)
        # Faults of each episode: onset [s] (inf pads) and FAULT_CLASSES index (-1 pads).
        self.fault_onsets = np.full((n, 1), np.inf)
        self.fault_class_ids = np.full((n, 1), -1, dtype=np.int64)
        self.labels = np.full(n, NO_FAULT, dtype=object)
        self.onsets = np.full(n, np.inf)
        self.profiles = np.full(n, NO_PROFILE, dtype=object)
        self.record_history = record_history
        self.histories: list[dict[str, list]] = [_empty_history() for _ in range(n)]

    @property
    def scenarios(self) -> list[Scenario]:
        """The scenario each episode runs."""
        return self.rover.rovers.scenarios

    def horizon_steps(self, duration: float) -> int:
        """Decision steps in ``duration`` [s], which must be a multiple of the decision period."""
        steps = round(duration / self.decision_period)
        if steps < 1 or abs(steps * self.decision_period - duration) > 1e-9 * max(1.0, duration):
            raise ValueError(
                f"episode duration {duration} s must be a multiple of the decision period "
                f"{self.decision_period} s"
            )
        return steps

    def times(self, envs: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Time [s] of each episode's latest observation (the rover's own step clock)."""
        return (self.decisions[envs] * self.steps_per_decision) * KERNEL_STEP

    def sample(self, rng: np.random.Generator) -> Scenario:
        """The next episode's scenario for an env whose ``np_random`` is ``rng``."""
        return self.sampler.sample(episode_seed(rng))

    def start(self, envs: Sequence[int] | np.ndarray, scenarios: Sequence[Scenario]) -> None:
        """Start new episodes on rows ``envs``, one scenario each; the other rows carry on."""
        envs = np.asarray(envs, dtype=np.int64).reshape(-1)
        scenarios = list(scenarios)
        if not all(isinstance(s, Scenario) for s in scenarios):
            raise ValueError("a forced scenario must be a rover_fdir_env.Scenario")
        horizons = [self.horizon_steps(s.duration) for s in scenarios]
        self.rover.reset_envs(envs, scenarios)
        self.windows[envs] = 0.0
        self.decisions[envs] = 0
        self.horizons[envs] = horizons
        n_faults = max(len(s.faults) for s in scenarios)
        if n_faults > self.fault_onsets.shape[1]:
            pad = ((0, 0), (0, n_faults - self.fault_onsets.shape[1]))
            self.fault_onsets = np.pad(self.fault_onsets, pad, constant_values=np.inf)
            self.fault_class_ids = np.pad(self.fault_class_ids, pad, constant_values=-1)
        for env, scenario in zip(envs, scenarios, strict=True):
            faults = sorted(scenario.faults, key=lambda f: f.onset)
            self.fault_onsets[env] = np.inf
            self.fault_class_ids[env] = -1
            for column, fault in enumerate(faults):
                self.fault_onsets[env, column] = fault.onset
                self.fault_class_ids[env, column] = FAULT_CLASSES.index(fault_class(fault))
            self.labels[env] = fault_class(faults[0]) if faults else NO_FAULT
            self.onsets[env] = faults[0].onset if faults else math.inf
            self.profiles[env] = faults[0].profile if faults else NO_PROFILE
            self.histories[env] = _empty_history()

    def observations(self, envs: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Current observations ``(len(envs), window * R)`` (new arrays)."""
        return self.windows[envs].reshape(-1, self.window * len(self.step_names)).copy()

    def step(self, actions: np.ndarray) -> StepResult:
        """Act on every episode: 0 watches a decision period, ``i`` declares FAULT_CLASSES[i-1]."""
        actions = np.asarray(actions, dtype=np.int64).reshape(self.n_envs)
        declare = actions > 0
        watch = ~declare
        n = self.n_envs
        non_finite = np.zeros(n, dtype=np.int64)
        clipped = np.zeros(n, dtype=np.int64)
        if watch.any():
            measured, result = self.rover.advance(self.steps_per_decision)
            values, bad, big = sanitise(
                block_means(result.residuals, self.steps_per_decision)[:, 0]
            )
            non_finite[watch] = bad[watch]
            clipped[watch] = big[watch]
            self.decisions[watch] += 1
            if self.window > 1:
                self.windows[watch, :-1] = self.windows[watch, 1:]
            self.windows[watch, -1] = values[watch]
            if self.record_history:
                self._record(np.flatnonzero(watch), measured.true_states[:, -1, :2], values)
        times = self.times()
        started = self.fault_onsets <= times[:, None]
        any_started = started.any(axis=1)
        truncated = watch & (self.decisions >= self.horizons)
        right_class = (started & (self.fault_class_ids == (actions - 1)[:, None])).any(axis=1)
        outcomes = np.full(n, WATCHING, dtype=np.int64)
        outcomes[declare & ~any_started] = FALSE_ALARM
        outcomes[declare & any_started & ~right_class] = WRONG_CLASS
        outcomes[declare & right_class] = CORRECT
        outcomes[truncated & any_started] = MISSED
        outcomes[truncated & ~any_started] = NO_ALARM
        reward = self.reward
        delay = np.where(outcomes == CORRECT, times - self.onsets, 0.0)
        rewards = np.select(
            [
                outcomes == CORRECT,
                outcomes == WRONG_CLASS,
                outcomes == FALSE_ALARM,
                outcomes == MISSED,
            ],
            [
                reward.correct_bonus - reward.delay_penalty * delay,
                -reward.wrong_class_penalty,
                -reward.false_alarm_penalty,
                -reward.missed_fault_penalty,
            ],
            0.0,
        )
        return StepResult(
            observations=self.observations(),
            rewards=rewards,
            terminated=declare,
            truncated=truncated,
            outcomes=outcomes,
            non_finite=non_finite,
            clipped=clipped,
        )

    def info(
        self, env: int, outcome: int = WATCHING, non_finite: int = 0, clipped: int = 0
    ) -> dict[str, Any]:
        """One episode's ``info`` (see the env docstring)."""
        return {
            "fault_class": str(self.labels[env]),
            "fault_onset": float(self.onsets[env]),
            "fault_profile": str(self.profiles[env]),
            "time": float(self.times(env)),
            "outcome": OUTCOMES[outcome],
            "non_finite": int(non_finite),
            "clipped": int(clipped),
        }

    def infos(
        self,
        envs: np.ndarray,
        outcomes: np.ndarray | None = None,
        non_finite: np.ndarray | None = None,
        clipped: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """:meth:`info` of rows ``envs`` as arrays (``(len(envs),)`` each)."""
        n = len(envs)
        zeros = np.zeros(n, dtype=np.int64)
        outcomes = zeros if outcomes is None else outcomes
        return {
            "fault_class": self.labels[envs].copy(),
            "fault_onset": self.onsets[envs].copy(),
            "fault_profile": self.profiles[envs].copy(),
            "time": self.times(envs),
            "outcome": np.array(OUTCOMES, dtype=object)[outcomes],
            "non_finite": zeros.copy() if non_finite is None else non_finite.copy(),
            "clipped": zeros.copy() if clipped is None else clipped.copy(),
        }

    def _record(self, envs: np.ndarray, positions: np.ndarray, values: np.ndarray) -> None:
        times = self.times()
        for env in envs:
            history = self.histories[env]
            history["time"].append(float(times[env]))
            history["position"].append(positions[env].copy())
            history["residuals"].append(values[env].copy())


def _empty_history() -> dict[str, list]:
    return {"time": [], "position": [], "residuals": []}
