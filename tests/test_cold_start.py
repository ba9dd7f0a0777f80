"""A cold start compiles the suite and the rover in two helper processes: a fresh process with
an empty cache gets both from them, loads them, and simulates exactly what a warm one does."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from rover_fdir_env import simulate
from rover_fdir_env.cold_start import is_cold
from rover_fdir_env.residuals import advance_suite_env
from rover_fdir_env.simulation import advance_diagnosed

COLD_RUN = """
import json, sys
import numpy as np
from rover_fdir_env import simulate
from rover_fdir_env.cold_start import compile_closed_loop, is_cold
from rover_fdir_env.residuals import advance_suite_env
from rover_fdir_env.rover import advance_rover_env
from rover_fdir_env.simulation import advance_diagnosed

cold = is_cold(advance_diagnosed)
compile_closed_loop(advance_diagnosed)
compiled_here = len(advance_suite_env.signatures) + len(advance_rover_env.signatures)
run = simulate(duration=2.0)
np.save(sys.argv[1], run.residuals)
print(json.dumps({
    "cold": cold,
    "compiled_here_before_the_shell": compiled_here,
    "suite_cache_hits": sum(advance_suite_env.stats.cache_hits.values()),
    "rover_cache_hits": sum(advance_rover_env.stats.cache_hits.values()),
    "misses": sum(advance_suite_env.stats.cache_misses.values())
    + sum(advance_rover_env.stats.cache_misses.values()),
    "warm_after": not is_cold(advance_diagnosed),
}))
"""


def test_a_cold_start_loads_what_two_helpers_compiled(tmp_path) -> None:
    environment = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    environment.pop("ROVER_FDIR_PARALLEL_COMPILE", None)
    out = tmp_path / "residuals.npy"
    result = subprocess.run(
        [sys.executable, "-c", COLD_RUN, str(out)],
        env=environment,
        capture_output=True,
        text=True,
        check=True,
    )
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report == {
        "cold": True,
        "compiled_here_before_the_shell": 0,
        "suite_cache_hits": 1,
        "rover_cache_hits": 1,
        "misses": 0,
        "warm_after": True,
    }
    np.testing.assert_array_equal(np.load(out), simulate(duration=2.0).residuals)


def test_a_warm_process_is_not_cold() -> None:
    simulate(duration=0.1)
    assert not is_cold(advance_diagnosed)
    assert not is_cold(advance_suite_env.py_func)  # not a dispatcher: nothing to compile
