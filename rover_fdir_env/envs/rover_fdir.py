"""RoverFDIR-v0: detect and isolate a fault of a skid-steer rover from its residuals.

## Description

A Lynxmotion 4WD3 rover drives a waypoint path in closed loop (``rover_fdir_env.rover``) while a
residual suite of forward and Genisa inverse simulation (``rover_fdir_env.residuals``, paper
Fig. 12) compares what it measures with what the nominal model expects.  Each episode is a
:class:`~rover_fdir_env.scenarios.Scenario` drawn by a
:class:`~rover_fdir_env.scenarios.ScenarioSampler`: with probability ``no_fault_probability``
fault-free, otherwise one fault (sensor, supply voltage or wheel torque; step, ramp,
intermittent, stuck or gain) that starts after a fault-free stretch, under sensor noise,
parameter mismatch and external disturbances that are not faults.  The agent watches the
residuals and solves one of two tasks (``task=``, :mod:`rover_fdir_env.envs.tasks`):
``"diagnose"`` (the default) says at every step what is wrong; ``"declare"`` declares once.

## Action Space

``Discrete(1 + len(FAULT_CLASSES))`` (21): ``i >= 1`` names ``FAULT_CLASSES[i - 1]``
(``rover_fdir_env.fault_classes``: the 16 sensors ``output.<channel>``, ``input.voltage_left``,
``input.voltage_right``, ``process.torque_left``, ``process.torque_right``).  ``0`` says "no
fault" (diagnose) or keeps watching (declare); under ``declare`` a class ends the episode.

## Observation Space

``Box(-1000, 1000, (window * R,), float32)`` with the ``R`` residuals of the suite
:meth:`SuiteConfig.for_measurements` picks (94 robust residuals with sensor noise, the default;
the paper's 94 with exact sensors):
the mean residual vector over the latest decision period, or with ``window > 1`` the last
``window`` of them, oldest first (zeros before the first step).  With ``observation="features"``
each residual is described instead by 8 causal window statistics of its past in the episode
(``rover_fdir_env.residual_features``: the level, its 3-s mean, its shift from the run's start
level, the largest and smallest recent and episode-long 1-s changes, its 1-s spread), a memory
for a memoryless policy: ``(8 R,)``, named ``<residual>#<feature>``.  Under
``task="declare"`` one entry follows, ``task.time_to_go_s``: seconds left to the horizon, within
``[0, 3600]`` (the longest episode a scenario may run).
``env.unwrapped.residual_names`` names every entry (``output.accel_x:measured-forward``; with a
window, ``output.accel_x:measured-forward@-2`` is two decision steps old).  Units are the
residual's own (m, rad, m/s^2, rad/s, V, N m, A).  An entry that is not finite, or beyond the
bound, is clipped to ``+-OBSERVATION_BOUND`` = 1000 (NaN reads +1000) and counted in ``info``.

## Rewards

An action answers the latest observation and is scored at its time ``t`` by the rule of
:mod:`rover_fdir_env.diagnosis` (the benchmark's rule): ``correct`` names exactly the acting
fault, ``false_alarm`` names a fault while none acts, ``wrong_class`` another fault than the
acting one, ``undetected`` says no fault while one acts.  A fault acts from its onset until its
end (``Fault.duration``; the sampler's last to the end of the run), as in the datasets' labels,
so it is nameable from the first observation that contains it.

* ``diagnose``: every step pays :class:`~rover_fdir_env.envs.tasks.DiagnoseReward` [+0.1 correct,
  -0.2 false alarm, -0.05 wrong class, -0.05 undetected, 0 quiet].  The action does not change the
  rover, so ``gamma = 0`` is exact.
* ``declare``: :class:`~rover_fdir_env.envs.tasks.DeclareReward` [+1 correct, -0.5 wrong class,
  -1 false alarm, -1 a fault missed at the horizon, -0.02 per second a fault acts undeclared,
  paid as it accrues].

## Starting State

The rover at rest at the origin heading +x; the estimators start at the true initial state.  The
scenario comes from the sampler, seeded from ``self.np_random`` (``reset(seed=...)``), or is
forced with ``reset(options={"scenario": scenario})``.

## Episode End

``diagnose``: *truncated* at the scenario's duration (30 s by default), after ``duration /
decision_period`` steps.  ``declare``: *terminated* by a declaration (a wrong class goes on when
``wrong_class_ends=False``) or at the horizon, where a missed fault is paid (the horizon is part
of the task, and the observation holds the time to go).  ``step()`` after the end raises
``gymnasium.error.ResetNeeded``.

## Info

``fault_class`` (true class, or ``"no_fault"``), ``fault_onset`` [s] (``inf`` when fault-free:
``nan`` would make the info of two identical steps compare unequal), ``fault_profile`` (``"none"``
when fault-free), ``time`` [s] of the observation, ``outcome`` (diagnose: the step's outcome,
``start`` after a reset; declare: ``watching``, ``correct``, ``wrong_class``, ``false_alarm``,
``missed``, ``no_alarm``), ``non_finite`` and ``clipped`` (entries of this observation that
were sanitised).

## Arguments

```python
gymnasium.make("RoverFDIR-v0", task="diagnose", sampler=SamplerConfig(...),
               decision_period=0.1, window=1, reward=DiagnoseReward(...), suite_config=None,
               render_mode=None, observation="residuals", nominal_noise=None, **fields)
```

``sampler`` is a ``SamplerConfig`` or a mapping of its fields, ``reward`` the task's reward
(``DiagnoseReward`` or ``DeclareReward``) or a mapping of its fields; any field of either may
also be given by name (``noise_level=0.0``, ``false_alarm_cost=0.3``).
``decision_period`` [s] must be a multiple of the 0.01 s kernel step.  ``suite_config`` defaults
to the suite with exact derivatives when ``noise_level == 0``, the derivative filter otherwise.
``render_mode="rgb_array"`` draws the path and the residuals so far.  ``nominal_noise`` (a
:class:`~rover_fdir_env.noise_adaptation.NominalNoise` measured on fault-free training runs)
scales each episode's residuals by its sensor-noise ratio before they are observed, so noisier
sensors than the training's do not read as faults (:mod:`rover_fdir_env.noise_adaptation`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..fault_classes import FAULT_CLASSES
from ..noise_adaptation import NominalNoise
from ..observations import OBSERVATION_BOUND, OBSERVATIONS
from ..residuals import SuiteConfig
from ..scenarios import SAMPLER_LIMITS, SamplerConfig, Scenario
from .episodes import EpisodeBatch, resolve_configs
from .tasks import TASKS, DeclareReward, DiagnoseReward

RENDER_MODES = ("rgb_array",)


def check_render_mode(render_mode: str | None) -> None:
    """Refuse render modes the envs cannot draw."""
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}")


class EpisodeBatchView:
    """What the single env and the vector env share: each is a view of one :class:`EpisodeBatch`
    built from the env's keyword arguments (see the module docstring)."""

    _batch: EpisodeBatch

    def _build_batch(
        self,
        n_envs: int,
        task: str,
        sampler: SamplerConfig | Mapping[str, Any] | None,
        decision_period: float,
        window: int,
        reward: DiagnoseReward | DeclareReward | Mapping[str, Any] | None,
        suite_config: SuiteConfig | None,
        render_mode: str | None,
        fields: Mapping[str, Any],
        observation: str = OBSERVATIONS[0],
        nominal_noise: NominalNoise | None = None,
    ) -> None:
        check_render_mode(render_mode)
        self.sampler_config, self.reward_config = resolve_configs(task, sampler, reward, fields)
        self._batch = EpisodeBatch(
            n_envs,
            self.sampler_config,
            decision_period,
            window,
            self.reward_config,
            suite_config,
            record_history=render_mode is not None,
            task=task,
            observation=observation,
            nominal_noise=nominal_noise,
        )
        self.residual_names: tuple[str, ...] = self._batch.observation_names
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.decision_period}

    @property
    def step_names(self) -> tuple[str, ...]:
        """The residuals of one decision step: the observation holds ``window`` of them."""
        return self._batch.step_names

    @property
    def task(self) -> str:
        """``"diagnose"`` or ``"declare"`` (:mod:`rover_fdir_env.envs.tasks`)."""
        return self._batch.task

    @property
    def observation(self) -> str:
        """``"residuals"`` or ``"features"`` (:data:`~rover_fdir_env.observations.OBSERVATIONS`)."""
        return self._batch.observation

    @property
    def decision_period(self) -> float:
        """Seconds the rover advances per step (a multiple of the 0.01 s kernel step)."""
        return self._batch.decision_period

    @property
    def window(self) -> int:
        """Decision steps stacked in an observation."""
        return self._batch.window

    def _observation_space(self) -> spaces.Box:
        """The single-episode observation space."""
        size = len(self._batch.observation_names)
        low = np.full(size, -OBSERVATION_BOUND, dtype=np.float32)
        high = np.full(size, OBSERVATION_BOUND, dtype=np.float32)
        if self._batch.task == "declare":  # the time to go, last: an episode's length at most
            low[-1], high[-1] = 0.0, SAMPLER_LIMITS["duration"]
        return spaces.Box(low, high, dtype=np.float32)

    def _frame(self, env: int) -> np.ndarray:
        """Episode ``env``'s current frame, ``(H, W, 3)`` uint8."""
        from .rendering import figure_pixels, frame_figure

        batch = self._batch
        return figure_pixels(
            frame_figure(
                batch.scenarios[env],
                batch.histories[env],
                batch.step_names,
                str(batch.labels[env]),
                float(batch.times(env)),
            )
        )


class RoverFDIREnv(EpisodeBatchView, gym.Env[np.ndarray, np.int64]):
    """Fault detection and isolation on a rover's residuals (see the module docstring)."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10}

    def __init__(
        self,
        task: str = TASKS[0],
        sampler: SamplerConfig | Mapping[str, Any] | None = None,
        decision_period: float = 0.1,
        window: int = 1,
        reward: DiagnoseReward | DeclareReward | Mapping[str, Any] | None = None,
        suite_config: SuiteConfig | None = None,
        render_mode: str | None = None,
        observation: str = OBSERVATIONS[0],
        nominal_noise: NominalNoise | None = None,
        **fields: Any,
    ) -> None:
        self._build_batch(
            1,
            task,
            sampler,
            decision_period,
            window,
            reward,
            suite_config,
            render_mode,
            fields,
            observation,
            nominal_noise,
        )
        self.observation_space = self._observation_space()
        self.action_space = spaces.Discrete(1 + len(FAULT_CLASSES))
        self._is_reset = False  # step() before reset() or after the end is refused

    @property
    def scenario(self) -> Scenario:
        """The scenario of the current episode."""
        return self._batch.scenarios[0]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        unknown = sorted(set(options) - {"scenario"})
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; allowed: scenario")
        scenario = options.get("scenario")
        if scenario is None:
            scenario = self._batch.sample(self.np_random)
        self._batch.start([0], [scenario])
        self._is_reset = True
        return self._batch.observations()[0], self._batch.info(0)

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        if not self._is_reset:
            raise gym.error.ResetNeeded("call reset() before step(), and again after the end")
        if isinstance(action, bool | np.bool_) or not self.action_space.contains(action):
            raise ValueError(  # True is no action (as in the vector env), though Discrete takes it
                f"action must be an integer in [0, {self.action_space.n}), got {action!r}"
            )
        result = self._batch.step(np.array([action]))
        info = self._batch.info(0, result.outcomes[0], result.non_finite[0], result.clipped[0])
        self._is_reset = not (result.terminated[0] or result.truncated[0])
        return (
            result.observations[0],
            float(result.rewards[0]),
            bool(result.terminated[0]),
            bool(result.truncated[0]),
            info,
        )

    def render(self) -> np.ndarray | None:
        """The current frame as ``(H, W, 3)`` uint8 with ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self._frame(0)
