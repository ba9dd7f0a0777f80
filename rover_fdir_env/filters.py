"""Causal state-variable filters: a measured signal's value and derivatives, all delayed alike.

A state-variable filter (SVF) of order ``n`` is the chain ``w^n / (s + w)^n``; its state holds
the filtered signal and its first ``n - 1`` derivatives, each the same low-pass filter applied to
the exact derivative of the signal.  So two signals related by a linear differential equation
(an encoder speed and the voltage that drives it, a position and its acceleration) still satisfy
it after filtering, and comparing them *through the same filter* leaves no lag spike at a turn.

The filter is discretised exactly for a zero-order-held input (one matrix exponential), so it
runs as ``x <- A x + B y`` per sample.  The residual suite uses two: the order-2 derivative
filter that drives InvSim (``SuiteConfig.filter_bandwidth``) and the order-3 redundancy filter of
the model-free estimator and of the motor identification (``SuiteConfig.redundancy_bandwidth``).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.linalg

from .jit import inline_kernel


def state_variable_filter(order: int, bandwidth: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of the order-``order`` SVF ``w^n / (s + w)^n`` at bandwidth [rad/s], step dt [s].

    State ``k`` (0-based) is the filtered ``k``-th derivative of the input.  Fresh arrays each
    call; the matrix exponential behind them is computed once per setting (it was a tenth of a
    30 s ``simulate()``).
    """
    transition, input_gain = _discretised(int(order), float(bandwidth), float(dt))
    return transition.copy(), input_gain.copy()


@functools.lru_cache(maxsize=64)
def _discretised(order: int, bandwidth: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    if order < 1:
        raise ValueError(f"a state-variable filter needs order >= 1, got {order!r}")
    if not (math.isfinite(bandwidth) and bandwidth > 0.0 and math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"bandwidth and dt must be positive, got {bandwidth!r} and {dt!r}")
    # Companion form of (s + w)^n: x_k' = x_{k+1}, x_{n-1}' = w^n (u - sum c_k x_k).
    coefficients = np.poly(np.full(order, -bandwidth))[::-1]  # c_0 .. c_n, c_n = 1
    a = np.zeros((order, order))
    a[:-1, 1:] = np.eye(order - 1)
    a[-1] = -coefficients[:-1]
    b = np.zeros(order)
    b[-1] = bandwidth**order
    augmented = np.zeros((order + 1, order + 1))
    augmented[:order, :order] = a * dt
    augmented[:order, order] = b * dt
    discrete = scipy.linalg.expm(augmented)
    return discrete[:order, :order].copy(), discrete[:order, order].copy()


@inline_kernel
def second_order_step_row(state, transition, input_gain, value) -> None:
    """One sample of an order-2 SVF (the derivative filter) in place:
    ``state <- transition @ state + input_gain * value``."""
    first = transition[0, 0] * state[0] + transition[0, 1] * state[1] + input_gain[0] * value
    state[1] = transition[1, 0] * state[0] + transition[1, 1] * state[1] + input_gain[1] * value
    state[0] = first


@inline_kernel
def third_order_step_row(state, transition, input_gain, value) -> None:
    """One sample of an order-3 SVF (the redundancy filter) in place, as
    :func:`second_order_step_row`."""
    first = transition[0, 0] * state[0] + transition[0, 1] * state[1] + transition[0, 2] * state[2]
    second = transition[1, 0] * state[0] + transition[1, 1] * state[1] + transition[1, 2] * state[2]
    third = transition[2, 0] * state[0] + transition[2, 1] * state[1] + transition[2, 2] * state[2]
    state[0] = first + input_gain[0] * value
    state[1] = second + input_gain[1] * value
    state[2] = third + input_gain[2] * value
