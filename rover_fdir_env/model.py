"""The rover's equations of motion and sensors (paper eqs 9-22), written once for numba.

State vector (20 entries, SI units), in this order::

    position_x, position_y, position_z        world frame W, z down                  [m]
    roll, pitch, yaw                          Euler angles of body B in W            [rad]
    surge_velocity, sway_velocity, heave_velocity   body-frame velocity v            [m/s]
    roll_rate, pitch_rate, yaw_rate           body-frame angular velocity omega      [rad/s]
    motor_current_1 .. motor_current_4        armature currents                      [A]
    motor_speed_1 .. motor_speed_4            motor (wheel) speeds                   [rad/s]

Motors are numbered clockwise from the rear-left (1 rear-left, 2 front-left, 3 front-right,
4 rear-right); the left pair gets the left voltage and the right pair the right voltage.
Yaw is positive from x toward y, i.e. a right turn with z pointing down.

The rigid body is the full 6-DOF Newton-Euler model; it is held on the horizontal plane by the
ground contact, whose reaction cancels the heave, roll and pitch accelerations (see
:func:`state_derivative_row`).  The motors are not loaded by the body (the paper's model): the
motor subsystem is linear and independent of the rigid body, the body is driven by the motor
torques.

Each ``*_row`` function works on one rover and writes into preallocated arrays, so the compiled
batch kernels (``integrators.py``, ``rover.py``, ``residuals.py``) can call them without
allocating; the public batched functions (:func:`state_derivative`, :func:`sensor_outputs`)
loop them over a leading batch axis.
"""

from __future__ import annotations

import math

import numpy as np

from .jit import allocating_kernel, inline_kernel
from .parameters import (
    AIR_DENSITY,
    AREA_X,
    AREA_Y,
    BACK_EMF_CONSTANT,
    BASE_FRICTION,
    DRAG_COEFFICIENT,
    EFFICIENCY_OFFSET,
    EFFICIENCY_SLOPE,
    FRICTION_HEAVE,
    FRICTION_PITCH,
    FRICTION_ROLL,
    FRICTION_SURGE,
    FRICTION_SWAY,
    FRICTION_YAW,
    GRAVITY,
    INDUCTANCE,
    INERTIA_XX,
    INERTIA_YY,
    INERTIA_ZZ,
    MASS,
    MOTOR_INERTIA,
    RESISTANCE,
    TORQUE_CONSTANT,
    VISCOUS_FRICTION,
    WHEEL_MOMENT_ARM,
    WHEEL_RADIUS,
)

POSE_NAMES: tuple[str, ...] = (
    "position_x",
    "position_y",
    "position_z",
    "roll",
    "pitch",
    "yaw",
)
"""The pose: the first six states, and the motion-capture outputs that read them."""
STATE_NAMES: tuple[str, ...] = (
    *POSE_NAMES,
    "surge_velocity",
    "sway_velocity",
    "heave_velocity",
    "roll_rate",
    "pitch_rate",
    "yaw_rate",
    "motor_current_1",
    "motor_current_2",
    "motor_current_3",
    "motor_current_4",
    "motor_speed_1",
    "motor_speed_2",
    "motor_speed_3",
    "motor_speed_4",
)
N_STATES = len(STATE_NAMES)
OUTPUT_NAMES: tuple[str, ...] = (
    *POSE_NAMES,
    "accel_x",
    "accel_y",
    "accel_z",
    "gyro_x",
    "gyro_y",
    "gyro_z",
    "encoder_1",
    "encoder_2",
    "encoder_3",
    "encoder_4",
)
N_OUTPUTS = len(OUTPUT_NAMES)
INPUT_NAMES: tuple[str, ...] = ("voltage_left", "voltage_right")
PROCESS_NAMES: tuple[str, ...] = ("torque_1", "torque_2", "torque_3", "torque_4")
N_MOTORS = 4

# State indices used by the kernels.
POSITION = 0  # x, y, z at 0, 1, 2
ATTITUDE = 3  # roll, pitch, yaw at 3, 4, 5
YAW = 5
VELOCITY = 6  # surge, sway, heave at 6, 7, 8
SURGE = 6
SWAY = 7
RATE = 9  # roll, pitch, yaw rates at 9, 10, 11
YAW_RATE = 11
CURRENT = 12  # motor currents at 12..15
SPEED = 16  # motor speeds at 16..19
# Output indices used by the kernels.
ACCEL = 6
ACCEL_X = 6
GYRO = 9
GYRO_Z = 11
ENCODER = 12

# State each sensor reads directly (its rate is that state's derivative); -1 for the
# accelerometers, whose specific force is a function of the state.
OUTPUT_STATE = np.array([0, 1, 2, 3, 4, 5, -1, -1, -1, 9, 10, 11, 16, 17, 18, 19])
# Side of each motor for the yaw moment: +1 left (pushes the nose right), -1 right.
MOTOR_SIDE = np.array([1.0, 1.0, -1.0, -1.0])
SIDE_TWIN = (1, 0, 3, 2)
"""The other motor of each motor's side (0-based): the model drives both with the side's voltage
and the same parameters, so from one state they move alike."""
PLANE_LOCKED_OUTPUTS: tuple[str, ...] = (
    "position_z",
    "roll",
    "pitch",
    "accel_z",
    "gyro_x",
    "gyro_y",
)
"""Outputs the ground contact holds in the model (:func:`body_acceleration_row`: no heave,
roll or pitch acceleration).  From a level start (:data:`LEVEL_STATES` zero) roll and pitch stay
zero, so these outputs follow only the start state, whatever drives the model: two models that
start from one state give them alike.  Tilted, the pitch rate and the height take up the yaw rate
and the speed, and they do not."""
LEVEL_STATES: tuple[int, ...] = (ATTITUDE, ATTITUDE + 1, RATE, RATE + 1)
"""Roll, pitch and their rates: zero in a level start."""
# Below this speed [m/s] the slip angle (eq 15) is undefined and taken as zero.
SLIP_SPEED_THRESHOLD = 1e-6
MAX_SLIP_ANGLE = 0.35
"""Largest slip angle [rad] (20 deg) by which the traction force turns (see body_force_moment)."""
MAX_SIN_SLIP = math.sin(MAX_SLIP_ANGLE)


@inline_kernel
def _cos_sin(angle: float) -> tuple[float, float]:
    """``(cos, sin)`` of an angle; exact and free for 0, the roll and pitch of a planar rover."""
    if angle == 0.0:
        return 1.0, 0.0
    return math.cos(angle), math.sin(angle)


@inline_kernel
def motor_torque(current: float, parameters: np.ndarray) -> float:
    """Shaft torque [N m] of one motor from its current [A] (eq 18, signed-current efficiency)."""
    efficiency = parameters[EFFICIENCY_SLOPE] * current + parameters[EFFICIENCY_OFFSET]
    return parameters[TORQUE_CONSTANT] * current * efficiency


@inline_kernel
def wheel_torque(state, motor: int, torque_gain, torque_offset, parameters) -> float:
    """Torque [N m] of one wheel with process faults applied: ``tau * (1 + gain) + offset``."""
    nominal = motor_torque(state[CURRENT + motor], parameters)
    return nominal * (1.0 + torque_gain[motor]) + torque_offset[motor]


@inline_kernel
def process_torques_row(state, torque_gain, torque_offset, parameters, torque_out) -> None:
    """The four wheel torques [N m] (the paper's process variables p, eq 25)."""
    for motor in range(N_MOTORS):
        torque_out[motor] = wheel_torque(state, motor, torque_gain, torque_offset, parameters)


@inline_kernel
def body_force_moment(state, torque_gain, torque_offset, disturbance, parameters):
    """Net body-frame force [N] and moment [N m] (eqs 13-15) plus an external disturbance.

    Returns ``(Fx, Fy, Fz, Mx, My, Mz)``.  ``disturbance`` holds a body-frame force (3) then
    moment (3), e.g. soft soil or wind; it is not a fault.

    The traction force turns with the slip angle ``beta = asin(v / |v|)`` (eqs 13-15), a
    small-angle model of the tyres' lateral force, and the turn is capped at
    :data:`MAX_SLIP_ANGLE`.  Taken literally the formula turns *all* traction sideways once the
    rover moves sideways (``beta`` -> 90 deg): then a 0.2 N pull, a tenth of the drive's
    traction, held a rover whose wheels spun forward at 5-6 rad/s still or drove it backwards,
    because no force was left along the body.  Real tyres' lateral force saturates well before
    that; with the cap the traction along the body never falls below ``cos(20 deg)`` of it, so a
    pull slows the rover as it should.  On the paper's path ``|beta|`` stays under 0.17 rad, so
    the paper's cases are untouched.  Drag is written as
    ``-1/2 rho Cd |v| (Ax u, Ay v)``, which equals eq 13's ``-1/2 rho Cd |v|^2 (Ax cos beta,
    Ay sin beta)`` in forward motion and still opposes the motion in reverse.
    """
    u = state[VELOCITY]
    v = state[VELOCITY + 1]
    w = state[VELOCITY + 2]
    speed = math.sqrt(u * u + v * v + w * w)
    if speed > SLIP_SPEED_THRESHOLD:
        sin_slip = min(max(v / speed, -MAX_SIN_SLIP), MAX_SIN_SLIP)
        cos_slip = math.sqrt(1.0 - sin_slip * sin_slip)
    else:
        sin_slip = 0.0
        cos_slip = 1.0

    total_torque = 0.0
    yaw_torque = 0.0
    for motor in range(N_MOTORS):
        torque = wheel_torque(state, motor, torque_gain, torque_offset, parameters)
        total_torque += torque
        yaw_torque += MOTOR_SIDE[motor] * torque

    weight = parameters[MASS] * parameters[GRAVITY]
    wheel_radius = parameters[WHEEL_RADIUS]
    moment_arm = parameters[WHEEL_MOMENT_ARM]
    drag = 0.5 * parameters[AIR_DENSITY] * parameters[DRAG_COEFFICIENT] * speed
    propulsion = total_torque / wheel_radius
    angular_friction = weight * moment_arm

    force_x = (
        propulsion * cos_slip
        - drag * parameters[AREA_X] * u
        - weight * parameters[FRICTION_SURGE] * u
        + disturbance[0]
    )
    force_y = (
        propulsion * sin_slip
        - drag * parameters[AREA_Y] * v
        - weight * parameters[FRICTION_SWAY] * v
        + disturbance[1]
    )
    force_z = -weight * parameters[FRICTION_HEAVE] * w + disturbance[2]
    moment_x = -angular_friction * parameters[FRICTION_ROLL] * state[RATE] + disturbance[3]
    moment_y = -angular_friction * parameters[FRICTION_PITCH] * state[RATE + 1] + disturbance[4]
    moment_z = (
        moment_arm * yaw_torque / wheel_radius
        - angular_friction * parameters[FRICTION_YAW] * state[RATE + 2]
        + disturbance[5]
    )
    return force_x, force_y, force_z, moment_x, moment_y, moment_z


@inline_kernel
def motor_derivative_row(state, side_voltage, parameters, derivative_out) -> None:
    """Current and speed rates of the four DC motors (eqs 16-17); linear, unloaded by the body.

    ``side_voltage`` is (left, right) [V]: motors 1 and 2 take the left, 3 and 4 the right.
    """
    resistance = parameters[RESISTANCE]
    inductance = parameters[INDUCTANCE]
    back_emf = parameters[BACK_EMF_CONSTANT]
    torque_constant = parameters[TORQUE_CONSTANT]
    damping = parameters[VISCOUS_FRICTION] + parameters[BASE_FRICTION]
    inertia = parameters[MOTOR_INERTIA]
    for motor in range(N_MOTORS):
        current = state[CURRENT + motor]
        speed = state[SPEED + motor]
        derivative_out[CURRENT + motor] = (
            side_voltage[motor // 2] - resistance * current - back_emf * speed
        ) / inductance
        derivative_out[SPEED + motor] = (torque_constant * current - damping * speed) / inertia


@inline_kernel
def rigid_body_derivative_row(state, forces, parameters, derivative_out) -> None:
    """The first 12 state rates (eqs 9-12) under the body force and moment ``forces``
    (:func:`body_force_moment`): :func:`pose_rate_row` and :func:`body_acceleration_row`."""
    pose_rate_row(state, derivative_out)
    body_acceleration_row(state, forces, parameters, derivative_out)


@inline_kernel
def pose_rate_row(state, derivative_out) -> None:
    """The pose's rates, the first 6 state rates (eqs 9-11): kinematics alone.  No other rate
    depends on the position or the heading, so a caller that needs only the body's and the
    motors' rates skips these (and the heading's cosine and sine)."""
    roll, pitch, yaw = state[ATTITUDE], state[ATTITUDE + 1], state[ATTITUDE + 2]
    u, v, w = state[VELOCITY], state[VELOCITY + 1], state[VELOCITY + 2]
    p, q, r = state[RATE], state[RATE + 1], state[RATE + 2]
    cr, sr = _cos_sin(roll)
    cp, sp = _cos_sin(pitch)
    cy, sy = _cos_sin(yaw)

    # Translational kinematics, r' = R_WB v (eqs 9-10).
    derivative_out[0] = cp * cy * u + (sr * sp * cy - cr * sy) * v + (cr * sp * cy + sr * sy) * w
    derivative_out[1] = cp * sy * u + (sr * sp * sy + cr * cy) * v + (cr * sp * sy - sr * cy) * w
    derivative_out[2] = -sp * u + sr * cp * v + cr * cp * w
    # Rotational kinematics, eta' = R_eta omega (eq 11).
    derivative_out[3] = p + (sr * q + cr * r) * sp / cp
    derivative_out[4] = cr * q - sr * r
    derivative_out[5] = (sr * q + cr * r) / cp


@inline_kernel
def body_acceleration_row(state, forces, parameters, derivative_out) -> None:
    """State rates 6-11, the body's linear and angular accelerations (eq 12), under the body
    force and moment ``forces``."""
    force_x, force_y, force_z, moment_x, moment_y, moment_z = forces
    u, v, w = state[VELOCITY], state[VELOCITY + 1], state[VELOCITY + 2]
    p, q, r = state[RATE], state[RATE + 1], state[RATE + 2]
    # Newton-Euler (eq 12): v' = F/m - omega x v, omega' = I^-1 (M - omega x I omega).
    mass = parameters[MASS]
    ixx, iyy, izz = parameters[INERTIA_XX], parameters[INERTIA_YY], parameters[INERTIA_ZZ]
    derivative_out[6] = force_x / mass - (q * w - r * v)
    derivative_out[7] = force_y / mass - (r * u - p * w)
    derivative_out[8] = force_z / mass - (p * v - q * u)
    derivative_out[9] = (moment_x - (izz - iyy) * q * r) / ixx
    derivative_out[10] = (moment_y - (ixx - izz) * r * p) / iyy
    derivative_out[11] = (moment_z - (iyy - ixx) * p * q) / izz
    # Ground contact: its reaction holds the body on the plane (no heave, roll or pitch motion).
    derivative_out[8] = 0.0
    derivative_out[9] = 0.0
    derivative_out[10] = 0.0


@inline_kernel
def outputs_from_force_row(state, forces, parameters, output_out) -> None:
    """The 16 sensor readings (eqs 19-22) under the body force ``forces``.

    The accelerometer gives specific force ``F/m - g R_BW z_W`` (not dv/dt); at rest on the plane
    it reads (0, 0, -g) with z down.  Gyros give body rates, encoders the motor speeds.
    """
    force_x, force_y, force_z = forces[0], forces[1], forces[2]
    roll, pitch = state[ATTITUDE], state[ATTITUDE + 1]
    gravity = parameters[GRAVITY]
    mass = parameters[MASS]
    for axis in range(6):
        output_out[axis] = state[POSITION + axis]
    cos_roll, sin_roll = _cos_sin(roll)
    cos_pitch, sin_pitch = _cos_sin(pitch)
    output_out[ACCEL] = force_x / mass + gravity * sin_pitch
    output_out[ACCEL + 1] = force_y / mass - gravity * sin_roll * cos_pitch
    output_out[ACCEL + 2] = force_z / mass - gravity * cos_roll * cos_pitch
    for axis in range(3):
        output_out[GYRO + axis] = state[RATE + axis]
    for motor in range(N_MOTORS):
        output_out[ENCODER + motor] = state[SPEED + motor]


@inline_kernel
def state_derivative_row(
    state, side_voltage, torque_gain, torque_offset, disturbance, parameters, derivative_out
) -> None:
    """d(state)/dt of one rover (eqs 9-18) for the (left, right) voltages [V]."""
    forces = body_force_moment(state, torque_gain, torque_offset, disturbance, parameters)
    rigid_body_derivative_row(state, forces, parameters, derivative_out)
    motor_derivative_row(state, side_voltage, parameters, derivative_out)


@inline_kernel
def sensor_outputs_row(state, torque_gain, torque_offset, disturbance, parameters, output_out):
    """The 16 fault-free, noise-free sensor readings of one rover (eqs 19-22)."""
    forces = body_force_moment(state, torque_gain, torque_offset, disturbance, parameters)
    outputs_from_force_row(state, forces, parameters, output_out)


@inline_kernel
def derivative_and_outputs_row(
    state,
    side_voltage,
    torque_gain,
    torque_offset,
    disturbance,
    parameters,
    derivative_out,
    output_out,
) -> None:
    """:func:`state_derivative_row` and :func:`sensor_outputs_row` of one state, sharing the
    body force (the costliest part of each)."""
    forces = body_force_moment(state, torque_gain, torque_offset, disturbance, parameters)
    rigid_body_derivative_row(state, forces, parameters, derivative_out)
    motor_derivative_row(state, side_voltage, parameters, derivative_out)
    outputs_from_force_row(state, forces, parameters, output_out)


def batch_rows(values, n: int, width: int) -> np.ndarray:
    """``values`` broadcast to ``(n, width)`` as a fresh, writable C-contiguous float64 array.

    Kernels then see one array type whatever the caller passed (a read-only broadcast view
    would make numba compile another specialisation).
    """
    return np.array(np.broadcast_to(values, (n, width)), dtype=np.float64, order="C")


def batch_inputs(states, side_voltages, parameters, torque_gain, torque_offset, disturbance):
    """The batched functions' arguments as C-contiguous float64 rows, faults and loads zero
    where not given (:func:`batch_rows` for each)."""
    states = np.array(np.atleast_2d(states), dtype=np.float64, order="C")
    n = states.shape[0]
    return (
        states,
        batch_rows(side_voltages, n, 2),
        batch_rows(parameters, n, parameters.shape[-1]),
        batch_rows(0.0 if torque_gain is None else torque_gain, n, N_MOTORS),
        batch_rows(0.0 if torque_offset is None else torque_offset, n, N_MOTORS),
        batch_rows(0.0 if disturbance is None else disturbance, n, 6),
    )


@allocating_kernel
def _state_derivative_batch(states, side_voltages, torque_gain, torque_offset, disturbance, params):
    derivatives = np.empty_like(states)
    for env in range(states.shape[0]):
        state_derivative_row(
            states[env],
            side_voltages[env],
            torque_gain[env],
            torque_offset[env],
            disturbance[env],
            params[env],
            derivatives[env],
        )
    return derivatives


@allocating_kernel
def _sensor_outputs_batch(states, torque_gain, torque_offset, disturbance, params):
    outputs = np.empty((states.shape[0], N_OUTPUTS))
    for env in range(states.shape[0]):
        sensor_outputs_row(
            states[env],
            torque_gain[env],
            torque_offset[env],
            disturbance[env],
            params[env],
            outputs[env],
        )
    return outputs


def state_derivative(
    states: np.ndarray,
    side_voltages: np.ndarray,
    parameters: np.ndarray,
    torque_gain: np.ndarray | None = None,
    torque_offset: np.ndarray | None = None,
    disturbance: np.ndarray | None = None,
) -> np.ndarray:
    """d(state)/dt for a batch: states ``(N, 20)``, side voltages ``(N, 2)`` [V] -> ``(N, 20)``.

    ``parameters`` is ``RoverParameters.to_vector()`` or one such row per rover.  Process faults
    (``torque_gain``, ``torque_offset``, ``(N, 4)``) and a body-frame ``disturbance`` ``(N, 6)``
    default to none.
    """
    args = batch_inputs(states, side_voltages, parameters, torque_gain, torque_offset, disturbance)
    states, side_voltages, parameters, torque_gain, torque_offset, disturbance = args
    return _state_derivative_batch(
        states, side_voltages, torque_gain, torque_offset, disturbance, parameters
    )


def sensor_outputs(
    states: np.ndarray,
    parameters: np.ndarray,
    torque_gain: np.ndarray | None = None,
    torque_offset: np.ndarray | None = None,
    disturbance: np.ndarray | None = None,
) -> np.ndarray:
    """Noise-free, fault-free sensor readings ``(N, 16)`` of a batch of states ``(N, 20)``."""
    args = batch_inputs(states, np.zeros(2), parameters, torque_gain, torque_offset, disturbance)
    states, _, parameters, torque_gain, torque_offset, disturbance = args
    return _sensor_outputs_batch(states, torque_gain, torque_offset, disturbance, parameters)
