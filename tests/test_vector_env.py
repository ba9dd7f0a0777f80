"""The natively batched vector env, the row-wise resets under it, and the SB3 adapter."""

from __future__ import annotations

import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from stable_baselines3 import PPO
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecNormalize

import rover_fdir_env  # noqa: F401  (registers RoverFDIR-v0)
from rover_fdir_env import Fault, ResidualSuite, Scenario, SensorNoise, SuiteConfig, jit
from rover_fdir_env.envs import OBSERVATION_BOUND, RoverFDIREnv, RoverFDIRVectorEnv
from rover_fdir_env.envs.sb3 import RoverFDIRSB3VecEnv
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.scenarios import ScenarioSampler
from rover_fdir_env.simulation import DiagnosedRover

from support import EASY_FAULTS, N_NOISY

SHORT = {"duration": 3.0, "onset": (1.0, 2.5), "decision_period": 0.1}


def mostly_watching(rng: np.random.Generator, n: int, p_declare: float = 0.03) -> np.ndarray:
    return np.where(rng.random(n) < p_declare, rng.integers(1, 21, n), 0)


def step_alike(native, singles, steps: int, rng: np.random.Generator) -> list[tuple]:
    """Step both vector envs with the same mostly-watching actions, each step's results equal
    bit for bit; returns the native env's."""
    results = []
    for _ in range(steps):
        actions = mostly_watching(rng, native.num_envs)
        results.append(native.step(actions))
        assert data_equivalence(results[-1], singles.step(actions), exact=True)
    return results


def make_vec(n: int, **kwargs) -> gym.vector.VectorEnv:
    return gym.make_vec(
        "RoverFDIR-v0", num_envs=n, vectorization_mode="vector_entry_point", **kwargs
    )


def test_make_vec_builds_the_native_env(recwarn) -> None:
    envs = make_vec(4, decision_period=0.2, noise_level=0.5)
    assert isinstance(envs, RoverFDIRVectorEnv)
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP  # Gymnasium's default
    assert envs.decision_period == 0.2 and envs.num_envs == 4
    assert envs.sampler_config.noise_level == 0.5
    assert (
        envs.observation_space.shape == (4, N_NOISY) and envs.observation_space.dtype == np.float32
    )
    assert envs.action_space == gym.spaces.MultiDiscrete([21] * 4)
    assert envs.unwrapped.residual_names == RoverFDIREnv().residual_names
    assert [str(w.message) for w in recwarn] == []
    with pytest.raises(ValueError, match="num_envs"):
        make_vec(0)
    with pytest.raises(ValueError, match="SamplerConfig.profiles"):
        make_vec(2, profiles=("sawtooth",))


@pytest.mark.parametrize(
    ("task", "mode", "observation"),
    [
        (task, mode, "residuals")
        for task in ("diagnose", "declare")
        for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)
    ]
    + [("declare", AutoresetMode.NEXT_STEP, "features")],
)
def test_equals_n_single_envs_under_the_same_seeds(
    task: str, mode: AutoresetMode, observation: str
) -> None:
    """Bit for bit against SyncVectorEnv of single envs (either autoreset), with noise; the
    features' running state restarts row by row (declarations end episodes at any step)."""
    n = 5
    kwargs = {**SHORT, "task": task, "observation": observation}
    native = make_vec(n, autoreset_mode=mode, **kwargs)
    assert native.metadata["autoreset_mode"] is mode
    singles = SyncVectorEnv(
        [lambda: gym.make("RoverFDIR-v0", **kwargs).unwrapped for _ in range(n)],
        autoreset_mode=mode,
    )
    assert data_equivalence(native.reset(seed=42), singles.reset(seed=42), exact=True)
    rng = np.random.default_rng(1)
    ended = sum(int(np.sum(r[2] | r[3])) for r in step_alike(native, singles, 150, rng))
    assert ended > 2 * n  # episodes end (declarations, horizons) and autoreset along the way
    mask = np.array([True, False, True, False, False])
    assert data_equivalence(
        native.reset(seed=7, options={"reset_mask": mask}),
        singles.reset(seed=7, options={"reset_mask": mask.copy()}),
        exact=True,
    )
    step_alike(native, singles, 20, rng)


@pytest.mark.parametrize("task", ["diagnose", "declare"])
def test_same_seed_same_rollout_and_different_seeds_differ(task: str) -> None:
    def run(seed: int) -> list:
        envs = make_vec(4, task=task, **SHORT)
        rng = np.random.default_rng(0)
        record = [envs.reset(seed=seed)]
        record += [envs.step(mostly_watching(rng, 4)) for _ in range(60)]
        return record

    first = run(3)
    assert data_equivalence(first, run(3), exact=True)
    other = run(4)
    assert not np.array_equal(first[-1][0], other[-1][0])
    assert list(first[0][1]["fault_onset"]) != list(other[0][1]["fault_onset"])


def test_reset_options_and_step_checks() -> None:
    envs = RoverFDIRVectorEnv(3, **SHORT)
    fault = Fault("output", "gyro_z", 0.02, onset=1.0)
    forced = Scenario(faults=(fault,), duration=3.0)
    _, infos = envs.reset(seed=0, options={"scenario": forced})
    assert list(infos["fault_class"]) == ["output.gyro_z"] * 3
    _, infos = envs.reset(options={"scenarios": [None, forced, None]})
    assert infos["fault_class"][1] == "output.gyro_z" and envs.scenarios[1] == forced
    with pytest.raises(ValueError, match="unknown reset options"):
        envs.reset(options={"scenery": forced})
    with pytest.raises(ValueError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.zeros(3, dtype=bool)})
    with pytest.raises(ValueError, match="actions"):
        envs.step(np.array([0, 0]))
    with pytest.raises(gym.error.ResetNeeded, match="reset"):  # as the single env
        RoverFDIRVectorEnv(2).step(np.zeros(2, dtype=np.int64))
    fresh = RoverFDIRVectorEnv(2, **SHORT)
    with pytest.raises(ValueError, match=r"reset_mask must include every sub-env .*\[1\]"):
        fresh.reset(seed=0, options={"reset_mask": np.array([True, False])})
    fresh.reset(seed=0)  # the refused reset left nothing half started
    fresh.reset(options={"reset_mask": np.array([False, True])})  # later, a part may restart
    fresh.step(np.zeros(2, dtype=np.int64))


def test_row_resets_match_fresh_batches() -> None:
    """RoverBatch.reset_envs / ResidualSuite.reset_envs restart one row as a new batch would."""
    sampler = ScenarioSampler()
    scenarios = [sampler.sample(seed) for seed in range(3)]
    replacement = Scenario(
        faults=(
            Fault("process", "torque_left", 0.05, onset=0.2),
            Fault("output", "accel_x", 0.3, onset=0.1, profile="stuck"),
        ),
        noise=SensorNoise.realistic(),
        seed=99,
        waypoints=((1.0, 0.0),) * 8,
    )
    config = SuiteConfig.for_measurements(True)  # the noise levels and the nominal fit restart too

    def start(batch_scenarios: list[Scenario]) -> tuple[RoverBatch, ResidualSuite]:
        rovers = RoverBatch(batch_scenarios)
        suite = ResidualSuite(config, n_envs=len(batch_scenarios))
        suite.reset(rovers.states, rovers.measured_outputs)
        return rovers, suite

    def advance(rovers: RoverBatch, suite: ResidualSuite, steps: int) -> np.ndarray:
        measured = rovers.advance(steps)
        return suite.advance(measured.inputs, measured.outputs, measured.rates).residuals

    rovers, suite = start(scenarios)
    advance(rovers, suite, 37)
    rovers.reset_envs([1], [replacement])
    suite.reset_envs([1], rovers.states[[1]], rovers.measured_outputs[[1]])
    assert rovers.faults.shape[1] == 3 and rovers.waypoints.shape[1] == 8  # tables grew
    residuals = advance(rovers, suite, 60)
    fresh_rovers, fresh_suite = start([replacement])
    np.testing.assert_array_equal(residuals[1], advance(fresh_rovers, fresh_suite, 60)[0])
    untouched_rovers, untouched_suite = start(scenarios)
    expected = advance(untouched_rovers, untouched_suite, 97)[:, 37:]
    np.testing.assert_array_equal(residuals[[0, 2]], expected[[0, 2]])


def test_resets_in_pieces_match_one_piece(monkeypatch) -> None:
    """Resets gather rows a piece of envs at a time (jit.gather_pieces): with pieces of 2 envs and
    the envs out of order, the batch restarts bit for bit as in one piece; a repeated env is
    refused (its noise stream would be read twice)."""
    sampler = ScenarioSampler()
    scenarios = [sampler.sample(seed) for seed in range(5)]
    config = SuiteConfig.for_measurements(True)

    def run(chunk: int) -> np.ndarray:
        monkeypatch.setattr(jit, "GATHER_CHUNK", chunk)
        rover = DiagnosedRover(scenarios, config)
        rover.advance(20)
        order = np.array([4, 0, 3, 1, 2])
        rover.reset_envs(order, [scenarios[k] for k in order[::-1]])
        return rover.advance(30)[1].residuals

    np.testing.assert_array_equal(run(2), run(8192))
    with pytest.raises(ValueError, match="envs must name each env once"):
        RoverBatch(scenarios).reset_envs([1, 1])


def test_ten_thousand_random_steps_stay_finite() -> None:
    """Noise, mismatch, loads and sensor faults up to 10 m/s^2 on accel_x (InvSim infeasible)."""
    envs = make_vec(
        16,
        decision_period=0.1,
        duration=6.0,
        onset=(1.0, 4.0),
        noise_level=2.0,
        mismatch_level=0.2,
        disturbance_probability=0.5,
        disturbance_level=3.0,
        no_fault_probability=0.1,
        output_magnitude=(0.05, 20.0),
        channels=(
            "output.accel_x",
            "output.gyro_z",
            "output.encoder_1",
            "input.voltage_left",
            "process.torque_right",
        ),
    )
    obs, _ = envs.reset(seed=123)
    rng = np.random.default_rng(0)
    unconverged = 0
    for _ in range(625):
        obs, rewards, terminated, truncated, infos = envs.step(mostly_watching(rng, 16, 0.02))
        assert np.all(np.isfinite(obs)) and np.all(np.abs(obs) <= OBSERVATION_BOUND)
        assert np.all(np.isfinite(rewards))
        assert np.all(infos["non_finite"] == 0)
        unconverged += int(np.sum(envs._batch.rover.suite.last_diagnostics[:, 0, 1] == 0.0))
    assert unconverged > 0  # some steps asked the IMU InvSim for the impossible


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_max_episode_steps_truncates_as_time_limit_does(mode: AutoresetMode) -> None:
    """``make_vec(..., max_episode_steps=)`` hands the limit to the native env, which must end
    episodes as ``TimeLimit`` around each single env does (declarations end some earlier)."""
    n, limit = 3, 7
    kwargs = {**SHORT, "task": "declare"}
    native = make_vec(n, autoreset_mode=mode, max_episode_steps=limit, **kwargs)
    singles = SyncVectorEnv(
        [
            lambda: gym.wrappers.TimeLimit(gym.make("RoverFDIR-v0", **kwargs).unwrapped, limit)
            for _ in range(n)
        ],
        autoreset_mode=mode,
    )
    assert data_equivalence(native.reset(seed=3), singles.reset(seed=3), exact=True)
    rng = np.random.default_rng(2)
    truncations = sum(int(r[3].sum()) for r in step_alike(native, singles, 40, rng))
    assert truncations >= n * 3  # every episode that no declaration ends stops at 7 steps
    with pytest.raises(ValueError, match="max_episode_steps must be an integer >= 1"):
        make_vec(2, max_episode_steps=0)


def test_the_last_frame_of_an_episode_renders_until_its_restart() -> None:
    """Under NEXT_STEP the step that ends an episode returns its last observation; render()
    must show that episode too, as SyncVectorEnv's does, not the next one's empty start."""
    kwargs = {
        "duration": 1.5,
        "onset": (1.0, 1.2),
        "decision_period": 0.5,
        "render_mode": "rgb_array",
    }
    native = make_vec(1, **kwargs)
    singles = SyncVectorEnv([lambda: gym.make("RoverFDIR-v0", **kwargs).unwrapped])
    native.reset(seed=0)
    singles.reset(seed=0)
    watch = np.zeros(1, dtype=np.int64)
    ends = []
    for _ in range(4):  # 3 steps to the horizon, then the restart
        ends.append(bool(native.step(watch)[3][0]))
        singles.step(watch)
        assert np.array_equal(native.render()[0], singles.render()[0])
    assert ends == [False, False, True, False]


def test_vector_env_pickles_and_renders() -> None:
    envs = RoverFDIRVectorEnv(2, render_mode="rgb_array", **SHORT)
    envs.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(5):
        envs.step(np.zeros(2, dtype=np.int64))
    clone = pickle.loads(pickle.dumps(envs))
    for _ in range(40):
        actions = mostly_watching(rng, 2)
        assert data_equivalence(envs.step(actions), clone.step(actions), exact=True)
    frames = envs.render()
    assert len(frames) == 2 and frames[0].dtype == np.uint8 and frames[0].shape[2] == 3


def test_sb3_adapter_follows_the_vecenv_convention() -> None:
    venv = RoverFDIRSB3VecEnv(num_envs=3, task="declare", **SHORT)
    venv.seed(5)
    obs = venv.reset()
    n_obs = N_NOISY + 1  # and the time to go
    assert obs.shape == (3, n_obs) and venv.reset_infos[0]["outcome"] == "watching"
    assert venv.get_attr("decision_period") == [0.1] * 3
    assert venv.env.autoreset_mode is AutoresetMode.SAME_STEP  # SB3's convention
    with pytest.raises(ValueError, match="SAME_STEP"):
        RoverFDIRSB3VecEnv(RoverFDIRVectorEnv(2, **SHORT))
    native = RoverFDIRVectorEnv(3, task="declare", **SHORT)
    native_obs, _ = native.reset(seed=5)
    np.testing.assert_array_equal(obs, native_obs)
    saw_horizon = saw_declaration = False
    for step in range(40):
        actions = np.array([0, 0, 3 if step == 4 else 0])
        obs, rewards, dones, infos = venv.step(actions)
        assert rewards.dtype == np.float32 and obs.shape == (3, n_obs)
        for env in np.flatnonzero(dones):
            assert infos[env]["terminal_observation"].shape == (n_obs,)
            assert infos[env]["outcome"] != "watching"
            assert venv.reset_infos[env]["time"] == 0.0
            assert not infos[env]["TimeLimit.truncated"]  # declare ends by termination only
            saw_horizon |= infos[env]["outcome"] in ("missed", "no_alarm")
            saw_declaration |= env == 2 and step == 4
    assert saw_horizon and saw_declaration
    diagnosing = RoverFDIRSB3VecEnv(num_envs=2, **SHORT)
    diagnosing.reset()
    for _ in range(30):
        *_, dones, infos = diagnosing.step(np.array([0, 3]))
    assert dones.all() and all(info["TimeLimit.truncated"] for info in infos)
    diagnosing.set_options({"scenery": None})  # a typo is refused, as by the env itself
    with pytest.raises(ValueError, match=r"unknown reset options \['scenery'\]"):
        diagnosing.reset()


EASY = {**EASY_FAULTS, "decision_period": 0.5, "task": "declare"}


def evaluate(model: PPO, normalise: VecNormalize, n: int = 128) -> tuple[float, float]:
    """Mean episode reward and share of correct declarations of the (stochastic) policy."""
    venv = RoverFDIRSB3VecEnv(num_envs=n, **EASY)
    venv.seed(10_000)
    obs = venv.reset()
    totals = np.zeros(n)
    finished = np.zeros(n, dtype=bool)
    correct = np.zeros(n, dtype=bool)
    while not finished.all():
        actions, _ = model.predict(normalise.normalize_obs(obs), deterministic=False)
        obs, rewards, dones, infos = venv.step(actions)
        totals += np.where(finished, 0.0, rewards)
        for env in np.flatnonzero(dones & ~finished):
            correct[env] = infos[env]["outcome"] == "correct"
        finished |= dones
    return float(totals.mean()), float(correct.mean())


def test_ppo_learns_to_declare_through_the_batched_env() -> None:
    """A few thousand PPO steps on large step faults of three classes beat the initial policy
    (``declare``, with a wait prior of 3, as ``training.reinforcement`` sets one)."""
    torch.manual_seed(0)
    venv = VecNormalize(RoverFDIRSB3VecEnv(num_envs=16, **EASY), norm_reward=False)
    venv.seed(0)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=32,
        batch_size=256,
        n_epochs=8,
        learning_rate=1e-3,
        seed=0,
        device="cpu",
    )
    with torch.no_grad():
        model.policy.action_net.bias[0] += 3.0
    model.set_logger(Logger(folder=None, output_formats=[]))  # no SB3-<date> temp folder
    reward_before, accuracy_before = evaluate(model, venv)
    model.learn(8192)
    reward_after, accuracy_after = evaluate(model, venv)
    assert reward_after > reward_before + 0.5, (reward_before, reward_after)
    assert accuracy_after > accuracy_before + 0.1, (accuracy_before, accuracy_after)


def diagnosis_accuracy(model: PPO, normalise: VecNormalize, n: int = 64) -> float:
    """Share of the steps after an onset at which the greedy policy names the fault."""
    venv = RoverFDIRSB3VecEnv(num_envs=n, **{**EASY, "task": "diagnose"})
    venv.seed(10_000)
    obs = venv.reset()
    right = faulty = 0
    for _ in range(10):  # one 5 s episode each
        actions, _ = model.predict(normalise.normalize_obs(obs), deterministic=True)
        obs, _, _, infos = venv.step(actions)
        outcomes = [info["outcome"] for info in infos]
        right += outcomes.count("correct")
        faulty += sum(o in ("correct", "wrong_class", "undetected") for o in outcomes)
    return right / faulty


def test_ppo_learns_to_diagnose_from_reward_alone() -> None:
    """``diagnose`` with SB3's PPO and gamma 0 (the task's): no prior, no cloning."""
    torch.manual_seed(0)
    venv = VecNormalize(
        RoverFDIRSB3VecEnv(num_envs=16, **{**EASY, "task": "diagnose"}), norm_reward=False
    )
    venv.seed(0)
    model = PPO("MlpPolicy", venv, n_steps=32, gamma=0.0, seed=0, device="cpu")
    model.set_logger(Logger(folder=None, output_formats=[]))
    before = diagnosis_accuracy(model, venv)
    model.learn(16_384)
    after = diagnosis_accuracy(model, venv)
    assert after > before + 0.3 and after > 0.5, (before, after)


def test_gymnasium_vector_wrappers_take_the_native_env() -> None:
    """NEXT_STEP autoreset, Gymnasium's default, is what its vector wrappers expect."""
    from gymnasium.wrappers.vector import NormalizeObservation, RecordEpisodeStatistics

    envs = RecordEpisodeStatistics(NormalizeObservation(make_vec(3, **SHORT)))
    envs.reset(seed=0)
    for _ in range(30):  # to the 3 s horizon
        observations, _, _, truncated, infos = envs.step(np.zeros(3, dtype=np.int64))
    assert truncated.all() and np.isfinite(observations).all()
    assert np.array_equal(infos["episode"]["l"], [30, 30, 30])
    observations, rewards, _, truncated, _ = envs.step(np.ones(3, dtype=np.int64))
    assert not truncated.any() and (rewards == 0).all()  # the autoreset step


def test_async_vector_env_forks_safely() -> None:
    """``make_vec(..., vectorization_mode="async")`` forks its workers, here from a process that
    has stepped a vector env on two kernel threads first (numba's OpenMP layer, which the kernels
    no longer use, aborted such children).  A fresh interpreter, so that is known to be so."""
    script = (
        "import gymnasium as gym, numpy as np, rover_fdir_env\n"
        "if __name__ == '__main__':\n"
        "    rover_fdir_env.set_num_threads(2)\n"
        "    warm = gym.make_vec('RoverFDIR-v0', 4, vectorization_mode='vector_entry_point')\n"
        "    warm.reset(seed=1)\n"
        "    warm.step(np.zeros(4, dtype=np.int64))\n"
        "    envs = gym.make_vec('RoverFDIR-v0', num_envs=2, vectorization_mode='async',\n"
        "                        duration=2.0, onset=(1.0, 1.5))\n"
        "    envs.reset(seed=0)\n"
        "    for _ in range(12):\n"
        "        obs, *_ = envs.step(np.zeros(2, dtype=np.int64))\n"
        "    envs.close()\n"
        "    print(obs.shape)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == f"(2, {N_NOISY})"
