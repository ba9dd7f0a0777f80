"""Waypoint guidance and the heading/speed controller that closes the rover's loop.

The paper's controller gains are not public, so this is a choice of this project, written down here:
line-of-sight guidance to the next waypoint (accepted within 0.175 m), a critically damped
second-order prefilter on the heading reference (natural frequency 2.9 rad/s), a heading PID
(45, 3, 0.75) whose derivative uses the prefiltered reference rate minus the measured yaw rate (so
waypoint switches never kick it), and a speed PI (3, 13.75) on a first-order-filtered speed
reference.  Voltages are ``Vl = c_v + c_psi``, ``Vr = c_v - c_psi``, clipped to +-Vmax, with
conditional integration (no wind-up while saturated).  Smooth voltages matter: Genisa inverse
simulation assumes the input varies little over a step.

The controller sees only measurements: pose from motion capture, yaw rate from the gyro and the
forward speed from the encoders (the mean motor speed through the model's steady-state slip, see
:func:`encoder_ground_speed`), so sensor faults act on the closed loop as they would on a rover.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .jit import inline_kernel, kernel
from .model import ENCODER, GYRO_Z, N_MOTORS, YAW
from .parameters import (
    AIR_DENSITY,
    AREA_X,
    BASE_FRICTION,
    DRAG_COEFFICIENT,
    EFFICIENCY_OFFSET,
    EFFICIENCY_SLOPE,
    FRICTION_SURGE,
    GRAVITY,
    MASS,
    TORQUE_CONSTANT,
    VISCOUS_FRICTION,
    VOLTAGE_LIMIT,
    WHEEL_RADIUS,
)

DEFAULT_PATH: tuple[tuple[float, float], ...] = (
    (2.0, 0.0),
    (4.0, 1.5),
    (6.0, 0.0),
    (5.0, -3.0),
    (2.0, -3.5),
)
"""Waypoints [m] after the start at (0, 0) heading +x, shaped after the paper's Fig. 7."""


@dataclass(frozen=True)
class ControllerConfig:
    """Guidance and control settings (SI units; gains act on radians, m/s and volts)."""

    cruise_speed: float = 0.45  # m/s
    acceptance_radius: float = 0.175  # m
    heading_gains: tuple[float, float, float] = (45.0, 3.0, 0.75)  # V/rad, V/(rad s), V s/rad
    speed_gains: tuple[float, float] = (3.0, 13.75)  # V s/m, V/m
    heading_prefilter_frequency: float = 2.9  # rad/s, critically damped
    speed_reference_time_constant: float = 0.5  # s

    def __post_init__(self) -> None:
        positive = {
            "cruise_speed": self.cruise_speed,
            "acceptance_radius": self.acceptance_radius,
            "heading_prefilter_frequency": self.heading_prefilter_frequency,
            "speed_reference_time_constant": self.speed_reference_time_constant,
        }
        for name, value in positive.items():
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(
                    f"ControllerConfig.{name} must be positive and finite, got {value!r}"
                )
        for name, gains in (
            ("heading_gains", self.heading_gains),
            ("speed_gains", self.speed_gains),
        ):
            if not all(math.isfinite(g) and g >= 0.0 for g in gains):
                raise ValueError(
                    f"ControllerConfig.{name} must be non-negative and finite, got {gains!r}"
                )

    def to_vector(self) -> np.ndarray:
        """The gains and settings as the vector :func:`controller_step_row` reads."""
        return np.array(
            [
                self.cruise_speed,
                self.acceptance_radius,
                *self.heading_gains,
                *self.speed_gains,
                self.heading_prefilter_frequency,
                self.speed_reference_time_constant,
            ]
        )


# Layout of ControllerConfig.to_vector().
(
    CRUISE_SPEED,
    ACCEPTANCE_RADIUS,
    HEADING_KP,
    HEADING_KI,
    HEADING_KD,
    SPEED_KP,
    SPEED_KI,
    PREFILTER_FREQUENCY,
    SPEED_REFERENCE_TIME_CONSTANT,
) = range(9)

# Layout of the controller's own state (one row per rover).
CONTROLLER_STATE_NAMES = (
    "waypoint_index",
    "heading_reference",
    "heading_reference_rate",
    "heading_error_integral",
    "speed_reference",
    "speed_error_integral",
)
N_CONTROLLER_STATES = len(CONTROLLER_STATE_NAMES)
WAYPOINT_INDEX, HEADING_REF, HEADING_REF_RATE, HEADING_INTEGRAL, SPEED_REF, SPEED_INTEGRAL = range(
    N_CONTROLLER_STATES
)


@inline_kernel
def wrap_angle(angle: float) -> float:
    """Angle wrapped to [-pi, pi).

    An angle already in range skips the float modulo (a library call, the controller's costliest
    operation) and comes out bit for bit as through it: ``x % y == x`` for ``0 <= x < y``.
    """
    shifted = angle + math.pi
    if 0.0 <= shifted < 2.0 * math.pi:
        return shifted - math.pi
    return shifted % (2.0 * math.pi) - math.pi


@inline_kernel
def encoder_ground_speed(mean_motor_speed: float, parameters) -> float:
    """Forward speed [m/s] at which the model is in steady state for a mean motor speed [rad/s].

    In steady state the motor current is ``(b + xi) * Omega / Kt`` and the propulsion
    ``4 tau / Rw`` balances friction and drag, ``m g sigma_x u + 1/2 rho Cd Ax u^2``.
    """
    damping = parameters[VISCOUS_FRICTION] + parameters[BASE_FRICTION]
    current = damping * mean_motor_speed / parameters[TORQUE_CONSTANT]
    efficiency = parameters[EFFICIENCY_SLOPE] * current + parameters[EFFICIENCY_OFFSET]
    propulsion = (
        N_MOTORS * parameters[TORQUE_CONSTANT] * current * efficiency / parameters[WHEEL_RADIUS]
    )
    friction = parameters[MASS] * parameters[GRAVITY] * parameters[FRICTION_SURGE]
    drag = 0.5 * parameters[AIR_DENSITY] * parameters[DRAG_COEFFICIENT] * parameters[AREA_X]
    magnitude = abs(propulsion)
    speed = 2.0 * magnitude / (friction + math.sqrt(friction * friction + 4.0 * drag * magnitude))
    return speed if propulsion >= 0.0 else -speed


@kernel
def reset_controller_row(initial_yaw: float, controller_state) -> None:
    """Controller state at the start of a run: first waypoint, reference on the current heading."""
    controller_state[:] = 0.0
    controller_state[HEADING_REF] = initial_yaw


@inline_kernel
def controller_step_row(
    measured_output, waypoints, n_waypoints, gains, parameters, dt, controller_state, voltage_out
) -> None:
    """One control period: measurements (16) in, side voltages [V] out.

    Updates ``controller_state`` in place.
    """
    x = measured_output[0]
    y = measured_output[1]
    index = int(controller_state[WAYPOINT_INDEX])
    if index < n_waypoints:
        distance = math.hypot(waypoints[index, 0] - x, waypoints[index, 1] - y)
        if distance < gains[ACCEPTANCE_RADIUS]:
            index += 1
            controller_state[WAYPOINT_INDEX] = index
    if index < n_waypoints:
        desired_heading = math.atan2(waypoints[index, 1] - y, waypoints[index, 0] - x)
        desired_speed = gains[CRUISE_SPEED]
    else:  # path finished: stop and hold the heading
        desired_heading = controller_state[HEADING_REF]
        desired_speed = 0.0

    # Critically damped heading prefilter (semi-implicit Euler), on the wrapped reference error.
    omega = gains[PREFILTER_FREQUENCY]
    reference_error = wrap_angle(desired_heading - controller_state[HEADING_REF])
    controller_state[HEADING_REF_RATE] += dt * (
        omega * omega * reference_error - 2.0 * omega * controller_state[HEADING_REF_RATE]
    )
    controller_state[HEADING_REF] = wrap_angle(
        controller_state[HEADING_REF] + dt * controller_state[HEADING_REF_RATE]
    )
    controller_state[SPEED_REF] += (
        dt / gains[SPEED_REFERENCE_TIME_CONSTANT] * (desired_speed - controller_state[SPEED_REF])
    )

    heading_error = wrap_angle(controller_state[HEADING_REF] - measured_output[YAW])
    heading_error_rate = controller_state[HEADING_REF_RATE] - measured_output[GYRO_Z]
    mean_motor_speed = 0.0
    for motor in range(N_MOTORS):
        mean_motor_speed += measured_output[ENCODER + motor] / N_MOTORS
    speed_error = controller_state[SPEED_REF] - encoder_ground_speed(mean_motor_speed, parameters)

    heading_integral = controller_state[HEADING_INTEGRAL] + heading_error * dt
    speed_integral = controller_state[SPEED_INTEGRAL] + speed_error * dt
    heading_command = (
        gains[HEADING_KP] * heading_error
        + gains[HEADING_KI] * heading_integral
        + gains[HEADING_KD] * heading_error_rate
    )
    speed_command = gains[SPEED_KP] * speed_error + gains[SPEED_KI] * speed_integral
    limit = parameters[VOLTAGE_LIMIT]
    left = speed_command + heading_command
    right = speed_command - heading_command
    if abs(left) < limit and abs(right) < limit:  # conditional integration: no wind-up
        controller_state[HEADING_INTEGRAL] = heading_integral
        controller_state[SPEED_INTEGRAL] = speed_integral
    voltage_out[0] = min(max(left, -limit), limit)
    voltage_out[1] = min(max(right, -limit), limit)
