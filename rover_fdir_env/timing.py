"""The kernel step and how many of them a period holds (one home for both)."""

from __future__ import annotations

import math

KERNEL_STEP = 0.01
"""Seconds per kernel step: the rover's control period and the residual suite's sample time."""


def steps_in(period: float, dt: float = KERNEL_STEP) -> int:
    """Whole kernel steps in ``period`` [s]; a period that is not a whole multiple is refused."""
    if not math.isfinite(period) or period <= 0.0:
        raise ValueError(f"a period must be a positive number of seconds, got {period!r}")
    steps = round(period / dt)
    if steps < 1 or abs(steps * dt - period) > 1e-9 * max(1.0, abs(period)):
        raise ValueError(
            f"{period!r} s is not a whole multiple of the {dt} s step (allowed: {dt:g}, "
            f"{2 * dt:g}, ... s)"
        )
    return int(steps)
