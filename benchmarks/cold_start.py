"""Benchmark: the first ``simulate()`` with an empty compile cache, on two cores against one.

Each round runs two fresh Python processes, each with a new empty numba cache: one compiling in
helper processes side by side (the default, ``rover_fdir_env.cold_start``) and one in a single
process (``ROVER_FDIR_PARALLEL_COMPILE=0``, the baseline), and prints the seconds from the
call to its return (the import is timed apart), then the medians and their ratio.  A third
fresh process then runs on the cache the first one filled: what the first ``simulate()`` of a
session costs after ``rover-fdir compile`` (which ``make`` runs before the demo and the tests).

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
MODES = {
    "two helpers": {"ROVER_FDIR_PARALLEL_COMPILE": "1"},
    "one process": {"ROVER_FDIR_PARALLEL_COMPILE": "0"},
}


def first_simulate(cache: str, mode: str) -> dict[str, float]:
    """Import and first ``simulate()`` times [s] of a fresh process on the numba ``cache``."""
    environment = {**os.environ, "NUMBA_CACHE_DIR": cache, **MODES[mode]}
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
    times: dict[str, list[float]] = {"two helpers": [], "one process": [], "compiled": []}
    for round_ in range(args.rounds):
        for mode in MODES:
            with tempfile.TemporaryDirectory() as cache:
                runs = [(mode, first_simulate(cache, mode))]
                if mode == "two helpers":  # the same cache, now filled
                    runs.append(("compiled", first_simulate(cache, mode)))
            for label, figures in runs:
                times[label].append(figures["simulate_s"])
                print(
                    f"  round {round_ + 1}: {label:12s} first simulate() "
                    f"{figures['simulate_s']:5.1f} s (import {figures['import_s']:.1f} s)"
                )
    parallel, serial, compiled = (statistics.median(times[label]) for label in times)
    print(
        f"  median: two helpers {parallel:.1f} s, one process {serial:.1f} s, "
        f"after the compile {compiled:.2f} s"
    )
    print(f"  ratio: {serial / parallel:.2f}x faster")


if __name__ == "__main__":
    main()
