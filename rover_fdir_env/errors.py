"""Errors a user can meet that are not a bad value: a missing optional extra, a failed cluster.

The CLI prints each as one line and exits with status 2, as it does for a bad value.
"""

from __future__ import annotations

import importlib
from types import ModuleType


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message says how to install it."""


class ClusterError(RuntimeError):
    """Distributed work failed for good (after its retries)."""


def require_extra(module: str, extra: str, purpose: str) -> ModuleType:
    """Import ``module`` of the optional ``extra``, or say in one line how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(
            f"{purpose} needs {module}, which is not installed: pip install 'rover-fdir[{extra}]'"
        ) from None
