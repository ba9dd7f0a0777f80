"""How every compiled kernel of the package is built.

``kernel`` compiles with numba's on-disk cache and numpy's error model (a float division by zero
gives inf or NaN instead of raising, so the hot loops carry no exception checks; the kernels guard
their own singular cases).  ``inline_kernel`` also inlines the function into its callers at
numba-IR level: calls between separately compiled functions cost tens of nanoseconds each, as
much as the small model functions themselves, so the right-hand side and its helpers are inlined.

numba's cache tracks only the file that defines each function, so a change in a callee in another
file would reuse stale machine code.  The cache folder is therefore keyed by a hash of every
source file of this package that compiles kernels (``NUMBA_CACHE_DIR`` still wins when set).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
from collections.abc import Iterator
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

kernel = functools.partial(numba.njit, cache=True, error_model="numpy")
inline_kernel = functools.partial(numba.njit, cache=True, error_model="numpy", inline="always")


@contextlib.contextmanager
def threads_for(n_envs: int) -> Iterator[None]:
    """Run the batch kernels on at most one thread per env.

    A kernel call for one env gains nothing from a second thread and pays its start-up and
    synchronisation (a 30 s episode took twice as long on two threads as on one).
    """
    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(previous, n_envs)))
    try:
        yield
    finally:
        numba.set_num_threads(previous)
