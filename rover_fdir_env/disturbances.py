"""External disturbances: forces and moments on the body that are not faults.

A slope's along-track pull, soft soil's resistance or wind act on the rigid body beside
propulsion, drag and friction (the group's earlier paper applies such a force beside its faults).
Isolation must not call them faults.  The planar model treats them as contact forces, so the
accelerometer senses them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from .jit import inline_kernel

N_DISTURBANCE_FIELDS = 6
WORLD_FORCE_X, WORLD_FORCE_Y, BODY_FORCE_X, YAW_MOMENT, VARIATION, VARIATION_PERIOD = range(6)


@dataclass(frozen=True)
class Disturbance:
    """A constant or slowly varying external load (none by default).

    ``world_force`` [N] is fixed in the world frame (a slope), ``body_force_x`` [N] along the body
    (negative resists motion, as soft soil does), ``yaw_moment`` [N m] about z.  The whole load is
    scaled by ``1 + variation * sin(2 pi t / variation_period)``.
    """

    world_force: tuple[float, float] = (0.0, 0.0)
    body_force_x: float = 0.0
    yaw_moment: float = 0.0
    variation: float = 0.0
    variation_period: float = 20.0

    def __post_init__(self) -> None:
        for field in fields(self):
            values = np.atleast_1d(np.asarray(getattr(self, field.name), dtype=float))
            if not np.all(np.isfinite(values)):
                raise ValueError(f"Disturbance.{field.name} must be finite, got {values!r}")
        if len(self.world_force) != 2:
            raise ValueError("Disturbance.world_force must be a pair (Fx, Fy) in newtons")
        if not 0.0 <= self.variation <= 1.0:
            raise ValueError(f"Disturbance.variation must be in [0, 1], got {self.variation!r}")
        if self.variation_period <= 0.0:
            raise ValueError(
                f"Disturbance.variation_period must be > 0 s, got {self.variation_period!r}"
            )

    @property
    def is_none(self) -> bool:
        """True when no load acts."""
        return (
            self.world_force == (0.0, 0.0) and self.body_force_x == 0.0 and self.yaw_moment == 0.0
        )

    def to_vector(self) -> np.ndarray:
        """The layout :func:`disturbance_row` reads."""
        return np.array(
            [
                *self.world_force,
                self.body_force_x,
                self.yaw_moment,
                self.variation,
                self.variation_period,
            ]
        )


@inline_kernel
def disturbance_row(spec, yaw: float, time: float, body_load_out) -> None:
    """Body-frame force (3) and moment (3) of the disturbance at ``time`` for heading ``yaw``.

    Most runs have none: then no trigonometry (a tenth of a rover step's time), and zeros, as the
    formula gives them up to the sign of a zero (which no sum with a non-zero term keeps).
    """
    fx, fy = spec[WORLD_FORCE_X], spec[WORLD_FORCE_Y]
    if fx == 0.0 and fy == 0.0 and spec[BODY_FORCE_X] == 0.0 and spec[YAW_MOMENT] == 0.0:
        for axis in range(6):
            body_load_out[axis] = 0.0
        return
    scale = 1.0
    if spec[VARIATION] != 0.0:
        scale += spec[VARIATION] * math.sin(2.0 * math.pi * time / spec[VARIATION_PERIOD])
    cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
    body_load_out[0] = scale * (cos_yaw * fx + sin_yaw * fy + spec[BODY_FORCE_X])
    body_load_out[1] = scale * (-sin_yaw * fx + cos_yaw * fy)
    body_load_out[2] = 0.0
    body_load_out[3] = 0.0
    body_load_out[4] = 0.0
    body_load_out[5] = scale * spec[YAW_MOMENT]
