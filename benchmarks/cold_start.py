"""Benchmark: the first ``simulate()`` with an empty compile cache, on two cores against one.

Each round runs two fresh Python processes, each with a new empty numba cache: one compiling in
helper processes side by side (the default, ``rover_fdir_env.cold_start``) and one in a single
process (``ROVER_FDIR_PARALLEL_COMPILE=0``, the baseline), and prints the seconds from the
call to its return (the import is timed apart), then the medians and their ratio.

    python benchmarks/cold_start.py [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

FIRST_CALL = """
import json, time
start = time.perf_counter()
from rover_fdir_env import simulate
imported = time.perf_counter()
simulate()
print(json.dumps({"import_s": imported - start, "simulate_s": time.perf_counter() - imported}))
"""


def first_simulate(parallel: bool) -> dict[str, float]:
    """Import and first ``simulate()`` times [s] of a fresh process with an empty cache."""
    with tempfile.TemporaryDirectory() as cache:
        environment = {
            **os.environ,
            "NUMBA_CACHE_DIR": cache,
            "ROVER_FDIR_PARALLEL_COMPILE": "1" if parallel else "0",
        }
        result = subprocess.run(
            [sys.executable, "-c", FIRST_CALL],
            env=environment,
            capture_output=True,
            text=True,
            check=True,
        )
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3, help="runs of each, alternating")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    print(f"rover-fdir cold start, {os.cpu_count()} CPUs, {args.rounds} rounds")
    times: dict[bool, list[float]] = {True: [], False: []}
    for round_ in range(args.rounds):
        for parallel in (True, False):
            figures = first_simulate(parallel)
            times[parallel].append(figures["simulate_s"])
            label = "two helpers " if parallel else "one process"
            print(
                f"  round {round_ + 1}: {label}  first simulate() {figures['simulate_s']:5.1f} s "
                f"(import {figures['import_s']:.1f} s)"
            )
    parallel, serial = (statistics.median(times[p]) for p in (True, False))
    print(f"  median: two helpers {parallel:.1f} s, one process {serial:.1f} s")
    print(f"  ratio: {serial / parallel:.2f}x faster")


if __name__ == "__main__":
    main()
