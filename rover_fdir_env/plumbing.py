"""Plumbing every layer uses: atomic files, JSON and TOML reading, argument checks, errors.

It sits at the bottom of the simulator package and imports nothing of the project, so
``classifiers``, ``training`` and the command line can all use it without an upward arrow.

- **Files.** A file appears whole under its name or not at all (``atomic_path`` and the
  ``write_*``/``save_npz`` helpers built on it); JSON and TOML readers turn a bad file into a
  ``ValueError`` that names it.
- **Argument checks.** Each failure names the field and what it may be.
- **Errors** a user can meet that are not a bad value: a missing optional extra, a failed
  cluster. The CLI prints each as one line and exits with status 2, as it does for a bad value.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import json
import logging
import math
import numbers
import os
import tempfile
import time
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    On an exception (or a kill) the temporary file is removed or left under a ``.tmp`` name,
    never half-written under the final one.  The file gets the mode a plain ``open`` would give
    it under the process's umask (0644 under umask 022), not ``mkstemp``'s private 0600.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(
        prefix=f".{target.name}.", suffix=".tmp", dir=target.parent
    )
    os.close(handle)
    temporary_path = Path(temporary)
    os.chmod(temporary_path, 0o666 & ~_umask())
    try:
        yield temporary_path
        with open(temporary_path, "rb") as written:
            os.fsync(written.fileno())
        os.replace(temporary_path, target)
    finally:
        temporary_path.unlink(missing_ok=True)


def _umask() -> int:
    """The process's umask (reading it means setting it, so it is set straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def save_npz(path: str | os.PathLike[str], **arrays: np.ndarray) -> None:
    """``numpy.savez`` written atomically; object arrays are refused (they would need pickle)."""
    for name, array in arrays.items():
        if np.asarray(array).dtype == object:
            raise ValueError(f"array {name!r} has dtype object; store strings as a unicode array")
    with atomic_path(path) as temporary, open(temporary, "wb") as file:
        np.savez(file, **arrays)


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write a file atomically."""
    with atomic_path(path) as temporary:
        temporary.write_bytes(data)


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write a text file (UTF-8) atomically."""
    write_bytes(path, text.encode())


def json_ready(value: Any) -> Any:
    """``value`` with numpy scalars and arrays as plain numbers and lists, and inf or NaN (which
    JSON lacks) as None; anything else unknown as its ``str``."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [json_ready(v) for v in value]
    if isinstance(value, np.generic):
        return json_ready(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)


def write_json(path: str | os.PathLike[str], value: Any) -> None:
    """Write ``json_ready(value)`` as indented JSON, atomically."""
    write_text(path, json.dumps(json_ready(value), indent=1, allow_nan=False) + "\n")


def read_toml(path: str | os.PathLike[str], what: str = "TOML file") -> dict[str, Any]:
    """A TOML file as a dict; a file that is missing, a folder, no TOML, not UTF-8 or nested too
    deeply to read is a ValueError naming ``what`` it is (e.g. the flag that gave it) and the
    file (never a traceback or a 3,000-line RecursionError)."""
    try:
        with open(path, "rb") as file:
            return tomllib.load(file)
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{what} {path} is not valid TOML: {error}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what} {path} is not UTF-8 text") from None
    except RecursionError:
        raise ValueError(f"{what} {path} is nested too deeply to read") from None
    except OSError as error:  # missing, a folder, unreadable
        raise ValueError(f"{what} {path}: {error.strerror or error}") from None


def read_json(path: str | os.PathLike[str], what: str = "JSON") -> Any:
    """A JSON file's value; unreadable, not UTF-8 or nested too deeply is a ValueError naming
    the file and ``what`` it should have been (a missing file stays a FileNotFoundError, which
    callers name)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ValueError(f"{path} is not {what} (unreadable JSON)") from None
    except RecursionError:
        raise ValueError(f"{path} is nested too deeply to read") from None


PROGRESS_LINE_INTERVAL_S = 10.0
"""Least time [s] between two of :class:`ProgressLines`' lines."""


class ProgressLines:
    """Log lines in place of a progress bar where none shows (no terminal: a job's log, a
    pipe): at most one every :data:`PROGRESS_LINE_INTERVAL_S`, so a short run prints only its
    result, and none when ``enabled`` is False (a bar shows)."""

    def __init__(self, logger: logging.Logger, enabled: bool) -> None:
        self.logger, self.enabled = logger, enabled
        self._last = time.monotonic()

    def line(self, message: str, *args: Any) -> None:
        """``logger.info(message, *args)``, unless the last line is too recent."""
        now = time.monotonic()
        if self.enabled and now - self._last >= PROGRESS_LINE_INTERVAL_S:
            self.logger.info(message, *args)
            self._last = now


def reason(error: BaseException) -> str:
    """The first line of an error's message (or its type): why a file could not be read."""
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


# ---------------------------------------------------------------------------------------------
# Argument checks
# ---------------------------------------------------------------------------------------------


def is_finite_number(value: Any) -> bool:
    """A finite real number, numpy's scalars included (a tuner's draw may be one), not a bool."""
    real = isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)
    return real and math.isfinite(value)


def check_count(name: str, value: Any, minimum: int = 1, maximum: int | None = None) -> None:
    """``value`` must be an integer (not a bool) >= ``minimum`` (and <= ``maximum``)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be an integer <= {maximum}, got {value!r}")


SEED_LIMIT = 2**63 - 1
"""Largest seed: what numpy's SeedSequence and torch's manual_seed both take."""


def check_seed(name: str, value: Any) -> None:
    """A seed: an integer in ``[0, SEED_LIMIT]``."""
    check_count(name, value, minimum=0, maximum=SEED_LIMIT)


def replace_checked(base: Any, values: Mapping[str, Any], where: str) -> Any:
    """``dataclasses.replace(base, **values)`` for values read from a file: lists become tuples
    where the field holds a tuple, and an unknown field or a value of the wrong type is a
    ValueError naming it (the dataclass's own checks name bad values themselves)."""
    names = [f.name for f in dataclasses.fields(base)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ValueError(f"{where}: unknown fields {unknown}; allowed: {', '.join(names)}")
    values = {
        key: tuple(value)
        if isinstance(value, list) and isinstance(getattr(base, key), tuple)
        else value
        for key, value in values.items()
    }
    try:
        return dataclasses.replace(base, **values)
    except TypeError:
        for key, value in values.items():
            try:
                dataclasses.replace(base, **{key: value})
            except TypeError:
                raise ValueError(
                    f"{where}: {key} = {value!r} is not of the type {type(base).__name__}.{key} "
                    "takes"
                ) from None
        raise


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message says how to install it."""


class ClusterError(RuntimeError):
    """Distributed work failed for good (after its retries)."""


def require_extra(module: str, extra: str, purpose: str) -> ModuleType:
    """Import ``module`` of the optional ``extra``, or say in one line how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as error:
        missing = getattr(error, "name", None)
        if isinstance(error, ModuleNotFoundError) and (module + ".").startswith(f"{missing}."):
            raise MissingExtraError(
                f"{purpose} needs {module}, which is not installed: "
                f"pip install 'rover-fdir[{extra}]'"
            ) from None
        # the module is there, but something it needs is not
        raise MissingExtraError(
            f"{module} is installed but does not import ({reason(error)}); "
            f"reinstall it: pip install --force-reinstall 'rover-fdir[{extra}]'"
        ) from None
