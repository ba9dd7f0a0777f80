"""Errors a user can meet that are not a bad value: a missing optional extra, a failed cluster.

The CLI prints each as one line and exits with status 2, as it does for a bad value.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .storage import reason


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
