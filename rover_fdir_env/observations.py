"""What an observation holds: the residuals' mean over a decision period, as bounded float32.

A decision (an env step, a dataset sample) sees the *block mean* of the 100 Hz residuals over
the period that ends there (:func:`block_means`), not the last sample: a 0.1 s mean cuts white
sensor noise by about sqrt(10) at a lag of half a period, and it is the same in the env and the
datasets, so a classifier trained on one reads the other.  The env, the SB3 adapter, the
policies and RL training all turn residuals into observations through :func:`sanitise`, so no
NaN or inf ever reaches a policy silently.
"""

from __future__ import annotations

import numpy as np

OBSERVATIONS = ("residuals", "features")
"""What the env observes (``observation=``): the latest decision step's residuals, or their causal
window features (:mod:`rover_fdir_env.residual_features`), a memory for memoryless policies."""
OBSERVATION_BOUND = 1000.0
"""Residual entries are clipped to ``+-OBSERVATION_BOUND`` (in the residual's own unit); NaN reads
``+OBSERVATION_BOUND``.  Both are counted in ``info`` (``non_finite``, ``clipped``)."""


def block_means(residuals: np.ndarray, block: int) -> np.ndarray:
    """Means of consecutive blocks of ``block`` rows along the time axis (``-2``):
    ``(..., T, R)`` to ``(..., T // block, R)``; block ``k`` ends at row ``(k + 1) block - 1``.
    A non-finite entry makes its block's mean non-finite (:func:`sanitise` then counts it)."""
    n_blocks = residuals.shape[-2] // block
    if n_blocks < 1:
        raise ValueError(
            f"block_means: block is {block} rows, the array holds {residuals.shape[-2]}"
        )
    shape = (*residuals.shape[:-2], n_blocks, block, residuals.shape[-1])
    return residuals[..., : n_blocks * block, :].reshape(shape).mean(axis=-2)


def sanitise(residuals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals ``(N, R)`` as float32 observations within ``+-OBSERVATION_BOUND``.

    Returns the values and, per row, the number of non-finite entries (NaN reads
    ``+OBSERVATION_BOUND``, +-inf the bound of its sign) and of finite entries clipped.
    """
    peak = np.abs(residuals).max(initial=0.0)  # NaN where any entry is NaN
    if peak <= OBSERVATION_BOUND:  # the usual case, in two passes over the array, not six
        counts = np.zeros(len(residuals), dtype=np.int64)
        return residuals.astype(np.float32), counts, counts.copy()
    finite = np.isfinite(residuals)
    non_finite = residuals.shape[1] - np.count_nonzero(finite, axis=1)
    if non_finite.any():  # each at the bound, so not counted as clipped
        at_bound = np.where(np.isnan(residuals), 1.0, np.sign(residuals)) * OBSERVATION_BOUND
        residuals = np.where(finite, residuals, at_bound)
    values, clipped = bounded(residuals)
    return values, non_finite, clipped


def bounded(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Finite values ``(N, K)`` as float32 within ``+-OBSERVATION_BOUND``, and per row the
    number of entries clipped."""
    clipped = np.count_nonzero(np.abs(values) > OBSERVATION_BOUND, axis=1)
    return np.clip(values, -OBSERVATION_BOUND, OBSERVATION_BOUND).astype(np.float32), clipped


def check_observation(observation: object) -> str:
    """The observation kind, or a ValueError naming the allowed ones."""
    if observation not in OBSERVATIONS:
        raise ValueError(
            f"observation must be one of {', '.join(OBSERVATIONS)}, got {observation!r}"
        )
    return str(observation)
