"""Gymnasium environments: ``RoverFDIR-v0`` and its natively batched vector env.

Importing :mod:`rover_fdir_env` registers the id, so ``gymnasium.make("RoverFDIR-v0")`` and
``gymnasium.make_vec("RoverFDIR-v0", num_envs=N, vectorization_mode="vector_entry_point")``
work.  The stable-baselines3 adapter lives in :mod:`rover_fdir_env.envs.sb3` (imported on demand:
it pulls in torch).
"""

from gymnasium.envs.registration import register, registry

from ..observations import OBSERVATION_BOUND
from .rover_fdir import RoverFDIREnv
from .tasks import TASKS, DeclareReward, DiagnoseReward
from .vector import RoverFDIRVectorEnv

ENV_ID = "RoverFDIR-v0"

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="rover_fdir_env.envs.rover_fdir:RoverFDIREnv",
        vector_entry_point="rover_fdir_env.envs.vector:RoverFDIRVectorEnv",
    )

__all__ = [
    "ENV_ID",
    "OBSERVATION_BOUND",
    "TASKS",
    "DeclareReward",
    "DiagnoseReward",
    "RoverFDIREnv",
    "RoverFDIRVectorEnv",
]
