"""Benchmark: the memory of a real batch of noisy envs, built and stepped one 0.1 s decision.

Prints the peak resident set size after each phase (the scenarios drawn from the default sampler,
noisy, the batch of rovers and robust suites built, one decision period stepped),
beside what the interpreter and libraries take before any of it, and what the arrays alone
account for (``benchmarks/residual_suite.py`` prints those per env).

    python benchmarks/batch_memory.py [--envs 100000]
"""

from __future__ import annotations

import argparse
import resource
import time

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
    args = parser.parse_args()
    if args.envs < 1:
        parser.error("--envs must be >= 1")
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


if __name__ == "__main__":
    main()
