"""A cold start's compilation on two cores: the suite's and the rover's kernels side by side.

With an empty cache the first closed-loop step compiles everything: the residual suite's
kernels (about 15.5 s on a 2-core AMD EPYC, 5 s of it Genisa's Newton step) and the rover's
(about 7 s), each half one kernel over a block of envs
(:func:`~rover_fdir_env.residuals.advance_suite`, :func:`~rover_fdir_env.rover.advance_rovers`;
:func:`~rover_fdir_env.simulation.advance_diagnosed` calls the two from Python).  numba
compiles on one core, so in one process they take their sum.  :func:`compile_closed_loop`
instead starts two Python processes that compile into the shared on-disk cache: one the
rovers' reset and then the suite, the other Genisa's step and then the rovers' step.  The
suite's helper reaches Genisa after the reset, the forward model, redundancy and
identification kernels, by which time the other helper has cached it (if not, it compiles it
too: slower, never different), and the other helper reaches the reset after Genisa, cached by
then.  That splits the work about evenly, and this process then loads both halves from the
cache.

Both halves in helper processes, rather than one here: measured, the suite compiled here beside
a helper took 26-27 s when called from ``simulate()`` (16 s from ``simulate_batch``, for reasons
not found), which made the whole slower than one process; from two helpers every entry point
takes the same time (``benchmarks/cold_start.py`` prints it against one process).

Both helpers compile a kernel the two halves share (the RK4 step, Genisa's step) when one
reaches it before the other has cached it; numba's cache index is written without a lock,
which is harmless while both write the same entries (they do: one signature per kernel).

A warm cache, or kernels already compiled in this process, skips all of it; so does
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

from .invsim import IMU_MODULE, N_GENISA_WORK_ROWS, NewtonSettings, genisa_step_row
from .model import N_OUTPUTS, N_STATES
from .parameters import RoverParameters
from .residuals import ResidualSuite, SuiteConfig
from .rover import RoverBatch
from .scenarios import Scenario
from .timing import KERNEL_STEP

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
    """Compile Genisa's Newton step (one InvSim step), then the rover's kernels (one rover a
    few steps).

    Genisa's per-env step is called directly, with the argument types the suite passes
    (C-contiguous float arrays and a float step), not through the batch function
    :func:`~rover_fdir_env.invsim.genisa_step`: numba generates the machine code of everything
    a compiled function calls again for it, so compiling that function's shell would cost about
    a second here that no simulation uses.
    """
    genisa_step_row(
        np.zeros(N_STATES),
        np.zeros(2),
        np.zeros(2),
        IMU_MODULE.to_vector(),
        RoverParameters().to_vector(),
        NewtonSettings().to_vector(),
        KERNEL_STEP,
        np.zeros((N_GENISA_WORK_ROWS, N_STATES)),
        np.full((2, 2), np.nan),
        np.zeros(N_STATES),
        np.zeros(2),
        0.0,
    )
    RoverBatch([Scenario()]).advance(STEPS)


def compile_suite_kernels() -> None:
    """Compile the rovers' reset (one rover built), then the suite's kernels (one suite a few
    steps on zero measurements).

    The reset first: the other helper needs it only after Genisa's step, and by then finds it
    cached; it also brings this helper to Genisa's step in the suite about two seconds later,
    after the other helper has cached it (module docstring).
    """
    RoverBatch([Scenario()])
    suite = ResidualSuite(SuiteConfig(), n_envs=1)
    suite.reset(np.zeros((1, N_STATES)), np.zeros((1, N_OUTPUTS)))
    zeros = np.zeros((1, STEPS, N_OUTPUTS))
    suite.advance(np.zeros((1, STEPS, 2)), zeros, zeros)


def is_cold(dispatcher: object) -> bool:
    """Whether the numba ``dispatcher`` is compiled neither in this process nor in the
    on-disk cache (False for anything else, e.g. with ``NUMBA_DISABLE_JIT``)."""
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    index = getattr(cache_file, "_index_path", None)
    return bool(index) and not getattr(dispatcher, "signatures", True) and not os.path.exists(index)


def compile_closed_loop(*kernels: object) -> None:
    """Once per process: when any of ``kernels`` (the numba dispatchers the caller will run) is
    cold, compile the suite's and the rover's kernels in two helper processes, so that this
    process finds them cached (module docstring)."""
    global _checked
    with _lock:
        if _checked:
            return
        _checked = True
        opted_out = os.environ.get("ROVER_FDIR_PARALLEL_COMPILE", "1") == "0"
        if opted_out or not any(map(is_cold, kernels)):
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
