"""RoverFDIR-v0 throughput: the env layers against the bare kernel they wrap, in one run.

For each batch size (64 and 1024 envs) it times

* the bare kernel: ``RoverBatch.advance`` + ``ResidualSuite.advance`` over ``decision_period / dt``
  steps, no env around them (the floor);
* the native vector env (``make_vec(..., vectorization_mode="vector_entry_point")``), observing
  the residuals (the default) and their causal window features (``observation="features"``);
* gymnasium's ``SyncVectorEnv`` of single envs;

and the single env once.  Every env keeps watching (action 0), so episodes end at the horizon and
autoreset as training would see them; ``--declare-rate`` makes a share of steps declare instead
(each declaration ends an episode, so resets dominate at high rates).  It prints env steps/s,
simulated seconds/s and each layer's rate against the kernel's; the target is a native overhead
below 30 %.  Run with ``NUMBA_NUM_THREADS`` set to the cores you mean to use.

    python benchmarks/env_throughput.py [--quick] [--declare-rate 0.0]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import rover_fdir_env  # noqa: F401  (registers RoverFDIR-v0)
from rover_fdir_env import ResidualSuite, ScenarioSampler, get_num_threads
from rover_fdir_env.envs import RoverFDIRVectorEnv
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.timing import KERNEL_STEP

DECISION_PERIOD = 0.1  # s: 10 kernel steps per env step
BATCH_SIZES = (64, 1024)


def timed(step: Callable[[], None], min_seconds: float, min_calls: int) -> float:
    """Seconds per call of ``step`` after one warm-up call."""
    step()
    calls, start = 0, time.perf_counter()
    while calls < min_calls or time.perf_counter() - start < min_seconds:
        step()
        calls += 1
    return (time.perf_counter() - start) / calls


def bare_kernel(n_envs: int) -> Callable[[], None]:
    """One decision period of ``n_envs`` rovers and their suite, nothing else."""
    env = RoverFDIRVectorEnv(1, decision_period=DECISION_PERIOD)  # the env's own suite config
    sampler = ScenarioSampler(env.sampler_config)
    scenarios = [sampler.sample(seed) for seed in range(n_envs)]
    rovers = RoverBatch(scenarios, dt=KERNEL_STEP)
    suite = ResidualSuite(env._batch.rover.suite.config, n_envs=n_envs)
    suite.reset(
        rovers.states,
        rovers.measured_outputs,
        parameters=np.stack([s.parameters.to_vector() for s in scenarios]),
    )
    steps = round(DECISION_PERIOD / KERNEL_STEP)

    def step() -> None:
        measured = rovers.advance(steps)
        suite.advance(measured.inputs, measured.outputs, measured.rates)

    return step


def vector_step(envs: gym.vector.VectorEnv, declare_rate: float) -> Callable[[], None]:
    rng = np.random.default_rng(0)
    n = envs.num_envs
    envs.reset(seed=0)

    def step() -> None:
        actions = np.where(rng.random(n) < declare_rate, rng.integers(1, 21, n), 0)
        envs.step(actions)

    return step


def single_step(declare_rate: float) -> Callable[[], None]:
    env = gym.make("RoverFDIR-v0", decision_period=DECISION_PERIOD)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step() -> None:
        action = int(rng.integers(1, 21)) if rng.random() < declare_rate else 0
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()

    return step


def report(label: str, n_envs: int, seconds_per_call: float, kernel: float | None) -> None:
    steps_per_second = n_envs / seconds_per_call
    ratio = "" if kernel is None else f"{kernel / seconds_per_call:9.2f}x"
    overhead = "" if kernel is None else f"{seconds_per_call / kernel - 1.0:+9.1%}"
    print(
        f"{label:<26}{n_envs:>6}{steps_per_second:>14,.0f}"
        f"{steps_per_second * DECISION_PERIOD:>14,.0f}{ratio:>11}{overhead:>11}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter timings (smoke test)")
    parser.add_argument(
        "--declare-rate",
        type=float,
        default=0.0,
        help="share of env steps that declare a (random) class",
    )
    args = parser.parse_args()
    min_seconds, min_calls = (0.3, 3) if args.quick else (2.0, 10)
    print(
        f"RoverFDIR-v0 throughput, decision period {DECISION_PERIOD} s "
        f"({round(DECISION_PERIOD / KERNEL_STEP)} kernel steps), "
        f"kernel threads {get_num_threads()}, "
        f"declare rate {args.declare_rate}"
    )
    print(f"{'':<26}{'envs':>6}{'env steps/s':>14}{'sim s/s':>14}{'vs kernel':>11}{'overhead':>11}")
    for n_envs in BATCH_SIZES:
        kernel = timed(bare_kernel(n_envs), min_seconds, min_calls)
        report("bare kernel", n_envs, kernel, None)
        native = make_native(n_envs)
        report(
            "native vector env",
            n_envs,
            timed(vector_step(native, args.declare_rate), min_seconds, min_calls),
            kernel,
        )
        featured = make_native(n_envs, observation="features")
        report(
            "  observing features",
            n_envs,
            timed(vector_step(featured, args.declare_rate), min_seconds, min_calls),
            kernel,
        )
        sync = SyncVectorEnv(
            [lambda: gym.make("RoverFDIR-v0", decision_period=DECISION_PERIOD)] * n_envs,
            autoreset_mode=AutoresetMode.SAME_STEP,
        )
        report(
            "gymnasium SyncVectorEnv",
            n_envs,
            timed(vector_step(sync, args.declare_rate), min_seconds, 2),
            kernel,
        )
    report("single env", 1, timed(single_step(args.declare_rate), min_seconds, 100), None)


def make_native(n_envs: int, observation: str = "residuals") -> gym.vector.VectorEnv:
    return gym.make_vec(
        "RoverFDIR-v0",
        num_envs=n_envs,
        vectorization_mode="vector_entry_point",
        decision_period=DECISION_PERIOD,
        observation=observation,
    )


if __name__ == "__main__":
    main()
