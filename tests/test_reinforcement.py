"""RL training (training.reinforcement) and SB3 policies as isolators (classifiers.policies).

Budgets are tiny (a few hundred timesteps on 4-second episodes): these tests check the
plumbing, the checkpoints and the wait prior, not what PPO learns.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import sys
import types

import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback

import training.reinforcement
from classifiers import policies
from classifiers.policies import ObservationNormaliser, PolicyIsolator, stack_window
from rover_fdir_env.envs.sb3 import RoverFDIRSB3VecEnv
from rover_fdir_env.fault_classes import FAULT_CLASSES
from rover_fdir_env.faults import Fault
from rover_fdir_env.observations import sanitise
from rover_fdir_env.plumbing import write_text
from rover_fdir_env.residual_features import FEATURES
from rover_fdir_env.scenarios import SamplerConfig, Scenario
from training import reinforcement, rl_state
from training.datasets import DatasetConfig, simulate_samples
from training.presets import FROM_REWARD
from training.reinforcement import RLConfig, _build, check_device, load_policy, train_policy
from training.rl_state import load_state

from support import EASY_FAULTS, N_NOISY

SAMPLER = SamplerConfig(duration=4.0, onset=(1.0, 3.0))
TINY = RLConfig(
    total_timesteps=256,
    num_envs=4,
    n_steps=32,
    batch_size=64,
    n_epochs=2,
    net_arch=(32, 32),
    checkpoint_every=128,
)
TINY_DQN = RLConfig(
    algorithm="dqn",
    total_timesteps=128,
    num_envs=4,
    batch_size=32,
    net_arch=(16,),
    buffer_size=1024,
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def observations() -> np.ndarray:
    """Residual episodes ``(6, 40, R)`` at the 0.1 s decision period, noise and faults on."""
    config = DatasetConfig(sampler=SAMPLER, n_episodes=6, seed=0, stride=10)
    return simulate_samples(config, range(6))[1]


@pytest.fixture(scope="module")
def ppo(tmp_path_factory):
    out = tmp_path_factory.mktemp("ppo")
    return train_policy(SAMPLER, TINY, out, progress=False), out


def test_train_policy_saves_a_tensor_only_checkpoint(ppo):
    policy, out = ppo
    assert policy.checkpoint == out / "policy"
    assert sorted(p.name for p in policy.checkpoint.iterdir()) == [
        "policy.json",
        "policy.pt",
        "policy.zip",  # SB3's own format, for SB3 users; never loaded here
    ]
    assert PPO.load(policy.checkpoint / "policy.zip", device="cpu").observation_space.shape == (
        N_NOISY,
    )
    assert list((out / "tensorboard").rglob("events.out.tfevents.*"))
    tensors = torch.load(policy.checkpoint / "policy.pt", weights_only=True)
    assert set(tensors) == {"policy", "obs_mean", "obs_var"}
    assert tensors["obs_mean"].shape == tensors["obs_var"].shape == (N_NOISY,)
    assert all(isinstance(v, torch.Tensor) for v in tensors["policy"].values())
    description = json.loads((policy.checkpoint / "policy.json").read_text())
    assert description["config"] == json.loads(json.dumps(dataclasses.asdict(TINY)))
    assert SamplerConfig.from_mapping(description["sampler"]) == SAMPLER
    assert description["residual_names"] == list(policy.residual_names)
    assert len(policy.residual_names) == N_NOISY
    assert description["observation_clip"] == 10.0
    # 4 envs x 64 steps on 40-step episodes: several episodes ended (VecMonitor records them),
    # each paid between -0.2 and +0.1 per step (DiagnoseReward's defaults)
    assert len(policy.episode_rewards) >= 4
    assert all(-0.2 * 40 <= r <= 0.1 * 40 for r in policy.episode_rewards)
    assert len(set(policy.episode_rewards)) > 1


def test_loaded_policy_acts_like_the_trained_one(ppo, observations):
    policy, _ = ppo
    loaded = load_policy(policy.checkpoint)
    assert loaded.config == TINY and loaded.sampler == SAMPLER
    assert loaded.residual_names == policy.residual_names
    np.testing.assert_array_equal(loaded.isolator.normaliser.mean, policy.isolator.normaliser.mean)
    expected = policy.isolator.action_probabilities(observations)
    assert expected.shape == (6, 40, 1 + len(FAULT_CLASSES))
    np.testing.assert_allclose(expected.sum(axis=-1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(loaded.isolator.action_probabilities(observations), expected)
    score, classes = loaded.isolator.scores(observations)
    np.testing.assert_allclose(score, 1.0 - expected[..., 0], rtol=1e-6)
    np.testing.assert_array_equal(classes, expected[..., 1:].argmax(axis=-1))
    assert classes.min() >= 0 and classes.max() < len(FAULT_CLASSES)


@pytest.mark.parametrize(
    ("extra", "width"), [({"window": 3}, 3), ({"observation": "features"}, len(FEATURES))]
)
def test_dqn_checkpoint_round_trips_and_replays_in_chunks(
    tmp_path, observations, extra, width, monkeypatch
):
    """A DQN policy that observes a window of 3 decision steps, or the residuals' features,
    saved and loaded; replayed in chunks of episodes, each episode as if replayed alone (up to
    the rounding of batched matrix products, which torch does not promise bit for bit)."""
    config = dataclasses.replace(TINY_DQN, **extra)
    policy = train_policy(SAMPLER, config, tmp_path, progress=False)
    assert policy.isolator.model.observation_space.shape == (width * observations.shape[-1],)
    loaded = load_policy(tmp_path / "policy")
    assert loaded.config == policy.config
    expected = policy.isolator.action_probabilities(observations)
    np.testing.assert_array_equal(loaded.isolator.action_probabilities(observations), expected)
    monkeypatch.setattr(policies, "CHUNK", 4)  # the 6 episodes in two chunks
    alone = [policy.isolator.action_probabilities(episode[None]) for episode in observations]
    np.testing.assert_allclose(np.concatenate(alone), expected, rtol=1e-6, atol=1e-7)
    chunked = policy.isolator.action_probabilities(observations)
    np.testing.assert_allclose(chunked, expected, rtol=1e-6, atol=1e-7)


def test_stacked_windows_are_what_the_env_observes():
    """Offline replay stacks a policy's window as the env does (against the env itself)."""
    from rover_fdir_env.envs import RoverFDIRVectorEnv

    observed = {}
    for window in (1, 4):
        env = RoverFDIRVectorEnv(num_envs=2, sampler=SAMPLER, window=window)
        first, _ = env.reset(seed=3)
        rows = [first]
        for _ in range(9):
            rows.append(env.step(np.zeros(2, dtype=np.int64))[0])
        observed[window] = np.stack(rows, axis=1)  # (E, T, window R)
    np.testing.assert_array_equal(stack_window(observed[1], 4), observed[4])
    width = observed[1].shape[-1]
    assert (observed[4][:, 0, : 3 * width] == 0).all()  # nothing before the first step
    np.testing.assert_array_equal(observed[4][:, 5, :width], observed[1][:, 2])  # oldest first


def test_load_policy_refuses_what_is_not_a_checkpoint(ppo, tmp_path):
    policy, _ = ppo
    with pytest.raises(ValueError, match="is not a rover-fdir policy checkpoint"):
        load_policy(tmp_path)  # empty folder
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "policy.json").write_text("{ not json")
    (folder / "policy.pt").write_bytes((policy.checkpoint / "policy.pt").read_bytes())
    with pytest.raises(ValueError, match="is not a rover-fdir policy checkpoint"):
        load_policy(folder)
    (folder / "policy.json").write_text((policy.checkpoint / "policy.json").read_text())
    (folder / "policy.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="is not a rover-fdir policy checkpoint"):
        load_policy(folder)
    torch.save({"weights": torch.zeros(3)}, folder / "policy.pt")  # tensors, but other ones
    with pytest.raises(ValueError, match="is not a rover-fdir policy checkpoint"):
        load_policy(folder)
    # tensors of another network than policy.json describes
    (folder / "policy.pt").write_bytes((policy.checkpoint / "policy.pt").read_bytes())
    description = json.loads((policy.checkpoint / "policy.json").read_text())
    description["config"]["net_arch"] = [8]
    (folder / "policy.json").write_text(json.dumps(description))
    with pytest.raises(ValueError, match="is not a rover-fdir policy checkpoint"):
        load_policy(folder)


def untrained_probabilities(wait_logit: float | None, observations: np.ndarray) -> np.ndarray:
    """Action probabilities of an untrained ``declare`` policy (its observation is the
    residuals and the time to go, here the full 4 s)."""
    venv = RoverFDIRSB3VecEnv(num_envs=1, sampler=SAMPLER, task="declare")
    model = _build(RLConfig(task="declare", wait_logit=wait_logit), venv)
    observations = np.concatenate([observations, np.full((*observations.shape[:2], 1), 4.0)], -1)
    flat, _, _ = sanitise(observations.reshape(-1, observations.shape[-1]).astype(np.float64))
    normaliser = ObservationNormaliser(flat.mean(axis=0), flat.var(axis=0))  # as VecNormalize
    return PolicyIsolator(model, normaliser).action_probabilities(observations)


def test_wait_prior_makes_the_untrained_policy_keep_watching(observations):
    watching = untrained_probabilities(None, observations)[..., 0]  # declare's default: 8
    assert watching.min() > 0.95
    # the prior is what does it: without it the 21 actions are about equally likely
    without = untrained_probabilities(0.0, observations)[..., 0]
    assert without.max() < 0.2


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("algorithm", "a2c"),
        ("total_timesteps", 0),
        ("num_envs", 0),
        ("n_steps", -1),
        ("batch_size", 0),
        ("n_epochs", 0),
        ("checkpoint_every", 0),
        ("learning_rate", math.nan),
        ("learning_rate", -1e-4),
        ("gamma", -0.5),
        ("ent_coef", math.inf),
        ("decision_period", -0.1),
        ("wait_logit", math.nan),
        ("window", 0),
        ("buffer_size", 0),
        ("gradient_steps", 0),
        ("exploration_fraction", 1.5),
        ("exploration_final_eps", -0.1),
        ("observation", "pixels"),
    ],
)
def test_bad_rl_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"RLConfig.{field} must"):
        RLConfig(**{field: value})


def _demonstrations(n_episodes: int, seed: int, sampler: SamplerConfig = SAMPLER, stride: int = 10):
    """A tiny dataset at the decision period (as the benchmark clones from), in memory."""
    from rover_fdir_env.fault_classes import CLASSES_WITH_NO_FAULT
    from training.datasets import (
        EpisodeArrays,
        episode_record,
        sample_times,
        step_labels,
        suite_names,
    )

    config = DatasetConfig(sampler=sampler, n_episodes=n_episodes, seed=seed, stride=stride)
    scenarios, residuals, _ = simulate_samples(config, range(n_episodes))
    time = sample_times(config)
    return EpisodeArrays(
        residuals=residuals,
        labels=np.stack([step_labels(s, time) for s in scenarios]).astype(np.int64),
        time=time,
        residual_names=suite_names(config),
        class_names=CLASSES_WITH_NO_FAULT,
        episodes=[episode_record(s, k) for k, s in enumerate(scenarios)],
    )


@pytest.mark.parametrize("observation", ["residuals", "features"])
def test_cloning_from_demonstrations_imitates_their_labels(observation: str):
    """Cloned on the demonstrations as the env observes them (residuals or their features)."""
    demonstrations = _demonstrations(12, seed=3)
    config = dataclasses.replace(
        TINY,
        total_timesteps=32,
        demonstration_epochs=300,
        demonstration_learning_rate=3e-3,
        observation=observation,
    )
    untrained = train_policy(
        SAMPLER,
        dataclasses.replace(config, demonstration_epochs=1),
        progress=False,
        demonstrations=demonstrations,
    )
    cloned = train_policy(SAMPLER, config, progress=False, demonstrations=demonstrations)

    def agreement(policy) -> float:
        probabilities = policy.isolator.action_probabilities(demonstrations.residuals)
        return float((probabilities.argmax(axis=-1) == demonstrations.labels).mean())

    # Labels are mostly "keep watching": cloning must get the faulty steps right as well.
    faulty = demonstrations.labels > 0
    assert faulty.any() and (~faulty).any()
    cloned_probabilities = cloned.isolator.action_probabilities(demonstrations.residuals)
    cloned_faulty = (cloned_probabilities.argmax(axis=-1) == demonstrations.labels)[faulty].mean()
    assert agreement(cloned) > agreement(untrained)
    assert agreement(cloned) > 0.8
    assert cloned_faulty > 0.5


def test_cloning_in_chunks_matches_cloning_at_once(monkeypatch):
    """The demonstrations are observed a few episodes at a time and their normalisation
    statistics combined (memory): the policy must be the one cloned from all at once."""
    demonstrations = _demonstrations(12, seed=3)
    config = dataclasses.replace(
        TINY, total_timesteps=32, demonstration_epochs=3, observation="features"
    )
    assert training.reinforcement.CLONE_CHUNK > 12
    at_once = train_policy(SAMPLER, config, progress=False, demonstrations=demonstrations)
    monkeypatch.setattr(training.reinforcement, "CLONE_CHUNK", 5)
    chunked = train_policy(SAMPLER, config, progress=False, demonstrations=demonstrations)
    expected = at_once.isolator.action_probabilities(demonstrations.residuals)
    np.testing.assert_allclose(
        chunked.isolator.action_probabilities(demonstrations.residuals), expected, atol=1e-6
    )
    assert expected.std(axis=(0, 1)).max() > 1e-3  # the policy's answer depends on the steps


def test_a_cloning_stride_learns_only_every_kth_step():
    """With ``demonstration_stride`` 2 the clone learns steps 0, 2, 4, ...: the labels of the
    others must not matter (they do with stride 1), while every step still feeds the causal
    window features of the steps kept."""
    demonstrations = _demonstrations(6, seed=4)
    scrambled = dataclasses.replace(demonstrations, labels=demonstrations.labels.copy())
    scrambled.labels[:, 1::2] = (scrambled.labels[:, 1::2] + 7) % 21
    config = dataclasses.replace(
        TINY, total_timesteps=32, demonstration_epochs=3, observation="features"
    )

    def clone(stride: int, episodes) -> np.ndarray:
        changed = dataclasses.replace(config, demonstration_stride=stride)
        policy = train_policy(SAMPLER, changed, progress=False, demonstrations=episodes)
        return policy.isolator.action_probabilities(demonstrations.residuals)

    np.testing.assert_array_equal(clone(2, scrambled), clone(2, demonstrations))
    assert np.abs(clone(1, scrambled) - clone(1, demonstrations)).max() > 1e-3
    with pytest.raises(ValueError, match="demonstration_stride"):
        dataclasses.replace(config, demonstration_stride=0)


def test_demonstrations_must_match_the_env(tmp_path, caplog):
    demonstrations = _demonstrations(2, seed=0)
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "training-state.pt").write_bytes(b"another training's state")
    with caplog.at_level(logging.INFO), pytest.raises(ValueError, match="ppo"):
        train_policy(
            SAMPLER,
            dataclasses.replace(TINY, algorithm="dqn"),
            earlier,
            progress=False,
            demonstrations=demonstrations,
        )
    # Refused before the env is built or the folder read: nothing said, nothing touched.
    assert caplog.records == []
    assert [p.name for p in earlier.iterdir()] == ["training-state.pt"]
    assert (earlier / "training-state.pt").read_bytes() == b"another training's state"
    with pytest.raises(ValueError, match="decides every"):
        train_policy(
            SAMPLER,
            dataclasses.replace(TINY, decision_period=0.2),
            progress=False,
            demonstrations=demonstrations,
        )


def test_dqn_learns_to_diagnose_from_reward_alone():
    """The benchmark's ``rl_from_reward`` set-up (``presets.FROM_REWARD``: DQN with replay,
    gamma 0, no prior, no cloning) at a small scale: large step faults of three classes, exact
    sensors.  Scored offline, as the benchmark scores it, on episodes it never saw."""
    easy = SamplerConfig(**EASY_FAULTS)
    config = dataclasses.replace(
        FROM_REWARD,
        total_timesteps=8_192,
        num_envs=16,
        buffer_size=8_192,
        decision_period=0.5,
        net_arch=(64, 64),
    )
    policy = train_policy(easy, config, progress=False)
    test = _demonstrations(32, seed=5_000, sampler=easy, stride=50)
    named = policy.isolator.action_probabilities(test.residuals).argmax(axis=-1)
    faulty = test.labels > 0
    assert faulty.sum() > 100
    assert (named == test.labels)[faulty].mean() > 0.8
    assert (named == 0)[~faulty].mean() > 0.9  # quiet before the onset and on fault-free runs


def test_cli_offers_every_algorithm_and_observation():
    from classifiers.policies import ALGORITHMS
    from rover_fdir_env.observations import OBSERVATIONS
    from training.cli import build_parser

    subcommands = next(a for a in build_parser()._actions if a.dest == "command")
    rl = subcommands.choices["train-rl"]
    algorithm = next(a for a in rl._actions if a.dest == "algorithm")
    assert tuple(algorithm.choices) == ALGORITHMS
    observation = next(a for a in rl._actions if a.dest == "observation")
    assert tuple(observation.choices) == OBSERVATIONS


def test_recurrent_policy_replays_offline_as_it_acts_in_the_env(tmp_path):
    """An LSTM policy (sb3-contrib's RecurrentPPO) replayed offline over stored episodes gives
    the actions it takes stepping the env itself from each episode's start, and round-trips."""
    config = dataclasses.replace(TINY, algorithm="recurrent-ppo", net_arch=(16,))
    policy = train_policy(SAMPLER, config, tmp_path, progress=False)
    env = RoverFDIRSB3VecEnv(num_envs=3, sampler=SAMPLER)
    env.seed(11)
    observations = [env.reset()]
    actions, state = [], None
    starts = np.ones(3, dtype=bool)
    for _ in range(12):
        normalised = policy.isolator.normaliser(observations[-1])
        action, state = policy.isolator.model.predict(
            normalised, state=state, episode_start=starts, deterministic=True
        )
        actions.append(action)
        observations.append(env.step(action)[0])
        starts = np.zeros(3, dtype=bool)
    stored = np.stack(observations[:-1], axis=1)  # (3 episodes, 12 steps, R)
    probabilities = policy.isolator.action_probabilities(stored)
    np.testing.assert_array_equal(probabilities.argmax(axis=-1), np.stack(actions, axis=1))
    assert not np.allclose(
        probabilities[:, -1], policy.isolator.action_probabilities(stored[:, -1:])[:, 0]
    ), "the policy's output should depend on the steps before"
    loaded = load_policy(tmp_path / "policy")
    np.testing.assert_array_equal(loaded.isolator.action_probabilities(stored), probabilities)


def test_recurrent_ppo_without_sb3_contrib_says_how_to_install_it(monkeypatch):
    from classifiers.policies import algorithm_class
    from rover_fdir_env.plumbing import MissingExtraError

    monkeypatch.setitem(sys.modules, "sb3_contrib", None)  # import fails as if not installed
    with pytest.raises(MissingExtraError, match=r"pip install 'rover-fdir\[recurrent\]'"):
        algorithm_class("recurrent-ppo")


def test_a_noise_adaptive_policy_keeps_its_reference(tmp_path, observations):
    """A policy trained with nominal_noise writes it in policy.json (NaN levels as null), loads
    it back, and replays with it: its scores differ from the same network's without it."""
    from rover_fdir_env import NominalNoise

    residual_names = RoverFDIRSB3VecEnv(num_envs=1, sampler=SAMPLER).env.step_names
    nominal = NominalNoise.from_runs(observations, residual_names, 0.1)
    config = dataclasses.replace(TINY_DQN, observation="features")
    policy = train_policy(SAMPLER, config, tmp_path, progress=False, nominal_noise=nominal)
    description = json.loads((tmp_path / "policy" / "policy.json").read_text())
    assert description["nominal_noise"]["residual_names"] == list(residual_names)
    assert None in description["nominal_noise"]["levels"]  # the silent encoder residuals
    loaded = load_policy(tmp_path / "policy")
    assert loaded.isolator.nominal_noise.residual_names == nominal.residual_names
    np.testing.assert_array_equal(
        np.nan_to_num(loaded.isolator.nominal_noise.levels, nan=-1.0),
        np.nan_to_num(nominal.levels, nan=-1.0),
    )
    doubled = observations * 2.0  # every residual's noise (and offset) doubled
    expected = policy.isolator.action_probabilities(doubled)
    np.testing.assert_array_equal(loaded.isolator.action_probabilities(doubled), expected)
    plain = PolicyIsolator(
        policy.isolator.model, policy.isolator.normaliser, observation="features"
    )
    assert not np.array_equal(plain.action_probabilities(doubled), expected)


def test_a_cuda_device_this_machine_lacks_is_refused_before_training(tmp_path):
    missing = f"cuda:{torch.cuda.device_count()}"  # one past the last device torch sees
    with pytest.raises(ValueError, match=f"RLConfig.device is '{missing}', but torch sees"):
        train_policy(SAMPLER, dataclasses.replace(TINY, device=missing), tmp_path / "run")
    assert not (tmp_path / "run").exists()
    check_device("cpu")
    check_device("auto")


def test_the_same_seed_writes_the_same_policy_bytes(ppo, tmp_path):
    policy, _ = ppo
    again = train_policy(SAMPLER, TINY, tmp_path / "again", progress=False)
    for name in ("policy.pt", "policy.json"):
        assert (again.checkpoint / name).read_bytes() == (policy.checkpoint / name).read_bytes()


@pytest.mark.parametrize("device", ["gpu", "cuda:x", "cuda:", 0])
def test_a_device_torch_cannot_name_is_refused(device):
    with pytest.raises(ValueError, match="RLConfig.device must be cpu, cuda, cuda:N or auto"):
        RLConfig(device=device)


REPLAY = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


class _Steps(BaseCallback):
    """Counts the timesteps a training takes; raises KeyboardInterrupt (an interrupt) at
    ``stop``; keeps DQN's replay buffer as each checkpoint leaves it (``at_checkpoint``) and as a
    resumed run starts with it (``at_start``)."""

    def __init__(self, stop: int | None = None) -> None:
        super().__init__()
        self.stop, self.taken = stop, 0
        self.at_checkpoint: dict | None = None
        self.at_start: dict | None = None

    def _replay(self) -> dict | None:
        buffer = getattr(self.model, "replay_buffer", None)
        if buffer is None:
            return None
        rows = buffer.buffer_size if buffer.full else buffer.pos
        arrays = {key: getattr(buffer, key)[:rows].copy() for key in REPLAY}
        return {"pos": buffer.pos, "full": buffer.full, **arrays}

    def _on_training_start(self) -> None:
        self.at_start = self._replay()

    def _on_rollout_start(self) -> None:  # after the checkpoint (it runs first)
        if self.num_timesteps and self.num_timesteps % 96 == 0:
            self.at_checkpoint = self._replay()

    def _on_step(self) -> bool:
        self.taken += self.training_env.num_envs
        if self.stop is not None and self.num_timesteps >= self.stop:
            raise KeyboardInterrupt
        return True


RESUMED_CONFIGS = {
    # PPO checkpoints every 2 rollouts of 128 steps; the interrupt falls in the 4th rollout
    "ppo": dataclasses.replace(TINY, total_timesteps=640, checkpoint_every=256),
    "recurrent-ppo": dataclasses.replace(
        TINY, algorithm="recurrent-ppo", net_arch=(16,), total_timesteps=640, checkpoint_every=256
    ),
    # DQN's buffer (50 rows of 4 envs) wraps twice: the state keeps only the chunks still read.
    # It bootstraps (gamma 0.99) from a target network updated every 5 calls (below); its
    # epsilon still falls at the checkpoint (from 1 to 0.9 over 90 % of the steps), so the
    # first step resumed acts at random, as it would have.
    "dqn": dataclasses.replace(
        TINY_DQN,
        gamma=0.99,
        exploration_fraction=0.9,
        exploration_final_eps=0.9,
        total_timesteps=512,
        buffer_size=200,
        checkpoint_every=96,
        observation="features",
    ),
}


@pytest.mark.parametrize("algorithm", sorted(RESUMED_CONFIGS))
def test_an_interrupted_run_resumes_to_the_policy_of_one_never_interrupted(
    algorithm, tmp_path, monkeypatch
):
    config = RESUMED_CONFIGS[algorithm]
    build = reinforcement._build

    def often_updated(config, venv):  # SB3's default target update, 10,000 steps, never comes
        model = build(config, venv)
        if config.algorithm == "dqn":
            model.target_update_interval = 20
        return model

    monkeypatch.setattr(reinforcement, "_build", often_updated)
    whole = train_policy(SAMPLER, config, tmp_path / "whole", progress=False)
    cut = tmp_path / "cut"
    interrupted = _Steps(stop=400)
    with pytest.raises(KeyboardInterrupt):
        train_policy(SAMPLER, config, cut, progress=False, callbacks=[interrupted])
    kept = load_state(cut / "training-state.pt")
    checkpoint = kept["counters"]["num_timesteps"]
    assert 256 <= checkpoint < 400 and not kept["finished"]
    if algorithm == "dqn":
        chunks = sorted(p.name for p in (cut / "training-state").iterdir())
        assert chunks == sorted(name for name, _, _ in kept["replay"])
        assert all(name.startswith(f"replay-{kept['fingerprint'][:16]}-") for name in chunks)
        # what a killed write leaves under a temporary name, which the next checkpoint removes
        (cut / "training-state" / ".replay-x-1-0.npz.killed.tmp").write_bytes(b"half")
        (cut / ".training-state.pt.killed.tmp").write_bytes(b"half")
        rows = [rows for _, _, rows in kept["replay"]]
        assert sum(rows[1:]) < 50 <= sum(rows)  # the chunks cover the 50 rows, and no more
    steps = _Steps()
    resumed = train_policy(SAMPLER, config, cut, progress=False, callbacks=[steps])
    assert steps.taken == config.total_timesteps - checkpoint  # it went on, not from the start
    if algorithm == "dqn":  # the replay buffer as it was, next observations and all
        assert set(steps.at_start) == set(interrupted.at_checkpoint)
        for key, value in interrupted.at_checkpoint.items():
            np.testing.assert_array_equal(steps.at_start[key], value, err_msg=key)
    for name in ("policy.pt", "policy.json"):
        assert (cut / "policy" / name).read_bytes() == (whole.checkpoint / name).read_bytes()
    assert resumed.episode_rewards == whole.episode_rewards
    assert not (cut / "training-state").exists()  # the replay chunks and their folder
    assert not (tmp_path / "whole" / "training-state").exists()
    assert not list(cut.glob(".*.tmp"))
    again = _Steps()  # a finished run is returned at once
    train_policy(SAMPLER, config, cut, progress=False, callbacks=[again])
    assert again.taken == 0
    assert (cut / "policy" / "policy.pt").read_bytes() == (
        whole.checkpoint / "policy.pt"
    ).read_bytes()


def test_a_state_another_training_wrote_is_not_resumed(tmp_path):
    config = RESUMED_CONFIGS["ppo"]
    with pytest.raises(KeyboardInterrupt):
        train_policy(SAMPLER, config, tmp_path, progress=False, callbacks=[_Steps(stop=400)])
    other = dataclasses.replace(config, seed=1)
    steps = _Steps()
    trained = train_policy(SAMPLER, other, tmp_path, progress=False, callbacks=[steps])
    assert steps.taken == config.total_timesteps  # from the start
    fresh = train_policy(SAMPLER, other, tmp_path / "fresh", progress=False)
    assert (trained.checkpoint / "policy.pt").read_bytes() == (
        fresh.checkpoint / "policy.pt"
    ).read_bytes()


class _Runs:
    """Unpickles as a call of ``function(argument)``: what a hostile state file would hold."""

    def __init__(self, function, argument) -> None:
        self.function, self.argument = function, argument

    def __reduce__(self):
        return self.function, (self.argument,)


@pytest.mark.parametrize("function", [os.mkdir, write_text])
def test_a_state_file_that_would_run_code_is_not_read(function, tmp_path, caplog):
    """A state naming a global outside the allowed ones (a function of the standard library,
    or one of the project's that is not a class) is refused before anything is built."""
    config = RESUMED_CONFIGS["ppo"]
    marker = tmp_path / "ran"
    tmp_path.joinpath("run").mkdir()
    torch.save(
        {"fingerprint": "x", "payload": _Runs(function, str(marker))},
        tmp_path / "run" / "training-state.pt",
    )
    steps = _Steps()
    train_policy(SAMPLER, config, tmp_path / "run", progress=False, callbacks=[steps])
    assert not marker.exists()
    assert steps.taken == config.total_timesteps
    assert "not resumed" in caplog.text and function.__name__ in caplog.text


def test_a_state_that_fails_to_build_or_is_malformed_starts_afresh(tmp_path, caplog):
    """Each is refused and overwritten, with a warning: a project class built from bad
    arguments, a state of the right fingerprint without what a state holds, and one whose
    replay chunk names a file outside its folder."""
    config = RESUMED_CONFIGS["dqn"]
    with pytest.raises(KeyboardInterrupt):
        train_policy(SAMPLER, config, tmp_path / "real", progress=False, callbacks=[_Steps(400)])
    real = load_state(tmp_path / "real" / "training-state.pt")
    outside = dict(real, replay=[("../../etc/passwd", 0, 1)])
    cases = {
        "bad": {"fingerprint": real["fingerprint"], "payload": _Runs(Fault, "nowhere")},
        "short": {"fingerprint": real["fingerprint"]},
        "outside": outside,
    }
    for name, state in cases.items():
        folder = tmp_path / name
        folder.mkdir()
        torch.save(state, folder / "training-state.pt")
        steps = _Steps()
        train_policy(SAMPLER, config, folder, progress=False, callbacks=[steps])
        assert steps.taken == config.total_timesteps, name
    assert caplog.text.count("not resumed") == 3
    assert "it lacks next_save" in caplog.text and "'../../etc/passwd'" in caplog.text


def test_a_state_naming_a_module_not_imported_imports_nothing():
    """Importing ``rover_fdir_env.__main__`` would run the command line: a state's globals are
    looked up among the modules already imported, never imported on its word."""
    assert "rover_fdir_env.__main__" not in sys.modules
    for name in ("rover_fdir_env.__main__.sys", "rover_fdir_env.no_such_module.Thing"):
        with pytest.raises(ValueError, match="which no training state holds"):
            rl_state._allowed([name])
    assert "rover_fdir_env.__main__" not in sys.modules
    assert rl_state._allowed(["rover_fdir_env.scenarios.Scenario"])[0] is Scenario


@pytest.mark.parametrize("seed", range(4))
def test_replay_chunks_rebuild_the_buffer_next_observations_and_all(seed, tmp_path):
    """DQN's buffer written as the chunks of each checkpoint (rows since the last one, the next
    observations only where an episode ended) and read back: every array as SB3 filled it,
    episodes ending at random steps and envs, the ring wrapped twice, once between two
    checkpoints."""
    space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    size, n_envs = 20, 2

    def buffer() -> ReplayBuffer:
        return ReplayBuffer(size * n_envs, space, spaces.Discrete(4), n_envs=n_envs)

    rng = np.random.default_rng(seed)
    filled, state = buffer(), {"fingerprint": "0" * 64}
    model = types.SimpleNamespace(replay_buffer=filled, num_timesteps=0)
    observation = rng.standard_normal((n_envs, 3)).astype(np.float32)
    for step in range(1, 58):
        new = rng.standard_normal((n_envs, 3)).astype(np.float32)
        ended = rng.random(n_envs) < 0.3
        following = new.copy()  # SB3: the terminal observation where an episode ended
        following[ended] = rng.standard_normal((int(ended.sum()), 3))
        action = rng.integers(0, 4, (n_envs, 1))
        filled.add(observation, following, action, rng.random(n_envs), ended, [{}] * n_envs)
        observation = new
        if step in (7, 14, 45, 52, 57):  # 31 rows between two: more than the ring holds
            model.num_timesteps = step * n_envs
            state["replay"] = rl_state._write_replay(tmp_path, model, state)
    assert sum(rows for _, _, rows in state["replay"][1:]) < size  # only chunks still read
    restored = buffer()
    rl_state._restore_replay(tmp_path, state, restored, observation)
    assert (restored.pos, restored.full) == (filled.pos, filled.full)
    for key in REPLAY:
        np.testing.assert_array_equal(getattr(restored, key), getattr(filled, key), err_msg=key)


def test_a_damaged_replay_chunk_starts_afresh_and_leaves_the_model_untouched(tmp_path, caplog):
    """A chunk cut short, one without an array and one of another shape are each refused with
    a warning that names the chunk, before anything of the model is restored: the run that
    starts afresh writes the policy of a run that never had a state."""
    config = RESUMED_CONFIGS["dqn"]
    with pytest.raises(KeyboardInterrupt):
        train_policy(SAMPLER, config, tmp_path / "real", progress=False, callbacks=[_Steps(400)])
    fresh = train_policy(SAMPLER, config, tmp_path / "fresh", progress=False)
    chunk_name = load_state(tmp_path / "real" / "training-state.pt")["replay"][-1][0]

    def truncated(path):
        path.write_bytes(path.read_bytes()[:100])

    def without_actions(path):
        with np.load(path) as chunk:
            arrays = {key: chunk[key] for key in chunk.files if key != "actions"}
        np.savez(path, **arrays)

    def reshaped(path):
        with np.load(path) as chunk:
            arrays = {key: chunk[key] for key in chunk.files}
        arrays["observations"] = arrays["observations"][..., :-1]
        np.savez(path, **arrays)

    damages = {"truncated": truncated, "without": without_actions, "reshaped": reshaped}
    for name, damage in damages.items():
        shutil.copytree(tmp_path / "real", tmp_path / name)
        damage(tmp_path / name / "training-state" / chunk_name)
        steps = _Steps()
        trained = train_policy(SAMPLER, config, tmp_path / name, progress=False, callbacks=[steps])
        assert steps.taken == config.total_timesteps, name  # from the start
        assert (trained.checkpoint / "policy.pt").read_bytes() == (
            fresh.checkpoint / "policy.pt"
        ).read_bytes(), name
    assert caplog.text.count(f"its replay chunk {chunk_name}") == 3
    assert "cannot be read" in caplog.text and "observations of another shape" in caplog.text
