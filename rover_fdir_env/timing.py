"""The kernel step and how many of them a period holds (one home for both)."""

from __future__ import annotations

import math

KERNEL_STEP = 0.01
"""Seconds per kernel step: the rover's control period and the residual suite's sample time."""


def steps_in(period: float, dt: float = KERNEL_STEP, what: str = "a period") -> int:
    """Whole kernel steps in ``period`` [s]; a period that is not a whole multiple is refused,
    the error naming ``what`` the period is (``"Scenario.duration"``)."""
    period = float(period)  # a float32 0.1 would pass the test below in float32 arithmetic
    if not math.isfinite(period) or period <= 0.0:
        raise ValueError(f"{what} must be a positive number of seconds, got {period!r}")
    steps = round(period / dt)
    if steps < 1 or abs(steps * dt - period) > 1e-9 * max(1.0, abs(period)):
        raise ValueError(
            f"{what} is {period!r} s, not a whole multiple of the {dt} s step (allowed: {dt:g}, "
            f"{2 * dt:g}, ... s)"
        )
    return int(steps)
