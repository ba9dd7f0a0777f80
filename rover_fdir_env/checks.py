"""Argument checks shared by configs: each failure names the field and what it may be."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np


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
