"""Genisa inverse simulation (paper section 3, Fig. 3), batched and compiled.

At each step, from the module's accepted state ``x_k``, Newton-Raphson finds the side voltages
``u_k`` (held over the step) whose one-step RK4 integration makes the module's two *driving
quantities* at ``t_{k+1}`` match the measured ones; ``x_{k+1}`` is then accepted.

A driving quantity is an output channel of *order* 0 (the output itself, e.g. ``accel_x``, which
has relative degree 1 from the voltages) or of order 1 (its time derivative plus a small feedback
of the output itself, ``dy/dt + k y``, for channels of relative degree 2 such as ``gyro_z`` and the
encoders).  Matching a degree-2 output directly makes the solution ring (a sampling zero near -1
becomes a pole of the inverse); the ``k y`` term, k about 2 1/s, stops the integral drifting
(the stabilisation the project's model specification gives).  Order-1 channels must be states
of the model (pose, gyros, encoders).

An order-0 accelerometer channel has no measured lower-order signal of its own, so a bias in it
would be integrated by the model's velocity without bound (0.02 m/s^2 for 15 s is 0.3 m/s, and
about 2 V of input residual to hold the extra friction).  Its feedback gain therefore ties the
model's body velocity to the one motion capture measures (the position rates rotated into the
body frame): the module matches ``a_x + k u`` against ``a_x,measured + k u_mocap`` (``a_y`` with
the sway velocity), which bounds the drift to ``bias / k``.  Motion capture and the IMU are the
rigid body's sensors together (paper Fig. 6); in the exact paper cases the term cancels.

Newton uses a forward-difference Jacobian (2 extra RK4 steps) kept from step to step and
corrected by Broyden's rank-one update after every iteration (recomputed when an iteration fails
to cut the mismatch fourfold), solves the 2x2 system
in closed form, damps each update to ``max_step`` volts, bounds the voltages to
``+-input_bound`` and stops on the size of the proposed update (the Jacobian is small, so an output
tolerance would mislead).  A step that cannot match (an accelerometer bias asks for more torque
than the motors' 0.237 N m peak) ends unconverged after ``max_iterations`` with finite values:
non-convergence is a symptom, reported per step, never a crash or a NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .integrators import RK4_SCRATCH_ROWS, motor_rk4_step_row, rk4_step, rk4_step_row
from .jit import allocating_kernel, forced_inline_kernel, inline_kernel, kernel
from .model import (
    ACCEL_X,
    N_MOTORS,
    N_OUTPUTS,
    N_STATES,
    OUTPUT_NAMES,
    OUTPUT_STATE,
    SPEED,
    SURGE,
    VELOCITY,
    YAW,
    batch_rows,
    body_acceleration_row,
    body_force_moment,
    motor_derivative_row,
    outputs_from_force_row,
    pose_rate_row,
)
from .timing import KERNEL_STEP

# Layout of a compiled module row and of the Newton settings vector.
CHANNEL_0, CHANNEL_1, ORDER_0, ORDER_1, GAIN_0, GAIN_1 = range(6)
N_MODULE_FIELDS = 6
TOLERANCE, MAX_ITERATIONS, MAX_STEP, INPUT_BOUND, DIFFERENCE_STEP = range(5)
# Per-step diagnostics of each module.
DIAGNOSTIC_NAMES = ("iterations", "converged", "mismatch")
N_DIAGNOSTICS = 3
# Rows of genisa_step_row's work array: RK4 scratch (5), driving-quantity scratch (2), a probe
# state, zeros for the nominal model's fault and load inputs, and the small vectors of Newton.
QUANTITY_WORK = RK4_SCRATCH_ROWS
PROBE_STATE = RK4_SCRATCH_ROWS + 2
ZEROS = PROBE_STATE + 1
NEWTON = ZEROS + 1
N_GENISA_WORK_ROWS = NEWTON + 1
# A chord iteration must cut the mismatch at least this much, or the Jacobian is recomputed.
CONTRACTION = 0.25


@dataclass(frozen=True)
class InvSimModule:
    """An InvSim module: its name (the estimator name in residuals) and its two driving channels.

    ``orders[j]`` is 0 (match the output) or 1 (match ``d/dt y + feedback_gains[j] * y``).
    """

    name: str
    channels: tuple[str, str]
    orders: tuple[int, int]
    feedback_gains: tuple[float, float] = (2.0, 2.0)

    def __post_init__(self) -> None:
        if not self.name.startswith("invsim_") or not self.name.replace("_", "").isalnum():
            raise ValueError(f"InvSimModule.name must look like 'invsim_<word>', got {self.name!r}")
        if len(self.channels) != 2 or len(set(self.channels)) != 2:
            raise ValueError(
                f"InvSimModule.channels must be two different outputs, got {self.channels!r}"
            )
        for channel, order, gain in zip(
            self.channels, self.orders, self.feedback_gains, strict=True
        ):
            if channel not in OUTPUT_NAMES:
                raise ValueError(
                    f"InvSimModule.channels: {channel!r} is not an output; "
                    f"allowed: {', '.join(OUTPUT_NAMES)}"
                )
            if order not in (0, 1):
                raise ValueError(f"InvSimModule.orders must be 0 or 1, got {order!r} for {channel}")
            if order == 1 and OUTPUT_STATE[OUTPUT_NAMES.index(channel)] < 0:
                raise ValueError(
                    f"InvSimModule.orders: {channel} has no model rate, so its order must be 0"
                )
            if not math.isfinite(gain) or gain < 0.0:
                raise ValueError(
                    f"InvSimModule.feedback_gains must be finite and >= 0, got {gain!r}"
                )
            if order == 0 and gain > 0.0 and channel not in ("accel_x", "accel_y"):
                raise ValueError(
                    f"InvSimModule.feedback_gains: an order-0 channel takes feedback only for "
                    f"accel_x and accel_y (velocity from motion capture); set 0 for {channel}"
                )

    @property
    def has_velocity_feedback(self) -> bool:
        """True when an accelerometer channel ties the module's velocity to motion capture."""
        return any(
            order == 0 and gain > 0.0
            for order, gain in zip(self.orders, self.feedback_gains, strict=True)
        )

    def to_vector(self) -> np.ndarray:
        """The compiled row: channel indices, orders, feedback gains."""
        return np.array(
            [OUTPUT_NAMES.index(c) for c in self.channels]
            + list(self.orders)
            + list(self.feedback_gains),
            dtype=np.float64,
        )


IMU_MODULE = InvSimModule("invsim_imu", ("accel_x", "gyro_z"), (0, 1), (2.0, 2.0))
"""Driven by the IMU: forward specific force (with motion-capture velocity feedback) and the rate
of the yaw rate (the model specification's default gains)."""
ENCODER_MODULE = InvSimModule("invsim_encoder", ("encoder_1", "encoder_4"), (1, 1), (2.0, 2.0))
"""Driven by the rates of the rear-left and rear-right encoders."""


@dataclass(frozen=True)
class NewtonSettings:
    """Damped, bounded Newton-Raphson: tolerance and damping in volts."""

    tolerance: float = 1e-8  # V, on the size of the proposed update
    max_iterations: int = 12
    max_step: float = 2.0  # V per iteration
    input_bound: float = 24.0  # V, twice the supply limit
    difference_step: float = 1e-6  # V, finite-difference Jacobian

    def __post_init__(self) -> None:
        for name in ("tolerance", "max_step", "input_bound", "difference_step"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"NewtonSettings.{name} must be positive, got {value!r}")
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError(
                "NewtonSettings.max_iterations must be an integer >= 1, "
                f"got {self.max_iterations!r}"
            )

    def to_vector(self) -> np.ndarray:
        """The settings vector :func:`genisa_step_row` reads."""
        return np.array(
            [
                self.tolerance,
                self.max_iterations,
                self.max_step,
                self.input_bound,
                self.difference_step,
            ]
        )


@inline_kernel
def driving_quantities_row(
    state, side_voltage, module, parameters, zeros4, zeros6, work, quantities_out
):
    """The module's two driving quantities of the nominal model at ``state``.

    Only what the channels need is evaluated: the motor subsystem alone when every channel is an
    encoder's (the motors do not depend on the body), else the body force, once for the
    accelerations and the sensor model, and the pose's rates (the heading's cosine and sine)
    only for a channel that is the rate of a pose output.
    """
    outputs = work[0, :N_OUTPUTS]
    derivative = work[1]
    reads_accelerometer = False
    needs_body_rates = False
    needs_pose_rates = False
    for j in range(2):
        source = OUTPUT_STATE[int(module[CHANNEL_0 + j])]
        reads_accelerometer |= source < 0
        needs_body_rates |= module[ORDER_0 + j] == 1 and source < SPEED
        needs_pose_rates |= module[ORDER_0 + j] == 1 and 0 <= source < VELOCITY
    if reads_accelerometer or needs_body_rates:  # one body force serves both
        forces = body_force_moment(state, zeros4, zeros4, zeros6, parameters)
        if needs_pose_rates:
            pose_rate_row(state, derivative)
        body_acceleration_row(state, forces, parameters, derivative)
        motor_derivative_row(state, side_voltage, parameters, derivative)
        outputs_from_force_row(state, forces, parameters, outputs)
    elif module[ORDER_0] + module[ORDER_1] > 0:
        motor_derivative_row(state, side_voltage, parameters, derivative)
    for j in range(2):
        channel = int(module[CHANNEL_0 + j])
        gain = module[GAIN_0 + j]
        source = OUTPUT_STATE[channel]
        value = outputs[channel] if source < 0 else state[source]
        if module[ORDER_0 + j] == 0:
            quantities_out[j] = value
            if gain > 0.0:  # accelerometer: velocity feedback (module docstring)
                quantities_out[j] += gain * state[SURGE + channel - ACCEL_X]
        else:
            quantities_out[j] = derivative[source] + gain * value


@inline_kernel
def measured_quantities_row(module, measured_output, measured_rate, quantities_out) -> None:
    """The same two quantities from the measurements (rate = measured or filtered derivative)."""
    for j in range(2):
        channel = int(module[CHANNEL_0 + j])
        gain = module[GAIN_0 + j]
        if module[ORDER_0 + j] == 0:
            quantities_out[j] = measured_output[channel]
            if gain > 0.0:  # body velocity from the motion-capture position rates
                cos_yaw = math.cos(measured_output[YAW])
                sin_yaw = math.sin(measured_output[YAW])
                if channel == ACCEL_X:
                    velocity = cos_yaw * measured_rate[0] + sin_yaw * measured_rate[1]
                else:
                    velocity = -sin_yaw * measured_rate[0] + cos_yaw * measured_rate[1]
                quantities_out[j] += gain * velocity
        else:
            quantities_out[j] = measured_rate[channel] + gain * measured_output[channel]


@inline_kernel
def reads_motors_only(module) -> bool:
    """Whether both of the module's channels read motor states (encoders), which the motors'
    own subsystem determines without the body."""
    return OUTPUT_STATE[int(module[CHANNEL_0])] >= SPEED and (
        OUTPUT_STATE[int(module[CHANNEL_1])] >= SPEED
    )


@forced_inline_kernel
def _mismatch(
    state,
    side_voltage,
    module,
    parameters,
    dt,
    target,
    work,
    next_state_out,
    mismatch_out,
    body_slope_known,
) -> None:
    """One RK4 step from ``state`` under ``side_voltage``; mismatch of the driving quantities.

    For a module that reads the motors only, only the motor states are stepped (the others in
    ``next_state_out`` are left as they are; :func:`genisa_step_row` completes the state once).
    ``body_slope_known`` (1.0 or 0.0): an earlier call of this Genisa step left the body's first
    RK4 slope in ``work`` (see :func:`~rover_fdir_env.integrators.rk4_step_row`).
    """
    zeros4 = work[ZEROS, :N_MOTORS]
    zeros6 = work[ZEROS, N_MOTORS : N_MOTORS + 6]
    if reads_motors_only(module):
        motor_rk4_step_row(
            state, side_voltage, parameters, dt, work[:RK4_SCRATCH_ROWS], next_state_out
        )
    else:
        rk4_step_row(
            state,
            side_voltage,
            zeros4,
            zeros4,
            zeros6,
            parameters,
            dt,
            work[:RK4_SCRATCH_ROWS],
            next_state_out,
            body_slope_known,
        )
    driving_quantities_row(
        next_state_out,
        side_voltage,
        module,
        parameters,
        zeros4,
        zeros6,
        work[QUANTITY_WORK : QUANTITY_WORK + 2],
        mismatch_out,
    )
    mismatch_out[0] -= target[0]
    mismatch_out[1] -= target[1]


@kernel
def _jacobian(
    state, side_voltage, module, parameters, dt, target, base_mismatch, step, work, jacobian_out
) -> None:
    """Forward-difference Jacobian of the mismatch with respect to the two voltages (at a state
    that :func:`_mismatch` has stepped already in this Genisa step)."""
    probe_voltage = work[NEWTON, 2:4]
    probe_mismatch = work[NEWTON, 4:6]
    for j in range(2):
        probe_voltage[0] = side_voltage[0]
        probe_voltage[1] = side_voltage[1]
        probe_voltage[j] += step
        _mismatch(
            state,
            probe_voltage,
            module,
            parameters,
            dt,
            target,
            work,
            work[PROBE_STATE],
            probe_mismatch,
            1.0,
        )
        jacobian_out[0, j] = (probe_mismatch[0] - base_mismatch[0]) / step
        jacobian_out[1, j] = (probe_mismatch[1] - base_mismatch[1]) / step


@forced_inline_kernel
def genisa_step_row(
    state,
    guess,
    target,
    module,
    parameters,
    settings,
    dt,
    work,
    jacobian,
    next_state_out,
    voltage_out,
    body_slope_known,
):
    """Solve one Genisa step in place: ``voltage_out`` and ``next_state_out`` get the solution.

    ``work`` is a ``(N_GENISA_WORK_ROWS, 20)`` scratch array.  ``body_slope_known`` (1.0 or
    0.0): its first row already holds the body entries of the nominal model's rate at ``state``
    (the suite keeps them from the step that accepted ``state``), so no RK4 step of this call
    computes them (see :func:`~rover_fdir_env.integrators.rk4_step_row`).  ``jacobian`` (2 x 2)
    carries the chord Jacobian from step to step (NaN in ``[0, 0]``: compute one now); it is
    refreshed when an iteration contracts the mismatch by less than ``CONTRACTION``.  Newton
    stops when the update it proposes is below the tolerance, so a converged step costs no extra
    integration.  Returns ``(iterations, converged, mismatch)``: updates made, whether the last
    proposal was below the tolerance, and the larger absolute error of the two driving
    quantities.
    """
    work[ZEROS] = 0.0
    mismatch = work[NEWTON, 0:2]
    tolerance = settings[TOLERANCE]
    max_iterations = int(settings[MAX_ITERATIONS])
    max_step = settings[MAX_STEP]
    bound = settings[INPUT_BOUND]
    step = settings[DIFFERENCE_STEP]

    voltage_out[0] = min(max(guess[0], -bound), bound)
    voltage_out[1] = min(max(guess[1], -bound), bound)
    _mismatch(
        state,
        voltage_out,
        module,
        parameters,
        dt,
        target,
        work,
        next_state_out,
        mismatch,
        body_slope_known,
    )
    error = max(abs(mismatch[0]), abs(mismatch[1]))
    fresh = False
    if math.isnan(jacobian[0, 0]):
        _jacobian(
            state, voltage_out, module, parameters, dt, target, mismatch, step, work, jacobian
        )
        fresh = True
    converged = False
    iterations = 0
    while True:
        determinant = jacobian[0, 0] * jacobian[1, 1] - jacobian[0, 1] * jacobian[1, 0]
        if not abs(determinant) > 1e-300:
            if fresh:
                break  # singular (or NaN) even when fresh: no direction to move in
            _jacobian(
                state, voltage_out, module, parameters, dt, target, mismatch, step, work, jacobian
            )
            fresh = True
            continue
        delta_0 = (jacobian[1, 1] * mismatch[0] - jacobian[0, 1] * mismatch[1]) / determinant
        delta_1 = (jacobian[0, 0] * mismatch[1] - jacobian[1, 0] * mismatch[0]) / determinant
        size = max(abs(delta_0), abs(delta_1))
        if size <= tolerance:
            converged = True
            break
        if iterations == max_iterations:
            break
        if size > max_step:
            delta_0 *= max_step / size
            delta_1 *= max_step / size
        new_0 = min(max(voltage_out[0] - delta_0, -bound), bound)
        new_1 = min(max(voltage_out[1] - delta_1, -bound), bound)
        if new_0 == voltage_out[0] and new_1 == voltage_out[1]:
            break  # pinned at the bound
        moved_0 = new_0 - voltage_out[0]
        moved_1 = new_1 - voltage_out[1]
        voltage_out[0] = new_0
        voltage_out[1] = new_1
        iterations += 1
        previous_0 = mismatch[0]
        previous_1 = mismatch[1]
        _mismatch(
            state, voltage_out, module, parameters, dt, target, work, next_state_out, mismatch, 1.0
        )
        new_error = max(abs(mismatch[0]), abs(mismatch[1]))
        fresh = False
        if new_error > CONTRACTION * error:  # the chord direction stopped helping
            _jacobian(
                state, voltage_out, module, parameters, dt, target, mismatch, step, work, jacobian
            )
            fresh = True
        else:  # Broyden's rank-one update keeps the chord Jacobian current at no cost
            moved_squared = moved_0 * moved_0 + moved_1 * moved_1
            surprise_0 = (
                mismatch[0] - previous_0 - (jacobian[0, 0] * moved_0 + jacobian[0, 1] * moved_1)
            )
            surprise_1 = (
                mismatch[1] - previous_1 - (jacobian[1, 0] * moved_0 + jacobian[1, 1] * moved_1)
            )
            jacobian[0, 0] += surprise_0 * moved_0 / moved_squared
            jacobian[0, 1] += surprise_0 * moved_1 / moved_squared
            jacobian[1, 0] += surprise_1 * moved_0 / moved_squared
            jacobian[1, 1] += surprise_1 * moved_1 / moved_squared
        error = new_error
    if reads_motors_only(module):  # the whole state at the voltages found (the last mismatch's)
        rk4_step_row(  # the motors' steps above left the body entries of the first row alone
            state,
            voltage_out,
            work[ZEROS, :N_MOTORS],
            work[ZEROS, :N_MOTORS],
            work[ZEROS, N_MOTORS : N_MOTORS + 6],
            parameters,
            dt,
            work[:RK4_SCRATCH_ROWS],
            next_state_out,
            body_slope_known,
        )
    return iterations, converged, error


@allocating_kernel
def _genisa_step_batch(states, guesses, targets, module, parameters, settings, dt):
    n = states.shape[0]
    next_states = np.empty_like(states)
    voltages = np.empty((n, 2))
    diagnostics = np.empty((n, N_DIAGNOSTICS))
    for env in range(n):
        work = np.empty((N_GENISA_WORK_ROWS, N_STATES))
        jacobian = np.full((2, 2), np.nan)
        iterations, converged, mismatch = genisa_step_row(
            states[env],
            guesses[env],
            targets[env],
            module,
            parameters[env],
            settings,
            dt,
            work,
            jacobian,
            next_states[env],
            voltages[env],
            0.0,
        )
        diagnostics[env, 0] = iterations
        diagnostics[env, 1] = 1.0 if converged else 0.0
        diagnostics[env, 2] = mismatch
    return voltages, next_states, diagnostics


@allocating_kernel
def _driving_quantities_batch(states, voltages, module, parameters):
    n = states.shape[0]
    quantities = np.empty((n, 2))
    for env in range(n):
        work = np.empty((2, N_STATES))
        zeros4 = np.zeros(N_MOTORS)
        zeros6 = np.zeros(6)
        driving_quantities_row(
            states[env],
            voltages[env],
            module,
            parameters[env],
            zeros4,
            zeros6,
            work,
            quantities[env],
        )
    return quantities


def genisa_step(
    states: np.ndarray,
    guesses: np.ndarray,
    targets: np.ndarray,
    module: InvSimModule,
    parameters: np.ndarray,
    dt: float = KERNEL_STEP,
    settings: NewtonSettings | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Genisa step for a batch: states ``(N, 20)``, guesses and targets ``(N, 2)``.

    Returns the voltages ``(N, 2)``, the accepted next states ``(N, 20)`` and the diagnostics
    ``(N, 3)`` (iterations, converged, mismatch).
    """
    states = np.array(np.atleast_2d(states), dtype=np.float64, order="C")
    n = states.shape[0]
    return _genisa_step_batch(
        states,
        batch_rows(guesses, n, 2),
        batch_rows(targets, n, 2),
        module.to_vector(),
        batch_rows(parameters, n, parameters.shape[-1]),
        (settings or NewtonSettings()).to_vector(),
        float(dt),
    )


def one_step_driving_quantities(
    states: np.ndarray,
    voltages: np.ndarray,
    module: InvSimModule,
    parameters: np.ndarray,
    dt: float = KERNEL_STEP,
) -> np.ndarray:
    """The map Newton inverts: voltages held over one RK4 step -> driving quantities at its end."""
    states = np.atleast_2d(states)
    n = states.shape[0]
    voltages = batch_rows(voltages, n, 2)
    next_states = rk4_step(states, voltages, parameters, dt)
    params = batch_rows(parameters, n, parameters.shape[-1])
    return _driving_quantities_batch(next_states, voltages, module.to_vector(), params)
