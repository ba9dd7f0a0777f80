"""Benchmark: the memory of a real batch of noisy envs, built and stepped one 0.1 s decision.

Prints the peak resident set size after each phase (the scenarios drawn from the default sampler,
noisy, the batch of rovers and robust suites built, one decision period stepped),
beside what the interpreter and libraries take before any of it, and what the arrays alone
account for (``benchmarks/residual_suite.py`` prints those per env).  ``--env``: the whole
``RoverFDIR-v0`` vector env instead (reset, then three decisions), with its per-sub-env
generators, episode records and info arrays beside the batch.

    python benchmarks/batch_memory.py [--envs 100000] [--env]
"""

from __future__ import annotations

import argparse
import resource
import time

import gymnasium as gym
import numpy as np

from rover_fdir_env import SamplerConfig, ScenarioSampler, SuiteConfig
from rover_fdir_env.simulation import DiagnosedRover

DECISION_STEPS = 10  # 0.1 s


def peak_gib() -> float:
    """Peak resident set size of this process so far [GiB] (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=100_000, help="envs in the batch")
    parser.add_argument("--env", action="store_true", help="the whole vector env instead")
    args = parser.parse_args()
    if args.envs < 1:
        parser.error("--envs must be >= 1")
    if args.env:
        vector_env_memory(args.envs)
        return
    baseline = peak_gib()
    start = time.perf_counter()
    sampler = ScenarioSampler(SamplerConfig())  # noisy, as every env the project trains on
    scenarios = [sampler.sample(seed) for seed in range(args.envs)]
    drawn = time.perf_counter()
    after_scenarios = peak_gib()
    rover = DiagnosedRover(scenarios, SuiteConfig.for_measurements(True))
    built = time.perf_counter()
    after_build = peak_gib()
    measured, result = rover.advance(
        DECISION_STEPS, mean_block=DECISION_STEPS, every_state=False
    )  # as the env
    stepped = time.perf_counter()
    assert np.isfinite(result.residuals).all()
    state_bytes = (
        sum(
            a.nbytes
            for part in (rover.rovers, rover.suite)
            for a in vars(part).values()
            if isinstance(a, np.ndarray)
        )
        + rover.rovers.noise_streams.nbytes
    )
    returned = sum(a.nbytes for a in vars(measured).values()) + result.residuals.nbytes
    print(f"rover-fdir batch memory, {args.envs:,} noisy envs (default sampler)")
    print(f"  interpreter and libraries        {baseline:6.2f} GiB")
    print(f"  + scenarios      ({drawn - start:5.1f} s)      {after_scenarios:6.2f} GiB peak")
    print(f"  + batch built    ({built - drawn:5.1f} s)      {after_build:6.2f} GiB peak")
    print(f"  + one 0.1 s step ({stepped - built:5.1f} s)      {peak_gib():6.2f} GiB peak")
    print(
        f"  arrays: batch state {state_bytes / 2**30:.2f} GiB (noise drawn ahead included), "
        f"one step's buffers {returned / 2**30:.2f} GiB"
    )


def vector_env_memory(n_envs: int) -> None:
    """Peak resident memory of the native vector env: built and reset, then three decisions."""
    baseline = peak_gib()
    start = time.perf_counter()
    env = gym.make_vec("RoverFDIR-v0", num_envs=n_envs, vectorization_mode="vector_entry_point")
    observations, _ = env.reset(seed=0)
    reset = time.perf_counter()
    after_reset = peak_gib()
    for _ in range(3):
        observations, *_ = env.step(env.action_space.sample())
    stepped = time.perf_counter()
    assert np.isfinite(observations).all()
    print(f"rover-fdir vector env memory, {n_envs:,} envs (RoverFDIR-v0, default sampler)")
    print(f"  interpreter and libraries        {baseline:6.2f} GiB")
    print(f"  + built and reset ({reset - start:5.1f} s)     {after_reset:6.2f} GiB peak")
    print(f"  + three decisions ({stepped - reset:5.1f} s)     {peak_gib():6.2f} GiB peak")


if __name__ == "__main__":
    main()
