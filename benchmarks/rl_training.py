"""RL from the env's reward: env-only steps/s, training steps/s and the env's share, the curve.

    python benchmarks/rl_training.py                     # easy sampler, 2M steps (minutes)
    python benchmarks/rl_training.py --quick             # 200k steps
    python benchmarks/rl_training.py --sampler training
    python benchmarks/rl_training.py --algorithm ppo     # PPO in place of the preset's DQN
    python benchmarks/rl_training.py --observation residuals  # one step's residuals

``training.presets.FROM_REWARD`` (256 envs, ``task="diagnose"``, gamma 0, no cloning and no
prior; DQN unless ``--algorithm ppo``, then with ``FROM_REWARD_PPO``'s settings; observing the
residuals' causal window features unless ``--observation`` says otherwise) learns on
``RoverFDIR-v0``; at checkpoints along the way the greedy policy is scored on held-out episodes
(a seed no training episode uses) by the benchmark's metrics
(``training.metrics.evaluate``; the per-step decision is the policy's argmax, no threshold),
with the Wilson 95 % interval.  The env's share of the training time is the time spent inside the
env's ``step`` over the wall time of ``learn`` (scoring the checkpoints included), in the same
run as an env-only loop of the same batch.  The curve is also drawn to ``--plot``.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import matplotlib.figure
import matplotlib.ticker
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from classifiers.policies import ObservationNormaliser, PolicyIsolator
from rover_fdir_env.envs.sb3 import RoverFDIRSB3VecEnv
from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT
from rover_fdir_env.observations import OBSERVATIONS
from rover_fdir_env.plots import save_figure
from training.datasets import DatasetConfig, generate_dataset, regenerate_arrays
from training.metrics import evaluate
from training.operating_point import episode_records
from training.presets import EASY_SAMPLER, FROM_REWARD, FROM_REWARD_PPO, TRAIN_SAMPLER
from training.reinforcement import RLConfig, train_policy

SAMPLERS = {"easy": EASY_SAMPLER, "training": TRAIN_SAMPLER}
TEST_SEED = 7_777_777  # no training episode is drawn from it


class Curve(BaseCallback):
    """Scores the greedy policy on the test episodes at each checkpoint, and times the env."""

    def __init__(self, checkpoints: np.ndarray, test, config: RLConfig) -> None:
        super().__init__()
        self.checkpoints, self.test, self.config = list(checkpoints), test, config
        self.points: list[tuple[int, dict]] = []
        self.env_seconds = 0.0
        self.started = time.perf_counter()

    def _on_training_start(self) -> None:
        env = self.training_env.unwrapped  # the RoverFDIRSB3VecEnv under the wrappers
        step_wait = env.step_wait

        def timed_step_wait():
            start = time.perf_counter()
            try:
                return step_wait()
            finally:
                self.env_seconds += time.perf_counter() - start

        env.step_wait = timed_step_wait
        self.started = time.perf_counter()

    def _on_step(self) -> bool:
        if self.checkpoints and self.num_timesteps >= self.checkpoints[0]:
            self.checkpoints.pop(0)
            wall = time.perf_counter() - self.started
            normaliser = ObservationNormaliser.from_running(
                self.training_env.obs_rms, self.training_env.clip_obs
            )
            score = isolation(self.config.isolator(self.model, normaliser), self.test)
            self.points.append((self.num_timesteps, score))
            low, high = score["ci95"]
            print(
                f"{self.num_timesteps:>10,} {self.num_timesteps / wall:>12,.0f} "
                f"{self.env_seconds / wall:>10.1%} {score['accuracy']:>9.3f} "
                f"{f'[{low:.3f}, {high:.3f}]':>15}  (n_faulty {score['n_faulty']}, "
                f"false-alarm episodes {score['false_alarm_rate']:.3f})",
                flush=True,
            )
        return True


def env_only_steps_per_second(sampler, num_envs: int, observation: str, steps: int = 200) -> float:
    venv = RoverFDIRSB3VecEnv(num_envs=num_envs, sampler=sampler, observation=observation)
    venv.seed(0)
    venv.reset()
    actions = np.zeros(num_envs, dtype=np.int64)
    start = time.perf_counter()
    for _ in range(steps):
        venv.step(actions)
    return steps * num_envs / (time.perf_counter() - start)


def isolation(isolator: PolicyIsolator, test) -> dict:
    probabilities = isolator.action_probabilities(test.residuals)
    greedy = probabilities.argmax(axis=-1)
    names = np.array((NO_FAULT, *FAULT_CLASSES))
    metrics = evaluate(episode_records(test, names[greedy]))
    return {
        "accuracy": metrics["isolation_accuracy"],
        "ci95": metrics["isolation_accuracy_ci95"],
        "false_alarm_rate": metrics["false_alarm_rate"],
        "n_faulty": metrics["n_faulty"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="200k steps instead of 2M")
    parser.add_argument("--sampler", choices=tuple(SAMPLERS), default="easy")
    parser.add_argument("--algorithm", choices=("dqn", "ppo"), default=FROM_REWARD.algorithm)
    parser.add_argument(
        "--observation", choices=OBSERVATIONS, help="default: the preset's (FROM_REWARD: features)"
    )
    parser.add_argument("--test-episodes", type=int, default=512)
    parser.add_argument("--plot", type=Path, default=Path("out/rl_training.png"))
    args = parser.parse_args()
    sampler = SAMPLERS[args.sampler]
    preset = FROM_REWARD_PPO if args.algorithm == "ppo" else FROM_REWARD
    total = 200_000 if args.quick else preset.total_timesteps
    preset = dataclasses.replace(
        preset, total_timesteps=int(total), observation=args.observation or preset.observation
    )
    checkpoints = np.unique(np.geomspace(total / 16, total, 5).round(-4).astype(int))

    with tempfile.TemporaryDirectory() as folder:
        config = DatasetConfig(
            sampler=sampler, n_episodes=args.test_episodes, seed=TEST_SEED, scenarios_only=True
        )
        generate_dataset(folder, config, progress=False)
        test = regenerate_arrays(folder)

    env_rate = env_only_steps_per_second(sampler, preset.num_envs, preset.observation)
    print(f"sampler {args.sampler}; {len(test.residuals)} test episodes (seed {TEST_SEED})")
    print(f"env only, {preset.num_envs} envs, {preset.observation}: {env_rate:,.0f} steps/s")
    print(
        f"{'steps':>10} {args.algorithm.upper() + ' steps/s':>12} {'env share':>10} "
        f"{'accuracy':>9} {'95 % CI':>15}"
    )
    curve = Curve(checkpoints, test, preset)
    train_policy(sampler, preset, progress=False, callbacks=[curve])
    curve = curve.points

    figure = matplotlib.figure.Figure(figsize=(6, 4))
    axis = figure.subplots()
    xs = [steps for steps, _ in curve]
    ys = [score["accuracy"] for _, score in curve]
    lows = [score["ci95"][0] for _, score in curve]
    highs = [score["ci95"][1] for _, score in curve]
    axis.fill_between(xs, lows, highs, alpha=0.3)
    axis.plot(xs, ys, "o-")
    axis.set_xscale("log")
    axis.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # no crowded minor labels
    axis.set_xlabel(f"{args.algorithm.upper()} steps")
    axis.set_ylabel("isolation accuracy (greedy)")
    axis.set_title(f"{args.algorithm.upper()} from reward, diagnose task, {args.sampler} sampler")
    axis.grid(alpha=0.3)
    save_figure(figure, args.plot)
    print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
