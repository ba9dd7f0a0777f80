"""A cold start's compilation on two cores: the suite's and the rover's kernels side by side.

With an empty cache the first closed-loop step compiles everything: the residual suite's
kernels (about 15.5 s on a 2-core AMD EPYC, 5 s of it Genisa's Newton step), the rover's
(about 7 s) and the shell that runs one env's rover and then its suite
(:func:`~rover_fdir_env.simulation.advance_diagnosed`, about 2.5 s once both are cached).  numba
compiles on one core, so in one process they take their sum.  :func:`compile_closed_loop`
instead starts two Python processes that compile into the shared on-disk cache: one the
suite's kernels, the other Genisa's step and then the rover's.  The suite's helper reaches
Genisa after the forward model, redundancy and identification kernels, by which time the other
helper has cached it (if not, it compiles it too: slower, never different).  That splits the
work about evenly, and the shell then loads both halves from the cache.

Both halves in helper processes, rather than one here: measured, the suite compiled here beside
a helper took 26-27 s when called from ``simulate()`` (16 s from ``simulate_batch``, for reasons
not found), which made the whole slower than one process; from two helpers every entry point
takes the same time (``benchmarks/cold_start.py`` prints it against one process).

Both helpers compile the few kernels the two halves share (the RK4 step, Genisa's mismatch);
numba's cache index is written without a lock, which is harmless while both write the same
entries (they do: one signature per kernel).

A warm cache, or a shell already compiled in this process, skips all of it; so does
``ROVER_FDIR_PARALLEL_COMPILE=0`` (one process, as before).  If a helper fails, or has not
finished after ``HELPER_TIMEOUT_S``, this process compiles what it left, so the results are
the same either way.  Each cold process starts its own helpers: processes forked from a warm
one find the cache and start none.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import numba
import numpy as np

from .invsim import IMU_MODULE, genisa_step
from .model import N_OUTPUTS, N_STATES
from .parameters import RoverParameters
from .residuals import ResidualSuite, SuiteConfig
from .rover import RoverBatch
from .scenarios import Scenario

STEPS = 3
"""Steps each warm-up runs: enough to compile, too few to cost anything."""
HELPER_TIMEOUT_S = 600.0
"""How long a helper may take before it is stopped and this process compiles instead."""
_lock = threading.Lock()
_checked = False


def _new_lock_in_child() -> None:
    """A forked child gets a free lock (the parent's may have been held by another thread)."""
    global _lock
    _lock = threading.Lock()


os.register_at_fork(after_in_child=_new_lock_in_child)


def compile_rover_kernels() -> None:
    """Compile Genisa's Newton step (one InvSim step through :func:`genisa_step`, which calls
    it with the suite's argument types), then the rover's kernels (one rover a few steps)."""
    parameters = RoverParameters().to_vector()
    genisa_step(np.zeros((1, N_STATES)), np.zeros((1, 2)), np.zeros((1, 2)), IMU_MODULE, parameters)
    RoverBatch([Scenario()]).advance(STEPS)


def compile_suite_kernels() -> None:
    """Compile the suite's kernels by running one suite a few steps on zero measurements."""
    suite = ResidualSuite(SuiteConfig(), n_envs=1)
    suite.reset(np.zeros((1, N_STATES)), np.zeros((1, N_OUTPUTS)))
    zeros = np.zeros((1, STEPS, N_OUTPUTS))
    suite.advance(np.zeros((1, STEPS, 2)), zeros, zeros)


def is_cold(shell: object) -> bool:
    """Whether the numba dispatcher ``shell`` is compiled neither in this process nor in the
    on-disk cache (False for anything else, e.g. with ``NUMBA_DISABLE_JIT``)."""
    cache_file = getattr(getattr(shell, "_cache", None), "_cache_file", None)
    index = getattr(cache_file, "_index_path", None)
    return bool(index) and not getattr(shell, "signatures", True) and not os.path.exists(index)


def compile_closed_loop(shell: object) -> None:
    """Once per process: on a cold start, compile the suite's and the rover's kernels in two
    helper processes, so that ``shell``'s own compilation finds both cached (module
    docstring)."""
    global _checked
    with _lock:
        if _checked:
            return
        _checked = True
        if os.environ.get("ROVER_FDIR_PARALLEL_COMPILE", "1") == "0" or not is_cold(shell):
            return
        environment = {
            **os.environ,
            "NUMBA_CACHE_DIR": numba.config.CACHE_DIR,
            "PYTHONPATH": os.pathsep.join(sys.path),  # this package, wherever it was found
            "ROVER_FDIR_PARALLEL_COMPILE": "0",
        }
        helpers = []
        try:
            for name in ("compile_suite_kernels", "compile_rover_kernels"):
                command = f"from rover_fdir_env.cold_start import {name}; {name}()"
                helpers.append(
                    subprocess.Popen(
                        [sys.executable, "-c", command],
                        env=environment,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                )
        except OSError:  # no process to spare: this one compiles everything, as before
            pass
        for helper in helpers:
            try:
                helper.wait(timeout=HELPER_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                helper.kill()
                helper.wait()
