"""Online identification of the drive motors: the nominal model learns the rover it watches.

Parameter mismatch (a true rover a few per cent off its datasheet) is the residual suite's main
nuisance: a 5 % error in a motor constant moves an encoder's forward residual and every InvSim
voltage by an amount that follows the operating point, as large as the faults to be found.

The motor subsystem is linear and the body does not load it (``model.py``), so from voltage to
motor speed ``W`` it is exactly one ODE with three lumped coefficients::

    V = a2 W'' + a1 W' + a0 W,   a2 = L Jm / Kt,   a1 = (L B + R Jm) / Kt,   a0 = R B / Kt + Ke

with ``B = b + xi``.  Voltage and speed pass through the same order-3 state-variable filter
(:mod:`~rover_fdir_env.filters`), which keeps the equation exact for the filtered signals and
gives ``W'`` and ``W''`` without differencing noise; recursive least squares (RLS) fits the
coefficients on every motor's row at every step, from a prior at the nominal values (20 %
relative standard deviation, so directions the data do not excite stay nominal).  With ``Kt``,
``Jm`` and ``B`` kept nominal, ``L = a2 Kt / Jm``, ``R = (a1 Kt - L B) / Jm`` and
``Ke = a0 - R B / Kt``: the voltage-to-speed behaviour is then the true one, whatever mix of
constants was off.  The torque a current makes (``Kt`` and the efficiency) is not identifiable
from voltage and speed alone and stays nominal.  Measured here (``tests/test_identification.py``):
``a0``, the steady gain, comes within 0.2 % of the true value; ``a1`` and ``a2`` are biased low
(a few and about 20 per cent) by the encoder quantisation in the filtered derivatives, an
errors-in-variables bias an instrumental-variable fit would remove.

*Body parameters* (mass, friction, yaw inertia) are not identified: a fit of the surge and yaw
equations over the same window was tried and made the residuals worse (the first second barely
excites yaw, and a load biases the friction), so the body model stays nominal.

*When it learns.*  From the start of each episode until ``SuiteConfig.identification_time``
(1 s by default, the fault-free start every sampled scenario guarantees,
``scenarios.MIN_FAULT_FREE_START``); then the estimates are frozen and written into the nominal
model every estimator uses (forward model and InvSim modules alike).  The start from rest is a
step response of the motors, which excites all three coefficients.  A fault that acts before the
freeze is partly learnt as normal behaviour: the price of a fixed window, chosen over a change
detector because a detector fed by the residuals it is calibrating can be fooled by a slow ramp.
Each written value stays within a factor of two of nominal.
"""

from __future__ import annotations

from . import redundancy
from .filters import third_order_step_row
from .jit import inline_kernel, kernel
from .parameters import (
    BACK_EMF_CONSTANT,
    BASE_FRICTION,
    INDUCTANCE,
    MOTOR_INERTIA,
    RESISTANCE,
    TORQUE_CONSTANT,
    VISCOUS_FRICTION,
)

N_COEFFICIENTS = 3
PRIOR_RELATIVE_STD = 0.2
"""Prior standard deviation of each coefficient, relative to its nominal value."""
EQUATION_ERROR_STD = 0.01
"""Standard deviation [V] of the filtered voltage equation's error (encoder quantisation)."""
LARGEST_CHANGE = 2.0
"""An identified parameter stays within this factor of its nominal value."""


@inline_kernel
def motor_coefficients_row(parameters, coefficients_out) -> None:
    """``(a0, a1, a2)`` of a parameter row: V = a2 W'' + a1 W' + a0 W."""
    damping = parameters[VISCOUS_FRICTION] + parameters[BASE_FRICTION]
    torque_constant = parameters[TORQUE_CONSTANT]
    inertia = parameters[MOTOR_INERTIA]
    resistance = parameters[RESISTANCE]
    inductance = parameters[INDUCTANCE]
    coefficients_out[0] = resistance * damping / torque_constant + parameters[BACK_EMF_CONSTANT]
    coefficients_out[1] = (inductance * damping + resistance * inertia) / torque_constant
    coefficients_out[2] = inductance * inertia / torque_constant


@inline_kernel
def reset_identification_row(parameters, coefficients_out, covariance_out) -> None:
    """Start RLS at the nominal coefficients with the prior covariance (in units of the error)."""
    motor_coefficients_row(parameters, coefficients_out)
    covariance_out[:, :] = 0.0
    for k in range(N_COEFFICIENTS):
        relative = PRIOR_RELATIVE_STD * coefficients_out[k] / EQUATION_ERROR_STD
        covariance_out[k, k] = relative * relative


@inline_kernel
def identification_update_row(coefficients, covariance, regressor, measurement, gain_work) -> None:
    """One RLS update of one regression: ``measurement ~ regressor . coefficients``."""
    size = coefficients.shape[0]
    predicted = 0.0
    for i in range(size):
        predicted += regressor[i] * coefficients[i]
        total = 0.0
        for j in range(size):
            total += covariance[i, j] * regressor[j]
        gain_work[i] = total
    denominator = 1.0
    for i in range(size):
        denominator += regressor[i] * gain_work[i]
    error = measurement - predicted
    for i in range(size):
        coefficients[i] += gain_work[i] * error / denominator
    for i in range(size):
        for j in range(size):
            covariance[i, j] -= gain_work[i] * gain_work[j] / denominator


@inline_kernel
def _bounded(value: float, nominal: float) -> float:
    return min(max(value, nominal / LARGEST_CHANGE), nominal * LARGEST_CHANGE)


@inline_kernel
def apply_coefficients_row(coefficients, parameters) -> None:
    """Write identified ``(a0, a1, a2)`` into ``parameters`` as ``L``, ``R`` and ``Ke``."""
    damping = parameters[VISCOUS_FRICTION] + parameters[BASE_FRICTION]
    torque_constant = parameters[TORQUE_CONSTANT]
    inertia = parameters[MOTOR_INERTIA]
    inductance = _bounded(coefficients[2] * torque_constant / inertia, parameters[INDUCTANCE])
    resistance = _bounded(
        (coefficients[1] * torque_constant - inductance * damping) / inertia,
        parameters[RESISTANCE],
    )
    back_emf = _bounded(
        coefficients[0] - resistance * damping / torque_constant, parameters[BACK_EMF_CONSTANT]
    )
    parameters[INDUCTANCE] = inductance
    parameters[RESISTANCE] = resistance
    parameters[BACK_EMF_CONSTANT] = back_emf


# Rows of the identification's own filter bank (the redundancy filter's order and bandwidth).
VOLTAGE_LEFT, VOLTAGE_RIGHT = range(2)
N_FILTER_ROWS = 2


@kernel
def identification_step_row(
    filters, redundancy_state, side_voltage, transition, input_gain, coefficients, covariance, work
) -> None:
    """Filter this sample's voltages and update the fit with every motor's row.

    ``redundancy_state`` supplies the filtered encoders (:mod:`~rover_fdir_env.redundancy`);
    ``work`` holds 3 floats.
    """
    third_order_step_row(filters[VOLTAGE_LEFT], transition, input_gain, side_voltage[0])
    third_order_step_row(filters[VOLTAGE_RIGHT], transition, input_gain, side_voltage[1])
    for motor in range(4):
        identification_update_row(
            coefficients,
            covariance,
            redundancy_state[redundancy.ENCODERS + motor],
            filters[VOLTAGE_LEFT + motor // 2, 0],
            work,
        )
