"""The batch of RoverFDIR episodes behind both the single env (N = 1) and the vector env.

One :class:`~rover_fdir_env.simulation.DiagnosedRover` (the rovers and their residual suite)
holds every episode; a decision step advances all of them ``decision_period / dt`` kernel steps
in one call, keeps the mean residual vector of each over that period (the kernel averages it,
as :func:`~rover_fdir_env.observations.block_means` does offline; sanitised), and scores the
actions by the
task's rule and reward (:mod:`rover_fdir_env.envs.tasks`).  Episodes restart row by row
(:meth:`EpisodeBatch.start`), so a vector env autoresets without rebuilding the batch.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..diagnosis import CORRECT, FALSE_ALARM, WRONG_CLASS, step_outcomes
from ..fault_classes import FAULT_CLASSES, NO_FAULT, fault_class
from ..noise_adaptation import NominalNoise, RunNoiseRatio
from ..observations import OBSERVATIONS, bounded, check_observation, sanitise
from ..plumbing import is_finite_number
from ..residual_features import ResidualFeatures, feature_names
from ..residuals import ResidualSuite, SuiteConfig
from ..scenarios import SAMPLER_FIELDS, SamplerConfig, Scenario, ScenarioSampler
from ..simulation import DiagnosedRover
from ..timing import KERNEL_STEP, steps_in
from .tasks import (
    DECLARE_OUTCOMES,
    DECLARED_CORRECT,
    DECLARED_FALSE,
    DECLARED_WRONG,
    DIAGNOSE_OUTCOMES,
    MISSED,
    NO_ALARM,
    REWARD_FIELDS,
    REWARDS,
    TASKS,
    WATCHING,
    DeclareReward,
    DiagnoseReward,
    check_task,
)

MAX_ENVS = 100_000
"""Most envs one batch may hold."""
NO_PROFILE = "none"
"""``info["fault_profile"]`` of a fault-free episode."""
TIME_TO_GO = "task.time_to_go_s"
"""Name of the last observation entry under ``task="declare"``: seconds left to the horizon."""


def resolve_configs(
    task: str,
    sampler: SamplerConfig | Mapping[str, Any] | None,
    reward: DiagnoseReward | DeclareReward | Mapping[str, Any] | None,
    overrides: Mapping[str, Any],
) -> tuple[SamplerConfig, DiagnoseReward | DeclareReward]:
    """The sampler and the task's reward from the env's kwargs: a config (or a mapping of its
    fields) plus single fields by name (``noise_level=0.5``, ``false_alarm_cost=0.3``)."""
    task = check_task(task)
    reward_type, reward_fields = REWARDS[task], REWARD_FIELDS[task]
    unknown = sorted(set(overrides) - set(SAMPLER_FIELDS) - set(reward_fields))
    if unknown:
        raise ValueError(
            f"unknown RoverFDIR options {unknown} for task={task!r}; allowed: task, sampler, "
            "reward, decision_period, window, observation, nominal_noise, suite_config, "
            "render_mode, "
            "autoreset_mode (vector "
            f"env), and the fields of SamplerConfig ({', '.join(SAMPLER_FIELDS)}) and "
            f"{reward_type.__name__} ({', '.join(reward_fields)})"
        )
    sampler_config = _as_config(SamplerConfig, sampler, "sampler")
    reward_config = _as_config(reward_type, reward, f"reward (task={task!r})")
    sampler_config = dataclasses.replace(
        sampler_config, **{k: v for k, v in overrides.items() if k in SAMPLER_FIELDS}
    )
    reward_config = dataclasses.replace(
        reward_config, **{k: v for k, v in overrides.items() if k in reward_fields}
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
        allowed = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(value) - set(allowed))
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys {unknown}; allowed: {allowed}")
        return cls(**value)
    raise ValueError(f"{name} must be a {cls.__name__}, a mapping of its fields or None")


def _check_nominal_noise(
    nominal: NominalNoise | None, step_names: tuple[str, ...], decision_period: float
) -> None:
    """Refuse a ``nominal_noise`` not measured on this env's residuals at its decision period."""
    if nominal is None:
        return
    if not isinstance(nominal, NominalNoise):
        raise ValueError(
            f"nominal_noise must be a rover_fdir_env.NominalNoise or None, got {nominal!r}"
        )
    if tuple(nominal.residual_names) != tuple(step_names):
        raise ValueError(
            "nominal_noise was measured on other residuals than this env's suite observes "
            f"({len(nominal.residual_names)} against {len(step_names)})"
        )
    if abs(nominal.decision_period - decision_period) > 1e-9:
        raise ValueError(
            f"nominal_noise was measured every {nominal.decision_period} s; this env decides "
            f"every {decision_period} s"
        )


def steps_per_decision(decision_period: float) -> int:
    """Kernel steps in one decision period (:func:`~rover_fdir_env.timing.steps_in`), with an
    error that names the field."""
    if not is_finite_number(decision_period):
        raise ValueError(f"decision_period must be a number of seconds, got {decision_period!r}")
    return steps_in(decision_period, what="decision_period")


def episode_seed(rng: np.random.Generator) -> int:
    """The sampler seed of an env's next episode, drawn from its ``np_random``."""
    return int(rng.integers(2**63 - 1))


@dataclass
class StepResult:
    """One decision step of every episode; arrays are ``(N, ...)``."""

    observations: np.ndarray  # float32 (N, window * R), or (N, len(FEATURES) * R) for features
    rewards: np.ndarray  # float64
    terminated: np.ndarray  # bool: the task ended (declare: a declaration or the horizon)
    truncated: np.ndarray  # bool: the horizon was reached (diagnose)
    outcomes: np.ndarray  # int, index into the batch's outcome_names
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
        reward: DiagnoseReward | DeclareReward,
        suite_config: SuiteConfig | None = None,
        record_history: bool = False,
        task: str = TASKS[0],
        observation: str = OBSERVATIONS[0],
        nominal_noise: NominalNoise | None = None,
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
        self.observation = check_observation(observation)
        if self.observation == "features" and self.window != 1:
            raise ValueError(
                f"window must be 1 with observation='features' (the features are the memory), "
                f"got {window!r}"
            )
        self.task = check_task(task)
        horizon = self.horizon_steps(sampler_config.duration)  # refuses one off the grid
        if self.window > horizon:
            raise ValueError(
                f"window must be at most the episode's {horizon} decision steps "
                f"(duration {sampler_config.duration} s / decision_period {decision_period} s), "
                f"got {window!r}"
            )
        if not isinstance(reward, REWARDS[self.task]):
            raise ValueError(
                f"task={self.task!r} needs a {REWARDS[self.task].__name__}, got {reward!r}"
            )
        self.reward = reward
        self.outcome_names = DIAGNOSE_OUTCOMES if self.task == "diagnose" else DECLARE_OUTCOMES
        self.sampler = ScenarioSampler(sampler_config)
        if suite_config is None:
            suite_config = SuiteConfig.for_measurements(sampler_config.noise_level > 0.0)
        if not isinstance(suite_config, SuiteConfig):
            raise ValueError(
                f"suite_config must be a SuiteConfig (e.g. SuiteConfig.for_measurements(True)), "
                f"got {suite_config!r}"
            )
        if abs(suite_config.dt - KERNEL_STEP) > 1e-12:
            raise ValueError(
                f"suite_config.dt must be the kernel step {KERNEL_STEP} s, not {suite_config.dt}"
            )
        self._placeholder = [Scenario(duration=sampler_config.duration)] * self.n_envs
        self._suite_config = suite_config
        self._rover: DiagnosedRover | None = None  # built on the first start (see `rover`)
        self.step_names = ResidualSuite(suite_config, n_envs=1).names
        n, r = self.n_envs, len(self.step_names)
        _check_nominal_noise(nominal_noise, self.step_names, decision_period)
        self.noise = None if nominal_noise is None else RunNoiseRatio(n, nominal_noise)
        self.features = (
            ResidualFeatures(n, r, self.decision_period) if self.observation == "features" else None
        )
        step_entries = self.step_names if self.features is None else feature_names(self.step_names)
        self.observation_names = (
            step_entries
            if self.window == 1
            else tuple(
                f"{name}@-{lag}" for lag in range(self.window - 1, -1, -1) for name in step_entries
            )
        ) + ((TIME_TO_GO,) if self.task == "declare" else ())
        self.windows = np.zeros((n, self.window, len(step_entries)), dtype=np.float32)
        self.decisions = np.zeros(n, dtype=np.int64)
        self.horizons = np.ones(n, dtype=np.int64)
        # Faults of each episode: onset and end [s] (inf pads) and FAULT_CLASSES index (-1 pads).
        self.fault_onsets = np.full((n, 1), np.inf)
        self.fault_ends = np.full((n, 1), np.inf)
        self.fault_class_ids = np.full((n, 1), -1, dtype=np.int64)
        self.labels = np.full(n, NO_FAULT, dtype=object)
        self.onsets = np.full(n, np.inf)
        self.profiles = np.full(n, NO_PROFILE, dtype=object)
        self.record_history = record_history
        self.histories: list[dict[str, list]] = [_empty_history() for _ in range(n)]

    @property
    def rover(self) -> DiagnosedRover:
        """The rovers and their suite, built when first needed: an env built only to read its
        spaces (Gymnasium's ``AsyncVectorEnv`` builds one in the parent) costs no simulation."""
        if self._rover is None:
            self._rover = DiagnosedRover(self._placeholder, self._suite_config)
        return self._rover

    @property
    def scenarios(self) -> list[Scenario]:
        """The scenario each episode runs."""
        return self._placeholder if self._rover is None else self._rover.rovers.scenarios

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
        if self.features is not None:
            self.features.reset(envs)
        if self.noise is not None:
            self.noise.reset(envs)
        self.decisions[envs] = 0
        self.horizons[envs] = horizons
        n_faults = max(len(s.faults) for s in scenarios)
        if n_faults > self.fault_onsets.shape[1]:
            pad = ((0, 0), (0, n_faults - self.fault_onsets.shape[1]))
            self.fault_onsets = np.pad(self.fault_onsets, pad, constant_values=np.inf)
            self.fault_ends = np.pad(self.fault_ends, pad, constant_values=np.inf)
            self.fault_class_ids = np.pad(self.fault_class_ids, pad, constant_values=-1)
        for env, scenario in zip(envs, scenarios, strict=True):
            faults = sorted(scenario.faults, key=lambda f: f.onset)
            self.fault_onsets[env] = np.inf
            self.fault_ends[env] = np.inf
            self.fault_class_ids[env] = -1
            for column, fault in enumerate(faults):
                self.fault_onsets[env, column] = fault.onset
                self.fault_ends[env, column] = fault.end
                self.fault_class_ids[env, column] = FAULT_CLASSES.index(fault_class(fault))
            self.labels[env] = fault_class(faults[0]) if faults else NO_FAULT
            self.onsets[env] = faults[0].onset if faults else math.inf
            self.profiles[env] = faults[0].profile if faults else NO_PROFILE
            self.histories[env] = _empty_history()

    def observations(self, envs: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Current observations ``(len(envs), len(observation_names))`` (new arrays)."""
        flat = self.windows[envs].reshape(-1, self.windows[0].size)
        if self.task == "diagnose":
            return flat.copy()
        time_to_go = (self.horizons[envs] - self.decisions[envs]) * self.decision_period
        return np.concatenate([flat, time_to_go.astype(np.float32).reshape(-1, 1)], axis=1)

    def acting(self, times: np.ndarray) -> np.ndarray:
        """``(N, C)`` bool: the classes of each episode's faults acting at ``times`` ``(N,)``
        [s], ``onset <= t < end`` (as the datasets' labels)."""
        now = times[:, None]
        active = (self.fault_onsets <= now) & (now < self.fault_ends)
        classes = np.arange(len(FAULT_CLASSES))
        return ((self.fault_class_ids[:, :, None] == classes) & active[:, :, None]).any(axis=1)

    def step(self, actions: np.ndarray) -> StepResult:
        """Act on every episode by the task's rule (:mod:`rover_fdir_env.envs.tasks`)."""
        actions = np.asarray(actions, dtype=np.int64).reshape(self.n_envs)
        times = self.times()
        diagnosed = actions[:, None] - 1 == np.arange(len(FAULT_CLASSES))
        outcomes = step_outcomes(actions > 0, diagnosed, self.acting(times))
        if self.task == "diagnose":
            return self._diagnose(outcomes)
        return self._declare(actions > 0, outcomes, times)

    def _advance(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance every rover one decision period and push a new observation onto ``rows``;
        returns the non-finite and clipped counts of each row's new entries."""
        non_finite = np.zeros(self.n_envs, dtype=np.int64)
        clipped = np.zeros(self.n_envs, dtype=np.int64)
        steps = self.steps_per_decision
        # The kernel's means, and the true state of the decision's last step only.
        measured, result = self.rover.advance(steps, mean_block=steps, every_state=False)
        values, bad, big = sanitise(result.residuals[:, 0])
        entries = values
        if self.noise is not None:  # between the values and the centres
            entries = bounded(self.noise.update(values, rows))[0]
        if self.features is not None:  # features of bounded residuals: finite, maybe > bound
            entries, big_features = bounded(self.features.update(entries, rows))
            big = big + big_features
        non_finite[rows] = bad[rows]
        clipped[rows] = big[rows]
        self.decisions[rows] += 1
        if self.window > 1:
            self.windows[rows, :-1] = self.windows[rows, 1:]
        self.windows[rows, -1] = entries[rows]
        if self.record_history:
            self._record(np.flatnonzero(rows), measured.true_states[:, -1, :2], values)
        return non_finite, clipped

    def _diagnose(self, outcomes: np.ndarray) -> StepResult:
        rewards = self.reward(outcomes)
        non_finite, clipped = self._advance(np.ones(self.n_envs, dtype=bool))
        return StepResult(
            observations=self.observations(),
            rewards=rewards,
            terminated=np.zeros(self.n_envs, dtype=bool),
            truncated=self.decisions >= self.horizons,
            outcomes=outcomes + 1,  # DIAGNOSE_OUTCOMES[0] is "start"
            non_finite=non_finite,
            clipped=clipped,
        )

    def _declare(self, declare: np.ndarray, outcomes: np.ndarray, times: np.ndarray) -> StepResult:
        reward = self.reward
        ends = declare & (reward.wrong_class_ends | (outcomes != WRONG_CLASS))
        watch = ~ends
        if watch.any():
            non_finite, clipped = self._advance(watch)
        else:
            non_finite = np.zeros(self.n_envs, dtype=np.int64)
            clipped = np.zeros(self.n_envs, dtype=np.int64)
        now = self.times()
        # delay accrued over the watched period [t, t + period] while the first fault acts
        # (faults are kept in order of onset: column 0 is the first)
        first_end = self.fault_ends[:, 0]
        accrued = np.clip(np.minimum(now, first_end) - np.maximum(times, self.onsets), 0.0, None)
        horizon = watch & (self.decisions >= self.horizons)
        faulty_at_horizon = self.acting(now).any(axis=1)
        codes = np.full(self.n_envs, WATCHING, dtype=np.int64)
        codes[declare & (outcomes == CORRECT)] = DECLARED_CORRECT
        codes[declare & (outcomes == WRONG_CLASS)] = DECLARED_WRONG
        codes[declare & (outcomes == FALSE_ALARM)] = DECLARED_FALSE
        codes[horizon & faulty_at_horizon] = MISSED
        codes[horizon & ~faulty_at_horizon] = NO_ALARM
        # The declaration pays by what it declared, also where the horizon gives the step's
        # outcome (a wrong class that does not end the episode, declared at the last step).
        rewards = np.select(
            [declare & (outcomes == o) for o in (CORRECT, WRONG_CLASS, FALSE_ALARM)],
            [reward.correct_bonus, -reward.wrong_class_penalty, -reward.false_alarm_penalty],
            0.0,
        )
        rewards = rewards - np.where(watch, reward.delay_penalty * accrued, 0.0)
        rewards = rewards - np.where(codes == MISSED, reward.missed_fault_penalty, 0.0)
        return StepResult(
            observations=self.observations(),
            rewards=rewards,
            terminated=ends | horizon,
            truncated=np.zeros(self.n_envs, dtype=bool),
            outcomes=codes,
            non_finite=non_finite,
            clipped=clipped,
        )

    def info(
        self, env: int, outcome: int = 0, non_finite: int = 0, clipped: int = 0
    ) -> dict[str, Any]:
        """One episode's ``info`` (see the env docstring)."""
        return {
            "fault_class": str(self.labels[env]),
            "fault_onset": float(self.onsets[env]),
            "fault_profile": str(self.profiles[env]),
            "time": float(self.times(env)),
            "outcome": self.outcome_names[outcome],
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
            "outcome": np.array(self.outcome_names, dtype=object)[outcomes],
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
