"""What an observation may hold: residuals as bounded float32, non-finite entries counted.

The env, the SB3 adapter, the policies and RL training all turn residuals into observations
through :func:`sanitise`, so no NaN or inf ever reaches a policy silently.
"""

from __future__ import annotations

import numpy as np

OBSERVATION_BOUND = 1000.0
"""Residual entries are clipped to ``+-OBSERVATION_BOUND`` (in the residual's own unit); NaN reads
``+OBSERVATION_BOUND``.  Both are counted in ``info`` (``non_finite``, ``clipped``)."""


def sanitise(residuals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals ``(N, R)`` as float32 observations within ``+-OBSERVATION_BOUND``.

    Returns the values and, per row, the number of non-finite entries (NaN reads
    ``+OBSERVATION_BOUND``, +-inf the bound of its sign) and of finite entries clipped.
    """
    finite = np.isfinite(residuals)
    non_finite = residuals.shape[1] - np.count_nonzero(finite, axis=1)
    clipped = np.count_nonzero(finite & (np.abs(residuals) > OBSERVATION_BOUND), axis=1)
    values = np.clip(
        np.where(np.isnan(residuals), OBSERVATION_BOUND, residuals),
        -OBSERVATION_BOUND,
        OBSERVATION_BOUND,
    )
    return values.astype(np.float32), non_finite, clipped
