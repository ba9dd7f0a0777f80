"""A stable-baselines3 ``VecEnv`` over :class:`~rover_fdir_env.envs.vector.RoverFDIRVectorEnv`.

SB3 steps the whole batch in one call (no per-env Python loop, no subprocesses)::

    from stable_baselines3 import PPO
    from rover_fdir_env.envs.sb3 import RoverFDIRSB3VecEnv

    venv = RoverFDIRSB3VecEnv(num_envs=64, noise_level=0.0)
    PPO("MlpPolicy", venv).learn(100_000)

The vector env autoresets in the same step, which is SB3's convention: a finished sub-env's
``info`` holds ``terminal_observation`` and ``TimeLimit.truncated`` besides the ended episode's
own info (``fault_class``, ``outcome``, ...), and the returned observation starts the next one.
Attributes and methods are the batch's, shared by every sub-env.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

from .vector import RoverFDIRVectorEnv


class RoverFDIRSB3VecEnv(VecEnv):
    """SB3 view of a RoverFDIR vector env: pass one (``env=``) or its constructor kwargs."""

    def __init__(self, env: RoverFDIRVectorEnv | None = None, **kwargs: Any) -> None:
        if env is not None and kwargs:
            raise ValueError("pass either a RoverFDIRVectorEnv or its kwargs, not both")
        self.env = (
            env
            if env is not None
            else RoverFDIRVectorEnv(**{"autoreset_mode": AutoresetMode.SAME_STEP, **kwargs})
        )
        if self.env.autoreset_mode is not AutoresetMode.SAME_STEP:
            raise ValueError(
                "SB3's VecEnv resets in the same step: build the vector env with "
                "autoreset_mode=AutoresetMode.SAME_STEP"
            )
        self._actions = np.zeros(self.env.num_envs, dtype=np.int64)
        super().__init__(
            self.env.num_envs, self.env.single_observation_space, self.env.single_action_space
        )

    def reset(self) -> VecEnvObs:
        seeds = None if all(s is None for s in self._seeds) else self._seeds
        options = None
        if any(self._options):
            unknown = sorted({key for o in self._options for key in o} - {"scenario"})
            if unknown:  # as the env refuses them (this adapter would drop them)
                raise ValueError(f"unknown reset options {unknown}; allowed: scenario")
            options = {"scenarios": [o.get("scenario") for o in self._options]}
        observations, infos = self.env.reset(seed=seeds, options=options)
        self.reset_infos = _info_list(infos, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        observations, rewards, terminated, truncated, infos = self.env.step(self._actions)
        dones = terminated | truncated
        step_infos = _info_list(infos, self.num_envs)
        if dones.any():
            final_infos = _info_list(infos["final_info"], self.num_envs)
            for env in np.flatnonzero(dones):
                self.reset_infos[env] = step_infos[env]
                step_infos[env] = final_infos[env]
                step_infos[env]["terminal_observation"] = infos["final_obs"][env]
        for env, info in enumerate(step_infos):
            info["TimeLimit.truncated"] = bool(truncated[env] and not terminated[env])
        return observations, rewards.astype(np.float32), dones, step_infos

    def close(self) -> None:
        self.env.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self.env, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if len(self._get_indices(indices)) != self.num_envs:
            raise ValueError(f"{attr_name} is shared by every sub-env: set it for all of them")
        setattr(self.env, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs
    ) -> list[Any]:
        result = getattr(self.env, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._get_indices(indices))

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None
    ) -> list[bool]:
        return [False] * len(self._get_indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.env.render()
        return [None] * self.num_envs if frames is None else list(frames)


def _info_list(infos: dict[str, Any], n: int) -> list[dict[str, Any]]:
    """Gymnasium's dict of arrays as SB3's list of dicts (masked-out entries left out)."""
    listed: list[dict[str, Any]] = [{} for _ in range(n)]
    for key, values in infos.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        column = values.tolist()  # Python scalars, in one pass
        for env in np.flatnonzero(infos.get(f"_{key}", np.ones(n, dtype=bool))):
            listed[env][key] = column[env]
    return listed
