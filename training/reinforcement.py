"""Train stable-baselines3 policies on RoverFDIR-v0 through the natively batched env.

The default task is ``diagnose`` (:mod:`rover_fdir_env.envs.tasks`): the action at every step is
the current diagnosis and each step pays for its own outcome, so a policy learns isolation
**from the env's reward alone**, and with ``gamma = 0`` (the task's exact discount,
``RECOMMENDED_GAMMA``) it is a contextual bandit with no value to bootstrap.  There DQN is the
learner that works (``training.presets.FROM_REWARD``, the benchmark's ``rl_from_reward``, and
what ``train-rl`` trains on this task unless told otherwise): it regresses every action's
expected reward from a replay buffer, each action tried at least ``exploration_final_eps / 21``
of the time, where PPO sees a class's reward only while its own policy still names that class
(the preset's docstring has both learning curves).  An MLP policy has no memory, so the preset
observes the residuals' causal window features (``RLConfig.observation = "features"``,
:mod:`rover_fdir_env.residual_features`) rather than one step's residuals.  The greedy policy
is then an isolator: the benchmark scores ``1 - P(no fault)`` and the most probable class at
each step, as for a supervised classifier.

``task="declare"`` is the one-shot speed/accuracy game.  An untrained policy that picks among 21
actions uniformly declares at the first step of nearly every episode, so it would never see a
fault; its policy starts with a prior of watching: the logit of action 0 is raised by
``wait_logit`` (8 by default for ``declare``: P(wait) about 0.99 per step, so a first declaration
lands anywhere in a 30 s episode), and learning moves it from there.

Given *demonstrations* (a training dataset, whose rows are the env's residuals at the decision
period, observed as the env observes them: :func:`classifiers.policies.policy_observations`)
a ``diagnose`` policy is first cloned from their labels (the per-step diagnosis: no fault
before the onset and on fault-free runs, the fault's class after it) by maximum likelihood; PPO
then fine-tunes it on the env with small steps (``training.presets.FINE_TUNING``).
Observations are normalised by SB3's ``VecNormalize`` (residuals span many orders of magnitude);
its statistics travel with the checkpoint.  ``VecMonitor`` records each episode's return and
length (``rollout/ep_rew_mean`` in TensorBoard).  Checkpoints hold only the policy's tensors and
plain values (``policy.pt``, loaded with ``weights_only=True``) beside a JSON config, so loading
one never unpickles code; ``policy.zip`` beside them is SB3's own format for SB3 users
(``PPO.load``), which this package never loads.  With an output folder each checkpoint also
writes the whole training state, and an interrupted run called again resumes from it to the same
policy bit for bit (:mod:`training.rl_state`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import pickle
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
from tqdm import tqdm

from classifiers.policies import (
    ALGORITHMS,
    RECURRENT,
    ObservationNormaliser,
    PolicyIsolator,
    algorithm_class,
    policy_kind,
    policy_observations,
)
from rover_fdir_env.envs.episodes import MAX_ENVS
from rover_fdir_env.envs.sb3 import RoverFDIRSB3VecEnv
from rover_fdir_env.envs.tasks import (
    RECOMMENDED_GAMMA,
    REWARDS,
    TASKS,
    DeclareReward,
    DiagnoseReward,
    check_task,
)
from rover_fdir_env.jit import num_threads
from rover_fdir_env.noise_adaptation import NominalNoise
from rover_fdir_env.observations import OBSERVATIONS
from rover_fdir_env.plumbing import (
    atomic_path,
    is_finite_number,
    json_ready,
    reason,
    replace_checked,
    write_text,
)
from rover_fdir_env.scenarios import SamplerConfig
from rover_fdir_env.timing import steps_in
from training.datasets import EpisodeArrays
from training.rl_state import (
    STATE_FILE,
    ReplayUnusable,
    fingerprint,
    read_state,
    restore_state,
    write_state,
)

log = logging.getLogger(__name__)

OBSERVATION_CLIP = 10.0
RESUMED = ("next_save", "episode_rewards", "replay", "replay_steps")  # the checkpoints' record


CLONE_CHUNK = 128
"""Demonstration episodes behaviour cloning observes at a time (:func:`_clone`)."""


@dataclass(frozen=True)
class RLConfig:
    """Hyper-parameters of RL training (SB3 names where they exist)."""

    algorithm: str = "ppo"
    task: str = TASKS[0]  # "diagnose" or "declare" (rover_fdir_env.envs.tasks)
    total_timesteps: int = 100_000
    num_envs: int = 32
    decision_period: float = 0.1  # s
    window: int = 1  # decision steps the policy observes, stacked (the env's ``window``)
    observation: str = OBSERVATIONS[0]  # the env's ``observation``: "residuals" or "features"
    learning_rate: float = 3e-4
    n_steps: int = 128  # PPO rollout length per env
    batch_size: int = 256
    n_epochs: int = 5
    gamma: float | None = None  # None: the task's RECOMMENDED_GAMMA (diagnose 0, declare 0.99)
    ent_coef: float = 0.01
    clip_range: float = 0.2  # PPO
    buffer_size: int = 500_000  # DQN: transitions kept for replay
    gradient_steps: int = 4  # DQN: gradient steps per step of the vector env
    exploration_fraction: float = 0.2  # DQN: share of training over which epsilon falls
    exploration_final_eps: float = 0.05  # DQN: share of random actions from then on
    demonstration_epochs: int = 8  # behaviour-cloning passes over the demonstrations
    demonstration_learning_rate: float = 1e-3
    demonstration_stride: int = 1  # behaviour cloning learns every k-th decision step (memory)
    net_arch: tuple[int, ...] = (128, 128)
    wait_logit: float | None = None  # initial log-odds bonus of action 0 (PPO); None: task's
    checkpoint_every: int = 50_000  # timesteps
    seed: int = 0
    device: str = "cpu"  # torch device of the policy ("cpu", "cuda", "auto")

    def __post_init__(self) -> None:
        check_task(self.task)
        if self.observation not in OBSERVATIONS:
            raise ValueError(
                f"RLConfig.observation must be one of {', '.join(OBSERVATIONS)}; "
                f"got {self.observation!r}"
            )
        if self.observation == "features" and self.window != 1:
            raise ValueError(
                f"RLConfig.window must be 1 with observation 'features', got {self.window!r}"
            )
        if self.algorithm not in ALGORITHMS:
            raise ValueError(
                f"RLConfig.algorithm must be one of {', '.join(ALGORITHMS)}; got {self.algorithm!r}"
            )
        for name in (
            "total_timesteps",
            "num_envs",
            "window",
            "n_steps",
            "batch_size",
            "n_epochs",
            "checkpoint_every",
            "demonstration_epochs",
            "demonstration_stride",
            "buffer_size",
            "gradient_steps",
        ):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"RLConfig.{name} must be an integer >= 1, got {value!r}")
        if self.num_envs > MAX_ENVS:  # the env batch's bound, checked before anything runs
            raise ValueError(
                f"RLConfig.num_envs must be at most {MAX_ENVS:,} (one env batch), "
                f"got {self.num_envs!r}"
            )
        for name in ("learning_rate", "ent_coef", "wait_logit", "demonstration_learning_rate"):
            value = getattr(self, name)
            if name == "wait_logit" and value is None:
                continue
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"RLConfig.{name} must be finite and >= 0, got {value!r}")
        for name in ("exploration_fraction", "exploration_final_eps"):
            value = getattr(self, name)
            if not is_finite_number(value) or not 0 <= value <= 1:
                raise ValueError(f"RLConfig.{name} must be in [0, 1], got {value!r}")
        if not 0.0 < self.clip_range <= 1.0:
            raise ValueError(f"RLConfig.clip_range must be in (0, 1], got {self.clip_range!r}")
        if self.gamma is not None and not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"RLConfig.gamma must be in [0, 1] or None, got {self.gamma!r}")
        if not isinstance(self.device, str) or not (
            self.device in ("cpu", "cuda", "auto") or re.fullmatch(r"cuda:\d+", self.device)
        ):
            raise ValueError(
                f"RLConfig.device must be cpu, cuda, cuda:N or auto, got {self.device!r}"
            )
        if not math.isfinite(self.decision_period) or self.decision_period <= 0:
            raise ValueError(
                f"RLConfig.decision_period must be > 0 s, got {self.decision_period!r}"
            )
        steps_in(self.decision_period, what="RLConfig.decision_period")  # whole kernel steps
        layers = self.net_arch
        if not isinstance(layers, tuple | list) or not all(
            isinstance(n, int | np.integer) and not isinstance(n, bool) and n >= 1 for n in layers
        ):
            raise ValueError(
                f"RLConfig.net_arch must be a list of layer widths (integers >= 1), got {layers!r}"
            )
        object.__setattr__(self, "net_arch", tuple(int(n) for n in layers))

    @property
    def discount(self) -> float:
        """``gamma``, or the task's recommended discount."""
        return RECOMMENDED_GAMMA[self.task] if self.gamma is None else float(self.gamma)

    @property
    def wait_prior(self) -> float:
        """``wait_logit``, or the task's default (8 for declare, 0 for diagnose)."""
        if self.wait_logit is not None:
            return float(self.wait_logit)
        return 8.0 if self.task == "declare" else 0.0

    def isolator(
        self,
        model,
        normaliser: ObservationNormaliser,
        nominal_noise: NominalNoise | None = None,
    ) -> PolicyIsolator:
        """The offline replay of a policy trained with these settings."""
        return PolicyIsolator(
            model, normaliser, self.window, self.observation, self.decision_period, nominal_noise
        )

    def reward(self, values: DiagnoseReward | DeclareReward | None = None):
        """``values``, or the task's default reward; a reward of the other task is refused."""
        reward = REWARDS[self.task]() if values is None else values
        if not isinstance(reward, REWARDS[self.task]):
            raise ValueError(
                f"RLConfig.task {self.task!r} takes a {REWARDS[self.task].__name__}, "
                f"got {type(reward).__name__}"
            )
        return reward

    def check_episodes(self, sampler: SamplerConfig) -> None:
        """Refuse, before any work, episodes the env cannot cut into decision periods."""
        steps = steps_in(sampler.duration)
        if steps % steps_in(self.decision_period):
            raise ValueError(
                f"SamplerConfig.duration {sampler.duration} s is not a whole number of "
                f"RLConfig.decision_period {self.decision_period} s"
            )


@dataclass
class TrainedPolicy:
    """A trained policy, its observation statistics and where it was saved."""

    isolator: PolicyIsolator
    config: RLConfig
    sampler: SamplerConfig
    residual_names: tuple[str, ...]
    checkpoint: Path | None = None
    episode_rewards: list[float] = field(default_factory=list)


class _Progress(BaseCallback):
    """tqdm bar over timesteps, the episode returns ``VecMonitor`` reports, and a checkpoint
    (``save``) at the first rollout start after every ``every`` timesteps."""

    def __init__(self, total: int, every: int, save, show: bool, state: dict, done: int) -> None:
        super().__init__()
        self.every, self.save, self.state = every, save, state
        self.state.setdefault("next_save", every)
        self.state.setdefault("episode_rewards", [])
        self.episode_rewards: list[float] = self.state["episode_rewards"]
        self.bar = tqdm(
            total=total,
            initial=min(done, total),
            unit="step",
            desc="train rl",
            disable=not show,
        )

    def _on_rollout_start(self) -> None:
        # Here PPO's rollout buffer is empty and the last update done (training.rl_state).
        if self.num_timesteps >= self.state["next_save"]:
            self.state["next_save"] += self.every
            self.save(finished=False)

    def _on_step(self) -> bool:
        self.episode_rewards.extend(
            float(info["episode"]["r"]) for info in self.locals["infos"] if "episode" in info
        )
        self.bar.update(len(self.locals["infos"]))
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def check_device(device: str) -> None:
    """Refuse a CUDA device this machine does not have: stable-baselines3 would train on the
    CPU without a word (``auto`` is the way to ask for a GPU only where there is one)."""
    if not device.startswith("cuda"):
        return
    count = torch.cuda.device_count()
    index = int(device.partition(":")[2] or 0)
    if index >= count:
        raise ValueError(
            f"RLConfig.device is {device!r}, but torch sees {count} CUDA device(s) here; "
            "use cpu, auto (a GPU where there is one) or cuda:N with N < the count"
        )


def _build(config: RLConfig, venv):
    algorithm = algorithm_class(config.algorithm)
    common = dict(
        learning_rate=config.learning_rate,
        gamma=config.discount,
        seed=config.seed,
        policy_kwargs={"net_arch": list(config.net_arch)},
        device=config.device,
        verbose=0,
    )
    if config.algorithm in ("ppo", RECURRENT):
        model = algorithm(
            policy_kind(config.algorithm),
            venv,
            n_steps=config.n_steps,
            batch_size=min(config.batch_size, config.n_steps * venv.num_envs),
            n_epochs=config.n_epochs,
            ent_coef=config.ent_coef,
            clip_range=config.clip_range,
            **common,
        )
        with torch.no_grad():
            model.policy.action_net.bias[0] += config.wait_prior
        return model
    return algorithm(
        "MlpPolicy",
        venv,
        batch_size=config.batch_size,
        buffer_size=config.buffer_size,
        gradient_steps=config.gradient_steps,
        exploration_fraction=config.exploration_fraction,
        exploration_final_eps=config.exploration_final_eps,
        learning_starts=min(5_000, config.total_timesteps // 10),
        **common,
    )


def save_policy(
    path: Path,
    model,
    normaliser: ObservationNormaliser,
    config: RLConfig,
    sampler: SamplerConfig,
    residual_names: tuple[str, ...],
    reward: DiagnoseReward | DeclareReward | None = None,
    nominal_noise: NominalNoise | None = None,
) -> None:
    """Write ``policy.pt`` (tensors), ``policy.json`` (config, the reward weights it was
    trained with, for the record, and its ``nominal_noise``, NaN levels as null) and SB3's
    ``policy.zip`` (for SB3 users), each atomically."""
    path.mkdir(parents=True, exist_ok=True)
    tensors = {
        "policy": model.policy.state_dict(),
        "obs_mean": torch.as_tensor(normaliser.mean),
        "obs_var": torch.as_tensor(normaliser.var),
    }
    with atomic_path(path / "policy.pt") as temporary, open(temporary, "wb") as file:
        torch.save(tensors, file)  # a file object: the archive is not named after the path
    description = {
        "config": asdict(config),
        "sampler": json_ready(asdict(sampler)),
        "reward": asdict(config.reward(reward)),
        "residual_names": list(residual_names),
        "observation_clip": normaliser.clip,
        "nominal_noise": None if nominal_noise is None else _noise_record(nominal_noise),
    }
    write_text(path / "policy.json", json.dumps(description, indent=1) + "\n")
    with atomic_path(path / "policy.zip") as temporary:
        model.save(temporary.with_suffix(".zip"))  # SB3 appends .zip to a name without one
        temporary.with_suffix(".zip").replace(temporary)


def _noise_record(nominal: NominalNoise) -> dict:
    """``nominal`` as plain JSON values (a NaN level, of a residual that does not move, as
    null)."""
    record = asdict(nominal)
    record["levels"] = [None if math.isnan(v) else v for v in nominal.levels]
    return record


def _noise_from_record(record: dict | None) -> NominalNoise | None:
    """The inverse of :func:`_noise_record` (None: a policy that does not adapt)."""
    if record is None:
        return None
    return NominalNoise(
        tuple(record["residual_names"]),
        tuple(math.nan if v is None else float(v) for v in record["levels"]),
        tuple(float(c) for c in record["centres"]),
        float(record["decision_period"]),
        (float(record["reference_s"][0]), float(record["reference_s"][1])),
    )


def load_policy(path: str | os.PathLike[str]) -> TrainedPolicy:
    """Rebuild a policy saved by :func:`save_policy` (no unpickling)."""
    path = Path(path)
    try:
        description = json.loads((path / "policy.json").read_text())
        tensors = torch.load(path / "policy.pt", weights_only=True)
        config = replace_checked(RLConfig(), description["config"], f"{path}/policy.json config")
        sampler = SamplerConfig.from_mapping(description["sampler"])
        nominal_noise = _noise_from_record(description.get("nominal_noise"))
        venv = RoverFDIRSB3VecEnv(
            num_envs=1,
            task=config.task,
            sampler=sampler,
            decision_period=config.decision_period,
            window=config.window,
            observation=config.observation,
            nominal_noise=nominal_noise,
        )
        model = _build(config, venv)
        model.policy.load_state_dict(tensors["policy"])
        normaliser = ObservationNormaliser(
            tensors["obs_mean"].numpy(), tensors["obs_var"].numpy(), description["observation_clip"]
        )
    except (
        FileNotFoundError,
        KeyError,
        TypeError,
        json.JSONDecodeError,
        RuntimeError,
        pickle.UnpicklingError,
        EOFError,
    ) as error:
        raise ValueError(
            f"{path} is not a rover-fdir policy checkpoint ({reason(error)})"
        ) from None
    return TrainedPolicy(
        config.isolator(model, normaliser, nominal_noise),
        config,
        sampler,
        tuple(description["residual_names"]),
        path,
    )


def _clone(
    model,
    venv: VecNormalize,
    demonstrations: EpisodeArrays,
    names: tuple[str, ...],
    config: RLConfig,
    progress: bool,
    nominal_noise: NominalNoise | None,
) -> None:
    """Behaviour cloning: fit the policy's action distribution to the demonstrations' labels."""
    if tuple(demonstrations.residual_names) != names:
        raise ValueError("the demonstrations' residual names differ from the env's observation")
    period = float(demonstrations.time[1] - demonstrations.time[0])
    if abs(period - config.decision_period) > 1e-9:
        raise ValueError(
            f"demonstrations are sampled every {period:g} s; the policy decides every "
            f"{config.decision_period:g} s"
        )
    # Observed CLONE_CHUNK episodes at a time (each episode's observations are its own, from all
    # its steps) into one float32 array of the steps kept (every demonstration_stride-th),
    # normalised there once the statistics of all chunks are combined: the window features of
    # 4,096 episodes at once took 24 GB, this way 3.2 GB at stride 1.
    episodes = demonstrations.residuals.shape[0]
    kept = demonstrations.residuals[:, :: config.demonstration_stride].shape[1]
    bounds = [
        (start * kept, min(start + CLONE_CHUNK, episodes) * kept)
        for start in range(0, episodes, CLONE_CHUNK)
    ]
    normalised = None
    statistics = None
    for first, last in bounds:
        rows = policy_observations(
            demonstrations.residuals[first // kept : last // kept],
            config.window,
            config.observation,
            config.decision_period,
            nominal_noise,
        )[:, :: config.demonstration_stride]
        flat = rows.reshape(last - first, -1)
        if normalised is None:
            normalised = np.empty((episodes * kept, flat.shape[1]), np.float32)
            statistics = RunningMeanStd(epsilon=0.0, shape=(flat.shape[1],))
        normalised[first:last] = flat
        statistics.update(flat.astype(np.float64))
    venv.obs_rms.mean, venv.obs_rms.var = statistics.mean, statistics.var
    venv.obs_rms.count = float(statistics.count)
    for first, last in bounds:
        normalised[first:last] = venv.normalize_obs(normalised[first:last].astype(np.float64))
    observations = torch.from_numpy(normalised)
    # Label k is CLASSES_WITH_NO_FAULT[k]: 0 keeps watching, k declares FAULT_CLASSES[k - 1].
    labels = demonstrations.labels[:, :: config.demonstration_stride]
    actions = torch.as_tensor(labels.reshape(-1), dtype=torch.long)
    optimiser = torch.optim.Adam(model.policy.parameters(), lr=config.demonstration_learning_rate)
    generator = torch.Generator().manual_seed(config.seed)
    model.policy.set_training_mode(True)
    for _ in tqdm(
        range(config.demonstration_epochs), desc="clone", unit="epoch", disable=not progress
    ):
        order = torch.randperm(len(observations), generator=generator)
        for start in range(0, len(order), 1024):
            batch = order[start : start + 1024]
            distribution = model.policy.get_distribution(observations[batch])
            loss = -distribution.log_prob(actions[batch]).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()


def _fingerprint(
    config: RLConfig,
    sampler: SamplerConfig,
    reward: DiagnoseReward | DeclareReward,
    nominal_noise: NominalNoise | None,
    demonstrations: EpisodeArrays | None,
) -> str:
    """What makes two RL trainings the same (a state is resumed only by its own training)."""
    records = [
        {k: v for k, v in asdict(config).items() if k != "checkpoint_every"},  # results alike
        json_ready(asdict(sampler)),
        asdict(reward),
        None if nominal_noise is None else _noise_record(nominal_noise),
    ]
    if demonstrations is None:
        return fingerprint(*records)
    records.append(list(demonstrations.residual_names))
    return fingerprint(*records, arrays=(demonstrations.residuals, demonstrations.labels))


def train_policy(
    sampler: SamplerConfig,
    config: RLConfig,
    out_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
    demonstrations: EpisodeArrays | None = None,
    reward: DiagnoseReward | DeclareReward | None = None,
    callbacks: Sequence[BaseCallback] = (),
    nominal_noise: NominalNoise | None = None,
) -> TrainedPolicy:
    """Train a policy on episodes from ``sampler``; checkpoints and logs go to ``out_dir``.

    With ``demonstrations`` (a dataset sampled at the decision period) the policy is cloned from
    their labels before PPO fine-tunes it (module docstring).  ``reward`` weighs the env's
    outcomes (default: the task's reward with its defaults).  ``callbacks`` (SB3's) run beside
    the progress bar and checkpoints; their ``training_env`` is the ``VecNormalize`` wrapper.
    With ``nominal_noise`` the env, the cloning and the replay scale each run by its noise ratio
    (:mod:`rover_fdir_env.noise_adaptation`).
    """
    out = Path(out_dir) if out_dir is not None else None
    if out is not None and out.exists() and not out.is_dir():
        raise ValueError(f"{out} is a file; the policy and its logs need a folder")
    if demonstrations is not None and (config.algorithm != "ppo" or config.task != "diagnose"):
        raise ValueError(  # before anything is built or read, so nothing else is said first
            "demonstrations warm-start PPO policies of task 'diagnose' only (their labels are "
            "per-step diagnoses): use --algorithm ppo --task diagnose"
        )
    config.check_episodes(sampler)
    check_device(config.device)
    reward = config.reward(reward)
    base = RoverFDIRSB3VecEnv(
        num_envs=config.num_envs,
        task=config.task,
        sampler=sampler,
        reward=reward,
        decision_period=config.decision_period,
        window=config.window,
        observation=config.observation,
        nominal_noise=nominal_noise,
    )
    base.seed(config.seed)
    venv = VecNormalize(
        VecMonitor(base), norm_obs=True, norm_reward=False, clip_obs=OBSERVATION_CLIP
    )
    model = _build(config, venv)
    if out is not None:
        model.tensorboard_log = str(out / "tensorboard")
    else:  # SB3's default logger would make an empty SB3-<date> folder in the temp directory
        model.set_logger(Logger(folder=None, output_formats=[]))
    names = tuple(base.env.step_names)
    # What a checkpoint keeps beside the run's own state (training.rl_state), and what resumes.
    state: dict = {}
    saved = None
    if out is not None:
        state["fingerprint"] = _fingerprint(config, sampler, reward, nominal_noise, demonstrations)
        saved = read_state(out, state["fingerprint"])
    if saved is not None:
        try:
            restore_state(out, saved, model, venv)
        except ReplayUnusable as problem:  # checked before the model is touched
            log.warning(f"{out / STATE_FILE} not resumed, training starts afresh ({problem})")
            saved = None
    if saved is not None:
        state.update({key: saved[key] for key in RESUMED if key in saved})
    elif demonstrations is not None:
        _clone(model, venv, demonstrations, names, config, progress, nominal_noise)

    def save(finished: bool) -> None:
        if out is not None:
            normaliser = ObservationNormaliser.from_running(venv.obs_rms, OBSERVATION_CLIP)
            save_policy(
                out / "policy", model, normaliser, config, sampler, names, reward, nominal_noise
            )
            write_state(out, model, venv, state, finished)
            if not finished:  # a line a checkpoint: progress where no bar shows
                returns = callback.episode_rewards[-200:]
                mean = f", mean return {np.mean(returns):.3f}" if returns else ""
                log.info(
                    f"{out}: checkpoint at {model.num_timesteps:,} of "
                    f"{config.total_timesteps:,} steps{mean}"
                )

    callback = _Progress(
        config.total_timesteps, config.checkpoint_every, save, progress, state, model.num_timesteps
    )
    # One env step is ~0.1 ms of kernel work for the whole batch: spread over threads it costs
    # more in synchronisation than it saves, and torch's policy update wants the other core.
    try:
        with num_threads(1):
            if model.num_timesteps < config.total_timesteps:  # a finished state learns no more
                model.learn(
                    config.total_timesteps - model.num_timesteps,
                    callback=CallbackList([callback, *callbacks]),
                    tb_log_name=config.algorithm,
                    reset_num_timesteps=saved is None,
                )
    finally:
        callback.bar.close()  # ends the bar's line, so an error prints on a line of its own
    save(finished=True)
    normaliser = ObservationNormaliser.from_running(venv.obs_rms, OBSERVATION_CLIP)
    venv.close()
    return TrainedPolicy(
        config.isolator(model, normaliser, nominal_noise),
        config,
        sampler,
        names,
        None if out is None else out / "policy",
        callback.episode_rewards,
    )
