"""The whole state of an SB3 training run on RoverFDIR-v0, kept at each checkpoint to resume it.

:func:`training.reinforcement.train_policy` with an output folder writes ``training-state.pt``
there at every checkpoint; the same call again after an interrupt goes on from the last one, to
the same policy bit for bit as a run never interrupted.  The state holds everything the rest of
the run reads:

* the algorithm: the policy's tensors (DQN's target network among them) and the optimiser's,
  the counters SB3 keeps (timesteps, episodes, updates, DQN's target-update calls and
  exploration rate, the remaining progress its schedules read), the last observation and
  episode starts, RecurrentPPO's LSTM states, and DQN's replay buffer;
* the wrappers: ``VecNormalize``'s running statistics and last raw observation, ``VecMonitor``'s
  returns and lengths of the episodes under way;
* the env batch mid-episode: every rover's and suite's state, the sampler's and each sub-env's
  random generator and the episode records;
* the random generators SB3 draws from: torch's, numpy's global one (DQN's epsilon and replay
  samples, PPO's minibatches), Python's and the action space's (DQN's random actions).

Checkpoints fall at the start of a rollout (SB3's ``on_rollout_start``): PPO's rollout buffer is
empty there and the last update done, so no half-collected rollout needs keeping.  DQN's replay
buffer (2.8 GB for ``training.presets.FROM_REWARD``) is not written whole each time: each
checkpoint writes the rows added since the last one to
``training-state/replay-<fingerprint>-<steps>-<row>.npz`` (numpy arrays, read with
``allow_pickle=False``; of the next observations only those that end an episode), and a chunk
all of whose rows later chunks overwrote is deleted, so the run writes each transition once.
A finished run's state keeps no replay buffer and its chunks are deleted: the folder keeps only
what the policy needs.

Reading the file runs no code but the project's: ``torch.load(weights_only=True)`` builds
only tensors, plain containers and the globals allowed here, the project's own classes (looked
up among the modules already imported, never imported on the file's word; their constructors
and checks run on the file's arguments, as they do on a config read from a file) and numpy's
arrays, dtypes, scalars and random generators and gymnasium's spaces.  A file naming any other
global is not read, nor one that fails to build or lacks what a state holds, nor one whose replay
chunks cannot be read whole into the model's buffer (checked before anything is restored), nor a
state another training wrote (its :func:`fingerprint`: config, sampler, reward, noise reference,
demonstrations and this layout's version; chunk names carry it too): training then starts
afresh and overwrites it.  CUDA's random generators are not kept: on a GPU a resumed run is a
continuation, not a bit-for-bit replay, as GPU kernels do not promise one anyway.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import random
import re
import sys
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.vec_env import VecNormalize

from rover_fdir_env.plumbing import atomic_path, reason

log = logging.getLogger(__name__)

STATE_FILE = "training-state.pt"
REPLAY_FOLDER = "training-state"
STATE_VERSION = 1  # in the fingerprint: a state of another layout is not read
CHUNK_TAG = 16  # hex digits of the fingerprint in a chunk's name: no training reads another's

# Globals outside the project that an env batch pickles to (numpy's arrays and generators,
# gymnasium's spaces); every class of ``rover_fdir_env`` is allowed besides (_allowed).
OUTSIDE_GLOBALS = (
    "builtins.bytes",
    "numpy.ndarray",
    "numpy.dtype",
    "numpy._core.multiarray._reconstruct",
    "numpy._core.multiarray.scalar",
    "numpy.random._pickle.__generator_ctor",
    "numpy.random._pickle.__bit_generator_ctor",
    "numpy.random._pcg64.PCG64",
    "numpy.random.bit_generator.SeedSequence",
    "numpy.random.bit_generator.__pyx_unpickle_SeedSequence",
    "gymnasium.spaces.box.Box",
    "gymnasium.spaces.discrete.Discrete",
    "gymnasium.spaces.multi_discrete.MultiDiscrete",
    "gymnasium.vector.vector_env.AutoresetMode",
)
# Types of the objects such globals return, which unpickling then fills in (its BUILD step).
BUILT_TYPES = [np.random.Generator, *(getattr(np.dtypes, name) for name in np.dtypes.__all__)]
# SB3's counters an algorithm has (those it lacks are skipped), and its arrays of the last step.
COUNTERS = (
    "num_timesteps",
    "_episode_num",
    "_n_updates",
    "_current_progress_remaining",
    "_n_calls",  # DQN: steps towards the next target-network update
    "exploration_rate",  # DQN
)
LAST_STEP = ("_last_obs", "_last_episode_starts", "_last_original_obs")
# What every state holds (write_state).
STATE_KEYS = (
    "fingerprint",
    "next_save",
    "episode_rewards",
    "replay",
    "finished",
    "counters",
    "last_step",
    "episode_info",
    "lstm",
    "policy",
    "optimiser",
    "normaliser",
    "monitor",
    "env",
    "random",
)
# What the SB3 view of the env keeps besides its spaces (which the model shares).
ENV_ATTRIBUTES = ("env", "_actions", "reset_infos", "_seeds", "_options")
# A replay chunk's arrays; of the next observations only those that end an episode: every other
# is the next row's observation (_restore_replay).
REPLAY_ARRAYS = ("observations", "actions", "rewards", "dones", "timeouts")


def fingerprint(*records: Any, arrays: tuple[np.ndarray, ...] = ()) -> str:
    """What makes two trainings the same: JSON-ready ``records`` (config, sampler, reward,
    noise reference) and the bytes of ``arrays`` (the demonstrations)."""
    digest = hashlib.sha256(json.dumps([STATE_VERSION, records], sort_keys=True).encode())
    for array in arrays:
        digest.update(json.dumps([array.dtype.str, list(array.shape)]).encode())
        digest.update(np.ascontiguousarray(array).data)
    return digest.hexdigest()


def _wrappers(venv: VecNormalize):
    """The ``VecMonitor`` under ``venv`` and the RoverFDIR SB3 env under that."""
    monitor = venv.venv
    return monitor, monitor.venv


def write_state(out: Path, model, venv: VecNormalize, state: dict, finished: bool) -> None:
    """Write the run's state to ``out/training-state.pt`` atomically (module docstring).

    ``state`` is the caller's own record (``fingerprint``, the episode returns so far); it is
    written with the rest and its ``replay`` entry, the replay chunks on disk, is kept up to date
    here."""
    monitor, base = _wrappers(venv)
    buffer = getattr(model, "replay_buffer", None)
    replay = [] if buffer is None or finished else _write_replay(out, model, state)
    record = dict(state, replay=replay, finished=finished)
    record["counters"] = {name: getattr(model, name) for name in COUNTERS if hasattr(model, name)}
    record["last_step"] = {name: getattr(model, name, None) for name in LAST_STEP}
    record["episode_info"] = [list(model.ep_info_buffer), list(model.ep_success_buffer)]
    lstm = getattr(model, "_last_lstm_states", None)
    record["lstm"] = None if lstm is None else [list(lstm.pi), list(lstm.vf)]
    record["policy"] = model.policy.state_dict()
    record["optimiser"] = model.policy.optimizer.state_dict()
    record["normaliser"] = {
        "obs": [venv.obs_rms.mean, venv.obs_rms.var, venv.obs_rms.count],
        "return": [venv.ret_rms.mean, venv.ret_rms.var, venv.ret_rms.count],
        "returns": venv.returns,
        "old_obs": venv.old_obs,
        "old_reward": venv.old_reward,
    }
    record["monitor"] = [monitor.episode_returns, monitor.episode_lengths, monitor.episode_count]
    record["env"] = {name: getattr(base, name) for name in ENV_ATTRIBUTES}
    record["random"] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),  # noqa: NPY002 (SB3 draws from the legacy one)
        "python": random.getstate(),
        "action_space": model.action_space.np_random.bit_generator.state,
    }
    with atomic_path(out / STATE_FILE) as temporary, open(temporary, "wb") as file:
        torch.save(record, file)
    kept = {name for name, _, _ in replay}
    folder = out / REPLAY_FOLDER
    # Only after the state: chunks it no longer reads (superseded, the run's end, another
    # training's) and what a killed write left under a temporary name.
    leftovers = [*folder.glob("replay-*.npz"), *folder.glob(".replay-*.tmp")]
    for path in [*leftovers, *out.glob(f".{STATE_FILE}.*.tmp")]:
        if path.name not in kept:
            path.unlink(missing_ok=True)
    if finished and folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()  # the run's end left no chunk: no empty folder either
    state["replay"] = replay


def _write_replay(out: Path, model, state: dict) -> list[tuple[str, int, int]]:
    """Write the replay rows added since the last checkpoint (one chunk, two where they wrap
    round the ring), and return the chunks the buffer's rows now come from: ``(file name,
    first row, rows)``, oldest first."""
    buffer = model.replay_buffer
    chunks = list(state.get("replay", []))
    steps = model.num_timesteps // buffer.n_envs  # one buffer row per step of the vector env
    new = min(steps - state.get("replay_steps", 0), buffer.buffer_size)
    first = (buffer.pos - new) % buffer.buffer_size
    # One chunk per stretch of the ring the new rows fill (two where they wrap round), each
    # written from a view of the buffer: a copy of the rows would cost as much as the write.
    stretches = [(first, min(first + new, buffer.buffer_size))]
    if first + new > buffer.buffer_size:
        stretches.append((0, first + new - buffer.buffer_size))
    for start, stop in stretches if new > 0 else ():
        name = f"replay-{state['fingerprint'][:CHUNK_TAG]}-{model.num_timesteps}-{start}.npz"
        arrays = {key: getattr(buffer, key)[start:stop] for key in REPLAY_ARRAYS}
        ended = buffer.dones[start:stop] != 0
        arrays["final_observations"] = buffer.next_observations[start:stop][ended]
        with atomic_path(out / REPLAY_FOLDER / name) as temporary, open(temporary, "wb") as file:
            np.savez(file, **arrays)
        chunks.append((name, int(start), int(stop - start)))
    state["replay_steps"] = steps
    # Keep the newest chunks that together cover the buffer: older rows are all overwritten.
    kept, covered = [], 0
    for chunk in reversed(chunks):
        if covered >= buffer.buffer_size:
            break
        kept.insert(0, chunk)
        covered += chunk[2]
    return kept


def read_state(out: Path, expected: str) -> dict | None:
    """The state in ``out`` if it is this training's (fingerprint ``expected``) and holds only
    allowed globals; else None (training starts afresh)."""
    path = out / STATE_FILE
    if not path.exists():
        return None
    try:
        # Any error: reading builds the file's objects (the allowed classes' constructors check
        # their arguments), so a damaged or foreign file fails in many ways.
        state = load_state(path)
    except Exception as error:  # noqa: BLE001
        log.warning(f"{path} not resumed, training starts afresh ({reason(error)})")
        return None
    if not isinstance(state, dict) or state.get("fingerprint") != expected:
        log.info(f"{path} belongs to another training: training starts afresh")
        return None
    problem = _structure_problem(state, out)
    if problem:
        log.warning(f"{path} not resumed, training starts afresh ({problem})")
        return None
    return state


def _structure_problem(state: dict, out: Path) -> str | None:
    """What is wrong with a state of the right fingerprint, or None."""
    missing = [key for key in STATE_KEYS if key not in state]
    if missing:
        return f"it lacks {', '.join(missing)}"
    chunk = re.compile(rf"replay-{state['fingerprint'][:CHUNK_TAG]}-\d+-\d+\.npz")
    for entry in state["replay"]:
        if not (isinstance(entry, tuple | list) and len(entry) == 3):
            return f"its replay entry {entry!r} is not (name, first row, rows)"
        if not (isinstance(entry[0], str) and chunk.fullmatch(entry[0])):
            return f"its replay chunk name {entry[0]!r} is not one of this training's"
        if not (out / REPLAY_FOLDER / entry[0]).is_file():
            return f"its replay chunk {entry[0]} is gone"
    return None


def load_state(path: Path) -> Any:
    """What a state file holds, read with torch's weights-only unpickler and the globals
    allowed here (a ValueError names the others it refers to)."""
    allowed = _allowed(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    with torch.serialization.safe_globals(allowed):
        return torch.load(path, weights_only=True)


def _allowed(names: list[str]) -> list[Any]:
    """The objects of the globals ``names`` a state file refers to, if each is allowed (module
    docstring); a ValueError names those that are not."""
    objects, refused = [], []
    for name in sorted(names):
        module_name, _, attribute = name.rpartition(".")
        project = module_name.split(".")[0] == "rover_fdir_env"
        if name not in OUTSIDE_GLOBALS and not project:
            refused.append(name)
            continue
        # The project's modules only as already imported (the env that was just built imported
        # every one its state needs): importing one a file names could run it (``__main__``).
        module = sys.modules.get(module_name) if project else importlib.import_module(module_name)
        value = getattr(module, attribute, None)
        if project and not (isinstance(value, type) and value.__module__ == module_name):
            refused.append(name)  # one of the project's functions, not its plain data
            continue
        objects.append(value)
    if refused:
        raise ValueError(f"it refers to {', '.join(refused)}, which no training state holds")
    return objects + BUILT_TYPES


class ReplayUnusable(ValueError):
    """A state's replay chunks cannot fill the model's buffer (damaged, foreign or missing
    arrays); nothing of the model has been changed yet."""


def restore_state(out: Path, state: dict, model, venv: VecNormalize) -> None:
    """Put the run of ``state`` back into a freshly built ``model`` and its ``venv``.

    The replay chunks are read and checked first: a :class:`ReplayUnusable` leaves the model
    as it was built, so training can start afresh."""
    if state["replay"]:
        problem = _replay_problem(out, state, model.replay_buffer)
        if problem:
            raise ReplayUnusable(problem)
    monitor, base = _wrappers(venv)
    for name in COUNTERS:
        if hasattr(model, name):
            setattr(model, name, state["counters"][name])
    for name in LAST_STEP:
        setattr(model, name, state["last_step"][name])
    info, success = state["episode_info"]
    model.ep_info_buffer = deque(info, maxlen=model._stats_window_size)
    model.ep_success_buffer = deque(success, maxlen=model._stats_window_size)
    if state["lstm"] is not None:
        pi, vf = state["lstm"]
        model._last_lstm_states = type(model._last_lstm_states)(tuple(pi), tuple(vf))
    model.policy.load_state_dict(state["policy"])
    model.policy.optimizer.load_state_dict(state["optimiser"])
    normaliser = state["normaliser"]
    venv.obs_rms.mean, venv.obs_rms.var, venv.obs_rms.count = normaliser["obs"]
    venv.ret_rms.mean, venv.ret_rms.var, venv.ret_rms.count = normaliser["return"]
    venv.returns, venv.old_obs = normaliser["returns"], normaliser["old_obs"]
    venv.old_reward = normaliser["old_reward"]
    monitor.episode_returns, monitor.episode_lengths, monitor.episode_count = state["monitor"]
    for name in ENV_ATTRIBUTES:
        setattr(base, name, state["env"][name])
    generators = state["random"]
    torch.set_rng_state(generators["torch"])
    np.random.set_state(generators["numpy"])  # noqa: NPY002
    random.setstate(generators["python"])
    model.action_space.np_random.bit_generator.state = generators["action_space"]
    if state["replay"]:
        _restore_replay(out, state, model.replay_buffer, model._last_original_obs)


def _replay_problem(out: Path, state: dict, buffer) -> str | None:
    """Why the state's replay chunks cannot fill ``buffer``, or None.  Each chunk is read whole
    (a truncated or altered file fails here) and each array's shape and dtype checked against
    the rows it fills.  The arrays are then dropped and read again as they fill the buffer:
    keeping them would hold the replay (2.8 GB for ``FROM_REWARD``) twice in memory, and a
    resume is rare enough for the second read."""
    for name, first, rows in state["replay"]:
        path = out / REPLAY_FOLDER / name
        if not (isinstance(first, int) and isinstance(rows, int) and first >= 0):
            return f"its replay entry for {name} has no row range"
        if first + rows > buffer.buffer_size:
            return f"its replay chunk {name} ends beyond the replay buffer"
        try:
            with np.load(path, allow_pickle=False) as chunk:
                arrays = {key: chunk[key] for key in (*REPLAY_ARRAYS, "final_observations")}
        except Exception as error:  # noqa: BLE001  (a damaged zip fails in many ways)
            return f"its replay chunk {name} cannot be read ({reason(error)})"
        for key in REPLAY_ARRAYS:
            target = getattr(buffer, key)
            if arrays[key].shape != (rows, *target.shape[1:]) or arrays[key].dtype != target.dtype:
                return f"its replay chunk {name} holds {key} of another shape or type"
        ends = int(np.count_nonzero(arrays["dones"]))
        observation = buffer.next_observations
        if arrays["final_observations"].shape != (ends, *observation.shape[2:]):
            return f"its replay chunk {name} holds final_observations of another shape"
    return None


def _restore_replay(out: Path, state: dict, buffer, last_observation: np.ndarray) -> None:
    """Fill ``buffer`` from the state's replay chunks (oldest first, later rows overwriting).

    SB3 stores each transition's next observation beside its observation; every one but those
    that end an episode (the terminal observation, unnormalised) is the observation of the
    buffer's next row, or, for the newest row, the model's last observation."""
    final: list[tuple[int, np.ndarray, np.ndarray]] = []
    for name, first, rows in state["replay"]:
        with np.load(out / REPLAY_FOLDER / name, allow_pickle=False) as chunk:
            for key in REPLAY_ARRAYS:
                getattr(buffer, key)[first : first + rows] = chunk[key]
            final.append((first, chunk["dones"] != 0, chunk["final_observations"]))
    steps = state["replay_steps"]
    size = buffer.buffer_size
    buffer.pos, buffer.full = steps % size, steps >= size
    written = size if buffer.full else buffer.pos
    buffer.next_observations[: written - 1] = buffer.observations[1:written]
    if buffer.full:
        buffer.next_observations[size - 1] = buffer.observations[0]
    buffer.next_observations[(buffer.pos - 1) % size] = last_observation
    placed = np.zeros(size, dtype=bool)  # rows a newer chunk has set (newest chunk first)
    for first, ended, observations in reversed(final):
        rows = slice(first, first + len(ended))
        fresh = ended & ~placed[rows, None]  # this chunk's ends on rows no newer chunk holds
        buffer.next_observations[rows][fresh] = observations[fresh[ended]]
        placed[rows] = True
