"""Fixed-step integration of the rover model.

Classical fourth-order Runge-Kutta at the controller's step (0.01 s by default), with the inputs
held constant over the step (zero-order hold, as the controller and Genisa both assume).  The
fastest motor pole is about -32 1/s, so ``32 * 0.01 = 0.32`` sits well inside RK4's stability
region; the test suite measures the order (4) against ``scipy.integrate.solve_ivp``.
"""

from __future__ import annotations

import numpy as np

from .jit import allocating_kernel, inline_kernel, kernel
from .model import (
    CURRENT,
    N_MOTORS,
    N_STATES,
    SPEED,
    batch_inputs,
    motor_derivative_row,
    state_derivative_row,
)

# Rows of the per-rover scratch array that rk4_step_row needs: four slopes and one stage state.
RK4_SCRATCH_ROWS = 5


@kernel
def rk4_step_row(
    state,
    side_voltage,
    torque_gain,
    torque_offset,
    disturbance,
    parameters,
    dt,
    scratch,
    state_out,
    body_slope_known,
) -> None:
    """Advance one rover by ``dt`` seconds; ``scratch`` is a ``(5, 20)`` work array.

    ``state_out`` may not alias ``state``.  The stages loop over one call of the (inlined)
    right-hand side, so it is compiled once rather than four times.

    ``body_slope_known`` (1.0 or 0.0): ``scratch[0]`` already holds the body entries of the
    rate at this same ``state`` under the same ``torque_gain``, ``torque_offset`` and
    ``disturbance`` (under any voltages: the body's rates do not depend on them), so only the
    motors' are computed.  Genisa steps one state under several voltages; the rover's step
    starts where its readings' rate was computed
    (:func:`~rover_fdir_env.rover.advance_rovers`).  A float, not a bool: numba compiles a
    version of a kernel for each bool literal it is called with, and every caller passes it (one
    compiled version in all).
    """
    stage = scratch[4]
    for i in range(N_STATES):
        stage[i] = state[i]
    for k in range(4):
        slope = scratch[k]
        if k == 0 and body_slope_known != 0.0:
            motor_derivative_row(stage, side_voltage, parameters, slope)
        else:
            state_derivative_row(
                stage, side_voltage, torque_gain, torque_offset, disturbance, parameters, slope
            )
        if k < 3:  # the next stage's point: t + dt/2, t + dt/2, t + dt
            fraction = 0.5 if k < 2 else 1.0
            for i in range(N_STATES):
                stage[i] = state[i] + fraction * dt * slope[i]
    k1, k2, k3, k4 = scratch[0], scratch[1], scratch[2], scratch[3]
    for i in range(N_STATES):
        state_out[i] = state[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@inline_kernel
def motor_rk4_step_row(state, side_voltage, parameters, dt, scratch, state_out) -> None:
    """:func:`rk4_step_row` of the motor states alone (currents and speeds); the others in
    ``state_out`` are left as they are.

    The motors do not depend on the body (:mod:`~rover_fdir_env.model`), so these entries come
    out bit for bit as the whole-state step gives them, for a fifth of its work.
    """
    stage = scratch[4]
    for i in range(CURRENT, SPEED + N_MOTORS):
        stage[i] = state[i]
    for k in range(4):  # one inlined right-hand side, as in rk4_step_row
        slope = scratch[k]
        motor_derivative_row(stage, side_voltage, parameters, slope)
        if k < 3:
            fraction = 0.5 if k < 2 else 1.0
            for i in range(CURRENT, SPEED + N_MOTORS):
                stage[i] = state[i] + fraction * dt * slope[i]
    k1, k2, k3, k4 = scratch[0], scratch[1], scratch[2], scratch[3]
    for i in range(CURRENT, SPEED + N_MOTORS):
        state_out[i] = state[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@allocating_kernel
def _rk4_step_batch(states, side_voltages, torque_gain, torque_offset, disturbance, params, dt):
    next_states = np.empty_like(states)
    for env in range(states.shape[0]):
        scratch = np.empty((RK4_SCRATCH_ROWS, N_STATES))
        rk4_step_row(
            states[env],
            side_voltages[env],
            torque_gain[env],
            torque_offset[env],
            disturbance[env],
            params[env],
            dt,
            scratch,
            next_states[env],
            0.0,
        )
    return next_states


def rk4_step(
    states: np.ndarray,
    side_voltages: np.ndarray,
    parameters: np.ndarray,
    dt: float,
    torque_gain: np.ndarray | None = None,
    torque_offset: np.ndarray | None = None,
    disturbance: np.ndarray | None = None,
) -> np.ndarray:
    """One RK4 step of ``dt`` seconds for a batch of states ``(N, 20)`` and voltages ``(N, 2)``."""
    args = batch_inputs(states, side_voltages, parameters, torque_gain, torque_offset, disturbance)
    states, side_voltages, parameters, torque_gain, torque_offset, disturbance = args
    return _rk4_step_batch(
        states, side_voltages, torque_gain, torque_offset, disturbance, parameters, float(dt)
    )
