"""How every compiled kernel of the package is built.

Four decorators, all with numba's on-disk cache and numpy's error model (a float division by
zero gives inf or NaN instead of raising, so the hot loops carry no exception checks; the kernels
guard their own singular cases):

* ``kernel``: the compute kernels.  They run without numba's reference counting
  (``_nrt=False``) and so cannot allocate: every array view in a hot loop otherwise paid two
  atomic reference-count updates, and a slice assignment (``a[:] = b``) a temporary copy, about
  a third of the suite's time under ``perf``.  Without the runtime both are compile errors, so
  none can creep back.  They release the GIL.
* ``allocating_kernel``: the few that allocate: the resets, and batch helpers that return
  fresh arrays.  The closed loop's two kernels (the rovers', the suites') loop over their block
  of envs themselves and take their scratch from the caller (:func:`for_each_env`'s
  ``scratch``), with no allocating shell around them: numba generates the machine code of
  everything a compiled function calls again for the caller, so such a shell cost every cold
  start the code generation of its whole half again (2.3 s for the suite's, 0.7 s for the
  rovers', 3.5-4.5 s for one around both, 2026-12-24).
* ``inline_kernel``: inlined into its callers at numba-IR level, for the right-hand side and its
  helpers, which are as small as a call.  Each inlined copy is compiled again, so a kernel calls
  them from one place where it can (a loop over the RK4 stages, over the filter bank).
* ``forced_inline_kernel``: a ``kernel`` that LLVM inlines into its callers (numba's
  ``forceinline``): typed and compiled once like a ``kernel``, with no call at run time.  For
  the helpers called several times a step: Genisa's step and its mismatch, each model's
  variables, the rover's fault kernels.  A call of a ``kernel`` passes every array as its data
  pointer, shape and strides and makes the caller save its registers around it; made
  forced-inline, the first three took the suite's kernel from 1.65-1.69 to 1.41-1.46 us an
  env-step (1024 envs, 1 thread, 2026-12-24, in the same minutes, residuals byte-identical)
  for 1.5-2.5 s more of a cold start, the fault kernels the rovers' from 0.34 to 0.30 us.
  The RK4 step is left a call: inlined as well it gained nothing measurable.

Which of the two a helper is, is a trade of run time against compile time.  Inlining is what
makes the right-hand side fast: with every helper a called ``kernel`` instead, the closed loop
and the suite ran 1.35-1.5x slower.  But numba copies and re-runs its untyped passes on an
inlined body at every call site, nested ones included: a quarter of a cold start went there.
So a helper with a large body called once per step (the nominal fit's block update, the
redundancy filters, the motor identification) is a ``kernel``, compiled once; its call costs
nothing measurable beside its work.  Nor is LLVM's inlining a substitute for numba's on the
right-hand side: with every ``inline_kernel`` a ``forced_inline_kernel`` (typed once, copied by
LLVM), residuals byte-identical, one process compiled the first ``simulate()`` in 19.4 s against
23.0 s, but the two helpers in 18.9 s against 17.4 s, and the env-step of 1,024 envs on 2
threads took 1.00-1.08 us against 0.90-0.98 (three alternating runs each, 2026-12-25).
LLVM's optimisation is not where a cold start goes: with ``NUMBA_OPT=1`` instead of numba's 3
the first ``simulate()`` (one process) compiled in 30.0 s against 33.4 s (2026-12-24), so the
optimisation level stays as numba sets it.  A kernel is also
compiled once per distinct argument type, and numba gives every int constant a type of its own:
a flag or offset that callers pass as a constant is a float (one version), not an int or bool
(one version per value).

Strict IEEE arithmetic, no ``fastmath``.  Its value-safe part (``{"contract", "arcp",
"nsz"}``: fused multiply-adds, reciprocals, no signed zeros; ``nnan``/``ninf`` would break the
suite's non-finite checks) made the suite step 1.87 -> 1.57 us (1 env, 1 thread) and the
1-thread env-step 1.95 -> 1.75 us (best runs of the same hour, 2026-12-24), but it moves the
residuals by up to 1.8e-8 on residuals
of size 3 (the paper's case 1 by 1.55e-8, 64 training-sampler runs by 1-18e-9): rounding of
another order changes where Newton stops, by about its tolerance.  The speed issue allows
1e-9, and the same seed would no longer give the same bits on a CPU without FMA.

numba's cache tracks only the file that defines each function, so a change in a callee in another
file would reuse stale machine code.  The cache folder is therefore keyed by a hash of every
source file of this package that compiles kernels (``NUMBA_CACHE_DIR`` still wins when set).

Threads.  A batch kernel takes a range of envs, ``(first_env, stop_env, *arrays)``, and
:func:`for_each_env` splits the batch into one contiguous block per thread and runs the blocks
on a pool of Python threads; the kernels release the GIL (``nogil``).  numba's own parallel
loops (``prange``) would do the same split, but they cost more than they give here: their
passes compiled the residual suite a second time (about 20 s more on a cold start), and their
OpenMP runtime is not fork-safe, so a process that had stepped a batch could not fork workers
(Gymnasium's ``AsyncVectorEnv``).  Python threads survive a fork: the child starts a pool of
its own.  The thread count defaults to ``NUMBA_NUM_THREADS`` (all cores when unset); see
:func:`set_num_threads`.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numba


def _source_hash() -> str:
    digest = hashlib.sha256(numba.__version__.encode())
    for path in sorted(Path(__file__).parent.rglob("*.py")):
        source = path.read_bytes()
        if b"from .jit import" in source or path.name == "jit.py":
            digest.update(path.name.encode())
            digest.update(source)
    return digest.hexdigest()[:16]


if "NUMBA_CACHE_DIR" not in os.environ:
    _cache_home = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    numba.config.CACHE_DIR = str(_cache_home / "rover-fdir" / f"numba-{_source_hash()}")

allocating_kernel = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True)
inline_kernel = functools.partial(numba.njit, cache=True, error_model="numpy", inline="always")
kernel = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True, _nrt=False)
forced_inline_kernel = functools.partial(kernel, forceinline=True)  # LLVM inlines it at each call

_threads = max(1, int(numba.config.NUMBA_NUM_THREADS))
_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()


def get_num_threads() -> int:
    """Threads the batch kernels use (:func:`set_num_threads`)."""
    return _threads


def set_num_threads(n: int) -> None:
    """Use ``n`` threads for the batch kernels from now on (1: run in the calling thread)."""
    global _threads
    if int(n) != n or n < 1:
        raise ValueError(f"the number of threads must be a positive integer, got {n!r}")
    _threads = int(n)


@contextlib.contextmanager
def num_threads(n: int) -> Iterator[None]:
    """Use at most ``n`` threads inside the ``with`` block (never more than the setting)."""
    previous = _threads
    set_num_threads(max(1, min(previous, n)))
    try:
        yield
    finally:
        set_num_threads(previous)


def _forget_pool() -> None:
    global _pool, _pool_size
    _pool, _pool_size = None, 0  # the parent's threads do not exist in a forked child


os.register_at_fork(after_in_child=_forget_pool)


def _thread_pool() -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _pool_lock:
        if _pool_size < _threads:
            _pool = ThreadPoolExecutor(_threads, thread_name_prefix="rover-fdir-kernel")
            _pool_size = _threads
        return _pool


GATHER_CHUNK = 8192
"""Envs per piece where a batch operation gathers copies of some envs' rows (a reset): gathering
those of a whole 100,000-env batch at once raised the peak of building it by 0.04 GiB."""


def gather_pieces(n: int) -> list[slice]:
    """Positions ``0..n`` in consecutive pieces of at most :data:`GATHER_CHUNK`."""
    return [slice(start, start + GATHER_CHUNK) for start in range(0, n, GATHER_CHUNK)]


def for_each_env(
    batch_kernel: Callable[..., None],
    n_envs: int,
    *arrays,
    scratch: Callable[[], tuple] = tuple,
) -> None:
    """``batch_kernel(first_env, stop_env, *scratch(), *arrays)`` over envs ``0..n_envs``, in
    parallel.

    One contiguous block of envs per thread, at most one thread per env: a kernel call for one
    env gains nothing from a second thread and would pay its hand-over.  ``scratch`` makes each
    block's work arrays (a kernel without numba's runtime cannot allocate them).  Results do not
    depend on the thread count (each env is computed by one thread, in order).
    """
    blocks = max(1, min(_threads, n_envs))
    if blocks == 1:
        batch_kernel(0, n_envs, *scratch(), *arrays)
        return
    bounds = [n_envs * b // blocks for b in range(blocks + 1)]
    pool = _thread_pool()
    futures = [
        pool.submit(batch_kernel, bounds[b], bounds[b + 1], *scratch(), *arrays)
        for b in range(1, blocks)
    ]
    batch_kernel(bounds[0], bounds[1], *scratch(), *arrays)  # the first block in this thread
    for future in futures:
        future.result()
