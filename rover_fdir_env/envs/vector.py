"""The natively batched RoverFDIR-v0 vector env: every sub-env in one RoverBatch / ResidualSuite.

``gymnasium.make_vec("RoverFDIR-v0", num_envs=N, vectorization_mode="vector_entry_point")``
builds it.  Sub-env ``i`` is the single :class:`~rover_fdir_env.envs.rover_fdir.RoverFDIREnv`
with its own ``np_random`` (``reset(seed=s)`` seeds sub-env ``i`` with ``s + i``, as
``SyncVectorEnv`` does), so N single envs under the same seeds give the same episodes, bit for
bit; one compiled kernel call advances all N rovers.

Autoreset (``autoreset_mode=``, Gymnasium's two modes, laid out exactly as ``SyncVectorEnv``
lays them out):

* ``AutoresetMode.NEXT_STEP`` (the default, Gymnasium's): the step that ends an episode returns
  its last observation and info; the next ``step()`` ignores that sub-env's action and returns
  the new episode's first observation, reward 0 and no end.  Gymnasium's vector wrappers
  (``NormalizeObservation``, ``RecordEpisodeStatistics``, ...) expect it.
* ``AutoresetMode.SAME_STEP``: the ended sub-env is reset within the same ``step()``: the
  observation and top-level info are the new episode's, and ``info["final_obs"]`` /
  ``info["final_info"]`` (masked by ``info["_final_obs"]``) hold the ended one's.  No step is
  spent on a reset; stable-baselines3's ``VecEnv`` convention maps onto it directly
  (:mod:`rover_fdir_env.envs.sb3`).

Reset options: ``scenario`` (one Scenario for every sub-env), ``scenarios`` (one per sub-env,
``None`` entries sampled), ``reset_mask`` (bool ``(N,)``: reset only those sub-envs).

``max_episode_steps`` truncates each episode after that many decision steps, as the
``TimeLimit`` wrapper that ``gymnasium.make(..., max_episode_steps=)`` puts around a single env
(``gymnasium.make_vec`` hands it to a vector entry point as a keyword, also from a registered
spec's ``max_episode_steps``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..fault_classes import FAULT_CLASSES
from ..noise_adaptation import NominalNoise
from ..observations import OBSERVATIONS
from ..plumbing import check_count
from ..residuals import SuiteConfig
from ..scenarios import SamplerConfig, Scenario
from .episodes import StepResult
from .rover_fdir import RENDER_MODES, EpisodeBatchView
from .tasks import TASKS, DeclareReward, DiagnoseReward


class RoverFDIRVectorEnv(EpisodeBatchView, VectorEnv):
    """``num_envs`` RoverFDIR-v0 episodes stepped as one batch (see the module docstring)."""

    metadata = {
        "render_modes": list(RENDER_MODES),
        "render_fps": 10,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        task: str = TASKS[0],
        sampler: SamplerConfig | Mapping[str, Any] | None = None,
        decision_period: float = 0.1,
        window: int = 1,
        reward: DiagnoseReward | DeclareReward | Mapping[str, Any] | None = None,
        suite_config: SuiteConfig | None = None,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        observation: str = OBSERVATIONS[0],
        nominal_noise: NominalNoise | None = None,
        max_episode_steps: int | None = None,
        **fields: Any,
    ) -> None:
        if max_episode_steps is not None:
            check_count("max_episode_steps", max_episode_steps)
        self.max_episode_steps = max_episode_steps
        modes = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)
        if autoreset_mode not in modes and autoreset_mode not in [m.value for m in modes]:
            raise ValueError(
                f"autoreset_mode must be one of {', '.join(m.value for m in modes)}, "
                f"got {autoreset_mode!r}"
            )
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self._build_batch(
            num_envs,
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
        self.metadata["autoreset_mode"] = self.autoreset_mode
        self._pending_reset = np.zeros(self._batch.n_envs, dtype=bool)  # NEXT_STEP
        self._final_frames: dict[int, np.ndarray] = {}  # the ended episodes' last frames
        self._elapsed_steps = np.zeros(self._batch.n_envs, dtype=np.int64)  # since each start
        self.num_envs = self._batch.n_envs
        self.single_observation_space = self._observation_space()
        self.single_action_space = spaces.Discrete(1 + len(FAULT_CLASSES))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs

    @property
    def scenarios(self) -> list[Scenario]:
        """The scenario each sub-env runs: under ``NEXT_STEP``, where an episode has just
        ended, the next one's (drawn when it ended, as ``SyncVectorEnv`` draws it then)."""
        return self._batch.scenarios

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        n = self.num_envs
        options = dict(options or {})
        unknown = sorted(set(options) - {"scenario", "scenarios", "reset_mask"})
        if unknown:
            raise ValueError(
                f"unknown reset options {unknown}; allowed: scenario, scenarios, reset_mask"
            )
        mask = np.asarray(options.get("reset_mask", np.ones(n, dtype=bool)))
        if mask.shape != (n,) or mask.dtype != np.bool_ or not mask.any():
            raise ValueError(f"reset_mask must be a bool array of shape ({n},) with a True entry")
        never = [env for env in range(n) if self._rngs[env] is None and not mask[env]]
        if never:
            raise ValueError(
                f"reset_mask must include every sub-env not reset yet; sub-envs {never} are not"
            )
        seeds = _seed_list(seed, n)
        forced = _forced_scenarios(options, n)
        envs = np.flatnonzero(mask)
        for env in envs:
            if seeds[env] is not None or self._rngs[env] is None:
                self._rngs[env], _ = seeding.np_random(seeds[env])
        scenarios = [
            forced[env] if forced[env] is not None else self._batch.sample(self._rngs[env])
            for env in envs
        ]
        self._start(envs, scenarios)
        self._pending_reset[envs] = False
        return self._batch.observations(), _masked(self._batch.infos(np.arange(n)), mask)

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._rngs[0] is None:  # reset() starts every sub-env the first time
            raise gym.error.ResetNeeded("call reset() before step()")
        actions = np.asarray(actions)
        integral = actions.dtype.kind in "iu"  # 1.7 or True is no action (the single env agrees)
        if (
            not integral
            or actions.shape != (self.num_envs,)
            or not self.action_space.contains(actions.astype(self.action_space.dtype))
        ):
            raise ValueError(
                f"actions must be {self.num_envs} integers in [0, {self.single_action_space.n}), "
                f"got {actions!r}"
            )
        if self.autoreset_mode is AutoresetMode.SAME_STEP:
            return self._step_same_step(actions)
        return self._step_next_step(actions)

    def _start(self, envs: np.ndarray, scenarios: Sequence[Scenario]) -> None:
        self._batch.start(envs, scenarios)
        self._elapsed_steps[envs] = 0

    def _batch_step(self, actions: np.ndarray) -> StepResult:
        """The batch's step, with the episodes at ``max_episode_steps`` truncated (counted and
        flagged as ``TimeLimit`` does: every step, also one that terminates)."""
        result = self._batch.step(actions)
        self._elapsed_steps += 1
        if self.max_episode_steps is not None:
            result.truncated = result.truncated | (self._elapsed_steps >= self.max_episode_steps)
        return result

    def _step_same_step(self, actions: np.ndarray):
        result = self._batch_step(actions)
        everyone = np.arange(self.num_envs)
        done = result.terminated | result.truncated
        infos: dict[str, Any] = {}
        if done.any():
            final_info = self._batch.infos(
                everyone, result.outcomes, result.non_finite, result.clipped
            )
            ended = np.flatnonzero(done)
            self._start(ended, [self._batch.sample(self._rngs[env]) for env in ended])
            final_obs = np.full(self.num_envs, None, dtype=object)
            for env in ended:
                final_obs[env] = result.observations[env]
            infos = {
                "final_obs": final_obs,
                "_final_obs": done.copy(),
                "final_info": _masked(final_info, done),
                "_final_info": done.copy(),
            }
        outcomes = np.where(done, 0, result.outcomes)
        infos.update(
            _masked(
                self._batch.infos(
                    everyone,
                    outcomes,
                    np.where(done, 0, result.non_finite),
                    np.where(done, 0, result.clipped),
                ),
                np.ones(self.num_envs, dtype=bool),
            )
        )
        observations = self._batch.observations() if done.any() else result.observations
        return observations, result.rewards, result.terminated, result.truncated, infos

    def _step_next_step(self, actions: np.ndarray):
        """Rows that ended on the previous step restart now; their action is ignored.  Their new
        episode was drawn when the old one ended (the draw order of ``SyncVectorEnv``'s resets),
        so the batch step moves them off its start and they are started again, bit-exact."""
        pending = self._pending_reset
        result = self._batch_step(np.where(pending, 0, actions))
        if pending.any():
            rows = np.flatnonzero(pending)
            self._start(rows, [self._batch.scenarios[row] for row in rows])
        observations = result.observations.copy()
        observations[pending] = self._batch.observations(pending)
        rewards = np.where(pending, 0.0, result.rewards)
        terminated = result.terminated & ~pending
        truncated = result.truncated & ~pending
        infos = self._batch.infos(
            np.arange(self.num_envs),
            np.where(pending, 0, result.outcomes),
            np.where(pending, 0, result.non_finite),
            np.where(pending, 0, result.clipped),
        )
        done = terminated | truncated
        if done.any():
            ended = np.flatnonzero(done)
            if self.render_mode is not None:  # render() until the restart shows the end
                self._final_frames = {env: self._frame(env) for env in ended}
            self._start(ended, [self._batch.sample(self._rngs[env]) for env in ended])
        self._pending_reset = done
        return (
            observations,
            rewards,
            terminated,
            truncated,
            _masked(infos, np.ones(self.num_envs, dtype=bool)),
        )

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One ``(H, W, 3)`` uint8 frame per sub-env with ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            return None
        return tuple(
            self._final_frames[env] if self._pending_reset[env] else self._frame(env)
            for env in range(self.num_envs)
        )


def _seed_list(seed: int | Sequence[int | None] | None, n: int) -> list[int | None]:
    if seed is None:
        return [None] * n
    if isinstance(seed, int | np.integer):
        return [int(seed) + i for i in range(n)]
    seeds = list(seed)
    if len(seeds) != n:
        raise ValueError(f"a list of seeds needs one per sub-env ({n}), got {len(seeds)}")
    return seeds


def _forced_scenarios(options: Mapping[str, Any], n: int) -> list[Scenario | None]:
    if "scenario" in options and "scenarios" in options:
        raise ValueError("give reset option 'scenario' (all sub-envs) or 'scenarios', not both")
    if "scenario" in options:
        return [options["scenario"]] * n
    scenarios = list(options.get("scenarios", [None] * n))
    if len(scenarios) != n:
        raise ValueError(f"reset option 'scenarios' needs one entry per sub-env ({n})")
    return scenarios


def _masked(values: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """Vector-info layout: each key's array (defaults where ``mask`` is False) and its ``_key``."""
    infos: dict[str, np.ndarray] = {}
    for key, array in values.items():
        if not mask.all():
            default = None if array.dtype == object else 0
            array = np.where(mask, array, default).astype(array.dtype)
        infos[key] = array
        infos[f"_{key}"] = mask.copy()
    return infos
