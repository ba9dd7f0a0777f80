"""RoverFDIR-v0, the single env: API checks, determinism, rewards, sanitising, pickling, render."""

from __future__ import annotations

import math
import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import rover_fdir_env  # noqa: F401  (registers RoverFDIR-v0)
from rover_fdir_env import Fault, Scenario, SensorNoise
from rover_fdir_env.envs import OBSERVATION_BOUND, DeclareReward, DiagnoseReward, RoverFDIREnv
from rover_fdir_env.fault_classes import FAULT_CLASSES
from rover_fdir_env.observations import sanitise
from rover_fdir_env.scenarios import SamplerConfig

from support import EXACT_NAMES, NOISY_NAMES

SHORT = {"duration": 4.0, "onset": (1.0, 3.0)}


def declare(name: str) -> int:
    """The action that declares a fault class."""
    return 1 + FAULT_CLASSES.index(name)


def rollout(env: gym.Env, seed: int, n_steps: int, action_seed: int = 0) -> list:
    """Observations, rewards, flags and infos of ``n_steps`` mostly-watching random steps."""
    rng = np.random.default_rng(action_seed)
    obs, info = env.reset(seed=seed)
    record = [(obs, info)]
    for _ in range(n_steps):
        action = 0 if rng.random() < 0.97 else int(rng.integers(1, env.action_space.n))
        obs, reward, terminated, truncated, info = env.step(action)
        record.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            obs, info = env.reset()
            record.append((obs, info))
    return record


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"window": 3, "noise_level": 0.0},
        {"decision_period": 0.5, **SHORT},
        {"task": "declare"},
        {"task": "declare", "window": 2, "wrong_class_ends": False, **SHORT},
        {"observation": "features"},
        {"task": "declare", "observation": "features", **SHORT},
    ],
)
def test_gymnasium_env_checker_passes_without_warnings(kwargs: dict, recwarn) -> None:
    check_env(gym.make("RoverFDIR-v0", **kwargs).unwrapped)
    assert [str(w.message) for w in recwarn] == []


@pytest.mark.parametrize("observation", ["residuals", "features"])
def test_sb3_env_checker_passes_without_warnings(observation: str, recwarn) -> None:
    sb3_check_env(RoverFDIREnv(observation=observation), warn=True)
    assert [str(w.message) for w in recwarn] == []


def test_spaces_names_and_make_kwargs(recwarn) -> None:
    env = gym.make(
        "RoverFDIR-v0",
        sampler={"noise_level": 0.0},
        decision_period=0.2,
        window=2,
        mismatch_level=0.0,
        false_alarm_cost=3.0,
    )
    base = env.unwrapped
    assert base.decision_period == 0.2 and base.window == 2 and base.task == "diagnose"
    assert base.sampler_config == SamplerConfig(noise_level=0.0, mismatch_level=0.0)
    assert base.reward_config == DiagnoseReward(false_alarm_cost=3.0)
    declaring = gym.make("RoverFDIR-v0", task="declare", false_alarm_penalty=3.0).unwrapped
    assert declaring.reward_config == DeclareReward(false_alarm_penalty=3.0)
    assert declaring.residual_names == (*NOISY_NAMES, "task.time_to_go_s")
    assert env.action_space == gym.spaces.Discrete(1 + len(FAULT_CLASSES))
    n_exact = len(EXACT_NAMES)
    assert env.observation_space.shape == (len(base.residual_names),) == (2 * n_exact,)
    assert env.observation_space.dtype == np.float32
    assert base.residual_names[n_exact] == "output.position_x:measured-forward@-0"
    assert base.residual_names[0] == "output.position_x:measured-forward@-1"
    single = gym.make("RoverFDIR-v0").unwrapped
    assert single.residual_names == NOISY_NAMES
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step(0)  # through the passive checker
    assert obs.dtype == np.float32
    assert [str(w.message) for w in recwarn] == []
    config = SamplerConfig(noise_level=0.5)
    assert gym.make("RoverFDIR-v0", sampler=config, duration=40.0).unwrapped.sampler_config == (
        SamplerConfig(noise_level=0.5, duration=40.0)
    )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"profiles": ("step", "spike")}, "SamplerConfig.profiles"),
        ({"decision_period": -0.1}, "decision_period"),
        ({"decision_period": 0.015}, "decision_period"),
        ({"decision_period": 0.3, "duration": 1.0, "onset": (1.0, 0.5)}, "onset"),
        ({"decision_period": 0.7}, "multiple of the decision period"),
        ({"no_fault_probability": 1.2}, "no_fault_probability"),
        ({"disturbance_probability": -0.5}, "disturbance_probability"),
        ({"window": 0}, "window"),
        ({"window": 41, **SHORT}, "window must be at most the episode's 40 decision steps"),
        ({"decision_period": np.bool_(True)}, "decision_period"),
        ({"observation": "images"}, "observation must be one of residuals, features"),
        ({"task": "declare", "wrong_class_penalty": -1.0}, "DeclareReward.wrong_class_penalty"),
        ({"task": "declare", "wrong_class_ends": 1}, "DeclareReward.wrong_class_ends"),
        ({"false_alarm_cost": math.inf}, "DiagnoseReward.false_alarm_cost"),
        ({"wrong_class_penalty": 1.0}, "for task='diagnose'"),
        ({"reward": {"bonus": 1.0}}, "DiagnoseReward keys"),
        ({"reward": DeclareReward()}, "reward"),
        ({"task": "classify"}, "task must be one of diagnose, declare"),
        ({"sampler": {"noise": 1.0}}, "SamplerConfig keys"),
        ({"noise": 1.0}, "unknown RoverFDIR options"),
    ],
)
def test_bad_kwargs_are_refused_at_construction(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        gym.make("RoverFDIR-v0", **kwargs)


def test_unknown_render_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="render_mode"):
        RoverFDIREnv(render_mode="human")


def test_same_seed_same_rollout_bit_for_bit() -> None:
    kwargs = {"decision_period": 0.2, **SHORT}
    first = rollout(gym.make("RoverFDIR-v0", **kwargs), seed=5, n_steps=80)
    again = rollout(gym.make("RoverFDIR-v0", **kwargs), seed=5, n_steps=80)
    other = rollout(gym.make("RoverFDIR-v0", **kwargs), seed=6, n_steps=80)
    assert len(first) == len(again)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]
    assert any(not np.array_equal(a[0], b[0]) for a, b in zip(first, other, strict=False))
    assert first[0][1] != other[0][1] or first[1][0].tobytes() != other[1][0].tobytes()


def test_info_carries_the_label() -> None:
    env = RoverFDIREnv(**SHORT)
    fault = Fault("input", "voltage_left", 1.0, onset=2.0, profile="ramp")
    _, info = env.reset(options={"scenario": Scenario(faults=(fault,), duration=4.0)})
    assert info == {
        "fault_class": "input.voltage_left",
        "fault_onset": 2.0,
        "fault_profile": "ramp",
        "time": 0.0,
        "outcome": "start",
        "non_finite": 0,
        "clipped": 0,
    }
    _, info = env.reset(options={"scenario": Scenario(duration=4.0)})
    assert info["fault_class"] == "no_fault" and info["fault_profile"] == "none"
    assert info["fault_onset"] == math.inf
    paired = Fault("process", "torque_2", 0.05, onset=1.0)
    _, info = env.reset(options={"scenario": Scenario(faults=(paired,), duration=4.0)})
    assert info["fault_class"] == "process.torque_left"  # merged mode


def run_to(env: RoverFDIREnv, time: float, action: int = 0, start: float = 0.0) -> float:
    """Step with ``action`` from the observation at ``start`` to the one at ``time`` [s];
    returns the rewards' sum."""
    total = 0.0
    for _ in range(round((time - start) / env.unwrapped.decision_period)):
        _, reward, terminated, truncated, _ = env.step(action)
        assert not terminated and not truncated
        total += reward
    return total


FAULTY = Scenario(faults=(Fault("output", "accel_x", 0.5, onset=2.0),), duration=6.0)


def test_declare_rewards_and_episode_end() -> None:
    weights = DeclareReward()
    env = RoverFDIREnv(task="declare", decision_period=0.5, duration=6.0, onset=(1.0, 5.0))

    env.reset(options={"scenario": FAULTY})
    paid = run_to(env, 3.0)  # one second of delay, paid as it accrues
    assert paid == pytest.approx(-weights.delay_penalty * 1.0)
    obs, reward, terminated, truncated, info = env.step(declare("output.accel_x"))
    assert terminated and not truncated and info["outcome"] == "correct"
    assert reward == weights.correct_bonus and info["time"] == pytest.approx(3.0)
    assert obs[-1] == pytest.approx(3.0)  # time to go
    with pytest.raises(gym.error.ResetNeeded):
        env.step(0)

    env.reset(options={"scenario": FAULTY})
    assert run_to(env, 2.0) == 0.0  # the observation at t = 2 s already holds the fault
    *_, reward, terminated, _, info = env.step(declare("output.accel_x"))
    assert info["outcome"] == "correct" and reward == weights.correct_bonus

    env.reset(options={"scenario": FAULTY})
    run_to(env, 1.5)
    _, reward, terminated, _, info = env.step(declare("output.accel_x"))
    assert terminated and info["outcome"] == "false_alarm"
    assert reward == -weights.false_alarm_penalty

    env.reset(options={"scenario": FAULTY})
    run_to(env, 4.0)
    _, reward, terminated, _, info = env.step(declare("input.voltage_right"))
    assert terminated and info["outcome"] == "wrong_class"
    assert reward == -weights.wrong_class_penalty

    env.reset(options={"scenario": FAULTY})
    paid = run_to(env, 5.5)
    _, reward, terminated, truncated, info = env.step(0)
    # the horizon ends the task: terminated, so a learner does not bootstrap past the penalty
    assert terminated and not truncated and info["outcome"] == "missed"
    assert paid + reward == pytest.approx(-weights.missed_fault_penalty - weights.delay_penalty * 4)
    assert info["time"] == pytest.approx(6.0)

    clean = Scenario(duration=6.0)
    env.reset(options={"scenario": clean})
    assert run_to(env, 5.5) == 0.0
    _, reward, terminated, truncated, info = env.step(0)
    assert terminated and not truncated and info["outcome"] == "no_alarm" and reward == 0.0
    env.reset(options={"scenario": clean})
    _, reward, _, _, info = env.step(declare("output.yaw"))
    assert info["outcome"] == "false_alarm" and reward == -weights.false_alarm_penalty


def test_declare_can_let_a_wrong_class_go_on() -> None:
    env = gym.make(
        "RoverFDIR-v0",
        task="declare",
        decision_period=0.5,
        duration=6.0,
        onset=(1.0, 5.0),
        reward=DeclareReward(correct_bonus=2.0, delay_penalty=0.5, wrong_class_ends=False),
    )
    env.reset(options={"scenario": FAULTY})
    run_to(env, 2.5)
    _, reward, terminated, _, info = env.step(declare("input.voltage_left"))
    assert not terminated and info["outcome"] == "wrong_class"
    assert reward == pytest.approx(-0.5 - 0.5 * 0.5)  # the penalty, and the delay goes on
    assert info["time"] == pytest.approx(3.0)
    *_, reward, terminated, _, info = env.step(declare("output.accel_x"))
    assert terminated and info["outcome"] == "correct" and reward == 2.0
    # A wrong class declared at the last step pays its penalty beside the missed fault's.
    env.reset(options={"scenario": FAULTY})
    run_to(env, 5.5)
    *_, reward, terminated, _, info = env.step(declare("input.voltage_left"))
    assert terminated and info["outcome"] == "missed" and info["time"] == pytest.approx(6.0)
    assert reward == pytest.approx(-0.5 - 0.5 * 0.5 - 1.0)  # wrong class, delay, missed


def test_diagnose_pays_every_step_for_its_outcome() -> None:
    weights = DiagnoseReward()
    env = RoverFDIREnv(decision_period=0.5, duration=6.0, onset=(1.0, 5.0))
    env.reset(options={"scenario": FAULTY})
    assert run_to(env, 1.5) == 0.0  # "no fault" before the onset: quiet
    _, reward, _, _, info = env.step(declare("output.yaw"))
    assert info["outcome"] == "false_alarm" and reward == -weights.false_alarm_cost
    _, reward, _, _, info = env.step(0)  # t = 2 s: the observation holds the fault
    assert info["outcome"] == "undetected" and reward == -weights.undetected_cost
    _, reward, _, _, info = env.step(declare("output.yaw"))
    assert info["outcome"] == "wrong_class" and reward == -weights.wrong_class_cost
    assert run_to(env, 5.5, declare("output.accel_x"), start=3.0) == pytest.approx(
        5 * weights.right_class_reward
    )
    _, reward, terminated, truncated, info = env.step(declare("output.accel_x"))
    assert truncated and not terminated and info["outcome"] == "correct"
    assert reward == weights.right_class_reward and info["time"] == pytest.approx(6.0)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(0)


def test_a_fault_that_has_ended_no_longer_acts() -> None:
    """``Fault.duration`` ends a fault (as in the datasets' labels): after it "no fault" is
    right again, and the declare task's delay stops accruing."""
    ended = Scenario(
        faults=(Fault("output", "accel_x", 0.5, onset=2.0, duration=1.5),), duration=6.0
    )
    env = RoverFDIREnv(decision_period=0.5, duration=6.0, onset=(1.0, 5.0))
    env.reset(options={"scenario": ended})
    run_to(env, 2.0)
    assert env.step(0)[-1]["outcome"] == "undetected"  # t = 2 s, the fault acts
    run_to(env, 3.5, start=2.5)
    _, reward, *_, info = env.step(0)  # t = 3.5 s: its end
    assert info["outcome"] == "quiet" and reward == 0.0
    assert env.step(declare("output.accel_x"))[-1]["outcome"] == "false_alarm"

    weights = DeclareReward()
    env = RoverFDIREnv(task="declare", decision_period=0.5, duration=6.0, onset=(1.0, 5.0))
    env.reset(options={"scenario": ended})
    paid = run_to(env, 5.5)
    _, reward, terminated, _, info = env.step(0)
    assert terminated and info["outcome"] == "no_alarm" and reward == 0.0
    assert paid == pytest.approx(-weights.delay_penalty * 1.5)  # while it acted, no more


def test_declare_time_to_go_stays_in_its_space_in_long_episodes() -> None:
    env = gym.make("RoverFDIR-v0", task="declare", duration=1200.0, decision_period=1.0)
    space = env.observation_space
    assert space.low[-1] == 0.0 and space.high[-1] == 3600.0
    assert space.high[0] == OBSERVATION_BOUND  # the residuals keep their bound
    obs, _ = env.reset(seed=0)
    assert obs[-1] == 1200.0 and space.contains(obs)
    assert space.contains(env.step(0)[0])


def test_boolean_actions_are_refused_as_by_the_vector_env() -> None:
    env = RoverFDIREnv(**SHORT)
    env.reset(seed=0)
    for action in (True, np.bool_(True)):
        with pytest.raises(ValueError, match="action must be an integer"):
            env.step(action)
    env.step(np.int64(1))


def test_numpy_scalars_are_numbers_to_the_checks() -> None:
    """What a tuner or a numpy grid hands over (np.float32, np.int64) is taken like a float or
    an int, and gives the env the plain numbers would."""
    plain = RoverFDIREnv(decision_period=0.5, false_alarm_cost=0.25, n_waypoints=(4, 5), **SHORT)
    numpy = RoverFDIREnv(
        decision_period=np.float32(0.5),
        false_alarm_cost=np.float32(0.25),
        n_waypoints=(np.int64(4), np.int64(5)),
        **SHORT,
    )
    assert rollout(plain, 3, 10)[-1][0].tobytes() == rollout(numpy, 3, 10)[-1][0].tobytes()


def test_forced_scenarios_are_checked() -> None:
    env = RoverFDIREnv(decision_period=0.5, **SHORT)
    with pytest.raises(ValueError, match="multiple of the decision period"):
        env.reset(options={"scenario": Scenario(duration=4.2)})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"scenery": Scenario()})
    with pytest.raises(ValueError, match="Scenario"):
        env.reset(options={"scenario": "paper case 1"})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(21)


def test_sanitise_clips_and_counts() -> None:
    raw = np.array([[0.5, np.nan, np.inf, -np.inf, 2e3, -5e4, -3.0]])
    values, non_finite, clipped = sanitise(raw)
    bound = OBSERVATION_BOUND
    np.testing.assert_array_equal(values[0], [0.5, bound, bound, -bound, bound, -bound, -3.0])
    assert values.dtype == np.float32 and non_finite[0] == 3 and clipped[0] == 2
    # rows within the bound (the usual case, a shorter path) and a row with NaN beside them
    within = np.array([[0.5, -bound, bound], [1e-30, 0.0, -7.25]])
    for raw, expected in ((within, [0, 0]), (np.vstack([within, [[np.nan, 0.0, 1.0]]]), [0, 0, 1])):
        values, non_finite, clipped = sanitise(raw)
        np.testing.assert_array_equal(values[: len(within)], within.astype(np.float32))
        np.testing.assert_array_equal(non_finite, expected)
        np.testing.assert_array_equal(clipped, np.zeros(len(raw)))
        assert non_finite.dtype == clipped.dtype == np.int64


def test_observation_is_the_residual_mean_over_the_decision_period() -> None:
    """Against an independent whole-episode simulation of the same scenario: each observation is
    the mean of the 100 Hz residuals over the 0.2 s that ended at it."""
    from rover_fdir_env.simulation import simulate_batch

    scenario = Scenario(
        faults=(Fault("output", "gyro_z", 0.05, onset=1.0),),
        duration=4.0,
        noise=SensorNoise.realistic(),
        seed=5,
    )
    env = RoverFDIREnv(noise_level=1.0, decision_period=0.2, **SHORT)
    env.reset(options={"scenario": scenario})
    run = simulate_batch([scenario])[0]
    for decision in range(1, 15):
        obs, *_ = env.step(0)
        block = run.residuals[(decision - 1) * 20 : decision * 20]
        np.testing.assert_allclose(obs, block.mean(axis=0), rtol=1e-5, atol=1e-6)


def test_infeasible_invsim_stays_finite_and_flags_clipping() -> None:
    """A 10 m/s^2 accel_x bias asks InvSim for more torque than the motors have."""
    env = RoverFDIREnv(noise_level=1.0, decision_period=0.5, duration=10.0, onset=(1.0, 5.0))
    bias = Fault("output", "accel_x", 10.0, onset=1.0)
    env.reset(
        options={"scenario": Scenario(faults=(bias,), duration=10.0, noise=SensorNoise.realistic())}
    )
    converged = []
    for _ in range(20):
        obs, reward, *_, info = env.step(0)
        assert np.all(np.isfinite(obs)) and np.all(np.abs(obs) <= OBSERVATION_BOUND)
        assert math.isfinite(reward) and info["non_finite"] == 0
        converged.append(env._batch.rover.suite.last_diagnostics[0, 0, 1])
    assert min(converged) == 0.0  # the IMU InvSim said it could not match


def test_env_pickles_and_carries_on_identically() -> None:
    env = RoverFDIREnv(decision_period=0.2, **SHORT)
    env.reset(seed=11)
    for _ in range(5):
        env.step(0)
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(12):
        a = env.step(0)
        b = clone.step(0)
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]
        if a[2] or a[3]:
            break
    np.testing.assert_array_equal(env.reset()[0], clone.reset()[0])
    assert env.scenario == clone.scenario


def test_window_stacks_the_latest_observations() -> None:
    single = RoverFDIREnv(decision_period=0.2, noise_level=0.0, **SHORT)
    stacked = RoverFDIREnv(decision_period=0.2, noise_level=0.0, window=3, **SHORT)
    history = [single.reset(seed=2)[0]] * 3
    obs, _ = stacked.reset(seed=2)
    np.testing.assert_array_equal(obs, np.zeros(3 * len(EXACT_NAMES), dtype=np.float32))
    for _ in range(6):
        history.append(single.step(0)[0])
        obs = stacked.step(0)[0]
        np.testing.assert_array_equal(obs, np.concatenate(history[-3:]))


def test_rgb_array_render() -> None:
    env = gym.make("RoverFDIR-v0", render_mode="rgb_array", decision_period=0.5, **SHORT)
    env.reset(seed=0)
    for _ in range(4):
        env.step(0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] > 200 and frame.shape[1] > 400 and frame.std() > 10.0
    assert pickle.loads(pickle.dumps(env.unwrapped)).render().shape == frame.shape
    assert frame.shape == (675, 1200, 3)  # legible at its own size


def test_frame_shows_no_ground_truth_before_the_onset() -> None:
    from rover_fdir_env.envs.rendering import frame_figure

    scenario = Scenario(faults=(Fault("input", "voltage_left", 1.0, onset=2.0),), duration=4.0)
    history = {"position": [(0.0, 0.0)], "time": [0.5], "residuals": [[0.0]]}
    names = ("input.voltage_left:invsim_imu-measured",)
    before = frame_figure(scenario, history, names, "input.voltage_left", 1.0)
    after = frame_figure(scenario, history, names, "input.voltage_left", 3.0)
    assert before.axes[0].get_title() == "t = 1.00 s    truth: no fault yet"
    assert after.axes[0].get_title() == "t = 3.00 s    truth: input.voltage_left since 2.00 s"
    assert not before.axes[3].lines[1:] and len(after.axes[3].lines) == 2  # the onset line
