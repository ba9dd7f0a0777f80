"""The ``redundant`` estimator: each sensor estimated from other sensors, with no dynamic model.

No parameter of the rover enters it, so neither parameter mismatch nor an external load moves
its residuals; only the sensors' own noise does.  What it estimates, and from what:

* ``accel_x``, ``accel_y``: the motion-capture position's second derivative, rotated into the
  body frame by the heading.  For planar motion the specific force the accelerometer reads is
  exactly the body-frame acceleration, whatever forces caused it.  The accelerometer is rotated
  into the world frame by the measured yaw, both sides go through one order-3 state-variable
  filter (:mod:`~rover_fdir_env.filters`) and the difference is rotated back: like with like.
* ``gyro_z``: the rate of the measured yaw, through the same filter as the gyro it is compared
  with.
* ``yaw``: the gyro integrated by a slow complementary observer (yaw and gyro bias, a double pole
  at ``YAW_OBSERVER_BANDWIDTH``): a yaw fault shows at full size and fades over a few seconds as
  the observer follows it; a constant gyro bias is learnt and leaves no offset.  The pole starts
  ``1 + YAW_OBSERVER_BOOST`` times faster and settles with ``YAW_OBSERVER_SETTLING``, so the bias
  is learnt in the first second instead of leaving a slow transient (a Kalman filter's gain
  falls from a wide initial covariance the same way).
* ``position_x``, ``position_y``: a jump-free track of the motion-capture position.  No other
  sensor knows the position to the millimetre over seconds (integrating the accelerometer's
  0.028 m/s^2 noise gives centimetres), so the track is the position's own smooth continuation:
  a constant-acceleration tracker (triple pole at ``TRACKER_BANDWIDTH``) whose innovation, once
  beyond ``JUMP_GATE`` times its running standard deviation, is taken as a jump of the sensor
  and added to the track's offset instead of moving the track.  A step, a gain change or a
  frozen reading thus stays in the residual at full size for the rest of the episode; a slow
  ramp does not jump and is followed (it shows only in the other residuals).

  Tried for the ramps and not kept (2026-12-25, numpy on the training conditions: 128 fault-free
  runs, the 98 position faults of 1,024).  A ramp of 2-15 mm over 2-10 s is a velocity of
  0.2-7.5 mm/s, which the motion capture's velocity (this filter's rate) resolves: against the
  true body velocity its 2-s window spread is 0.05-0.08 mm/s.  But no other source of velocity
  is that good.  Each estimator's body velocity (forward model, encoder or IMU InvSim), rotated
  by the measured yaw and regressed per run on speed and heading from data 2.5 s old, spreads
  1.3-4.5 mm/s (0.3 with exact parameters and no loads); the equation error of the body's surge
  and sway equations (motion-capture acceleration against the encoders' torques, drag,
  friction and a load's heading terms), exact in structure (0.05 mm/s^2 in sway with exact
  parameters and sensors), spreads 5-12 mm/s^2 with a causal per-run fit, where a ramp moves it
  by 2-70: its coefficients are +-5 % off per rover, which seconds of data do not pin down to
  the 0.2 % a ramp needs; the accelerometer integrated walks about 4 mm/s in 2 s.  Each left
  the buried position ramps as they were (position_x 0.31, position_y 0.35 of these faults).
* ``encoder_1`` .. ``encoder_4``: the twin encoder of the same side (1 with 2, 3 with 4): both
  motors of a side take one voltage and are built alike, so their speeds agree.  The simulated
  rover's motors are identical (mismatch is drawn per rover, not per motor), so in simulation the
  twins agree to the encoder quantum; a real rover's twins differ by their manufacturing spread.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .filters import state_variable_filter, third_order_step_row
from .jit import inline_kernel, kernel
from .model import ACCEL_X, ENCODER, GYRO_Z, N_MOTORS, YAW

REDUNDANT_CHANNELS = (
    "position_x",
    "position_y",
    "yaw",
    "accel_x",
    "accel_y",
    "gyro_z",
    "encoder_1",
    "encoder_2",
    "encoder_3",
    "encoder_4",
)
"""Outputs the ``redundant`` estimator estimates."""
SENSORS_READ: dict[str, tuple[str, ...]] = {
    "position_x": ("position_x",),
    "position_y": ("position_y",),
    "yaw": ("yaw", "gyro_z"),
    "accel_x": ("accel_x", "accel_y", "position_x", "position_y", "yaw"),
    "accel_y": ("accel_x", "accel_y", "position_x", "position_y", "yaw"),
    "gyro_z": ("gyro_z", "yaw"),
    "encoder_1": ("encoder_1", "encoder_2"),
    "encoder_2": ("encoder_1", "encoder_2"),
    "encoder_3": ("encoder_3", "encoder_4"),
    "encoder_4": ("encoder_3", "encoder_4"),
}
"""The sensors each ``output.<channel>:measured-redundant`` residual reads: its structure, known by
construction (the relations are kinematic or hardware identities, not equations of the model).
The position residuals read their own sensor alone: their redundancy is the track's smoothness in
time, which a structural analysis cannot see."""
FILTERED_CHANNELS = ("accel_x", "accel_y", "gyro_z")
"""Its estimates that are compared with the measurement through the redundancy filter; the others
are compared with the raw measurement."""

YAW_OBSERVER_BANDWIDTH = 0.3  # rad/s
YAW_OBSERVER_BOOST = 9.0
YAW_OBSERVER_SETTLING = 1.0  # s
TRACKER_BANDWIDTH = 20.0  # rad/s
JUMP_GATE = 6.0  # innovation standard deviations
INNOVATION_TIME_CONSTANT = 2.0  # s, running innovation variance
INITIAL_INNOVATION_STD = 3e-4  # m, motion capture's realistic noise and a margin
SMALLEST_GATE = 5e-4  # m, so maneuvers alone never count as jumps with exact sensors

# Rows of the per-env state array: the order-3 filter bank, then the observers (3 slots a row).
(
    POSITION_X,
    POSITION_Y,
    YAW_ANGLE,
    YAW_RATE,
    WORLD_ACCEL_X,
    WORLD_ACCEL_Y,
) = range(6)
ENCODERS = 6  # four rows (also the motor identification's speeds)
YAW_OBSERVER = (
    ENCODERS + N_MOTORS
)  # yaw estimate [rad], gyro bias [rad/s], last gyro reading [rad/s]
TRACK_X = YAW_OBSERVER + 1  # position [m], velocity [m/s], acceleration [m/s^2]
TRACK_Y = TRACK_X + 1
JUMPS = TRACK_Y + 1  # accumulated jumps x, y [m], running innovation variance [m^2]
N_ROWS = JUMPS + 1
N_FILTER_ROWS = YAW_OBSERVER  # the rows before the observers are the filter bank
# Layout of the observer gains vector.
YAW_BANDWIDTH, TRACKER_GAINS, FORGETTING = 0, 1, 4


def tracker_gains(bandwidth: float, dt: float) -> np.ndarray:
    """Gains of the constant-acceleration tracker placing a triple pole at ``exp(-bandwidth dt)``.

    The tracker predicts ``x <- F x`` and corrects ``x <- x + K e`` with ``e`` the innovation of the
    position; the error then evolves as ``(I - K H) F``, an observer of ``(F, H F)`` whose gain
    Ackermann's formula gives.
    """
    transition = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    read = np.array([[1.0, 0.0, 0.0]]) @ transition
    observability = np.vstack([read, read @ transition, read @ transition @ transition])
    pole = math.exp(-bandwidth * dt)
    polynomial = np.poly([pole, pole, pole])
    phi = sum(c * np.linalg.matrix_power(transition, 3 - k) for k, c in enumerate(polynomial))
    return phi @ np.linalg.solve(observability, np.array([0.0, 0.0, 1.0]))


def redundancy_constants(bandwidth: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(filter transition, filter input gain, observer gains)`` the kernel reads.

    Observer gains: the yaw observer's settled bandwidth, the tracker's three gains and the
    innovation variance's forgetting factor (indices ``YAW_BANDWIDTH``, ``TRACKER_GAINS``,
    ``FORGETTING``).  Fresh arrays each call, computed once per setting (the tracker's gains
    took 0.1 ms of every suite built, a simulate() builds one).
    """
    return tuple(a.copy() for a in _redundancy_constants(float(bandwidth), float(dt)))


@functools.lru_cache(maxsize=16)
def _redundancy_constants(bandwidth: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    transition, input_gain = state_variable_filter(3, bandwidth, dt)
    gains = np.concatenate(
        [
            [YAW_OBSERVER_BANDWIDTH],
            tracker_gains(TRACKER_BANDWIDTH, dt),
            [dt / INNOVATION_TIME_CONSTANT],
        ]
    )
    return transition, input_gain, gains


def reset_redundancy(states: np.ndarray, initial_outputs: np.ndarray) -> None:
    """Start ``(N, N_ROWS, 3)`` redundancy states for rovers at rest reading ``(N, 16)``."""
    states[:] = 0.0
    for row, output in ((POSITION_X, 0), (POSITION_Y, 1), (YAW_ANGLE, YAW), (YAW_RATE, GYRO_Z)):
        states[:, row, 0] = initial_outputs[:, output]
    yaw = initial_outputs[:, YAW]
    accel_x, accel_y = initial_outputs[:, ACCEL_X], initial_outputs[:, ACCEL_X + 1]
    states[:, WORLD_ACCEL_X, 0] = np.cos(yaw) * accel_x - np.sin(yaw) * accel_y
    states[:, WORLD_ACCEL_Y, 0] = np.sin(yaw) * accel_x + np.cos(yaw) * accel_y
    states[:, ENCODERS : ENCODERS + N_MOTORS, 0] = initial_outputs[:, ENCODER : ENCODER + N_MOTORS]
    states[:, YAW_OBSERVER, 0] = yaw
    states[:, YAW_OBSERVER, 2] = initial_outputs[:, GYRO_Z]
    states[:, TRACK_X, 0] = initial_outputs[:, 0]
    states[:, TRACK_Y, 0] = initial_outputs[:, 1]
    states[:, JUMPS, 2] = INITIAL_INNOVATION_STD**2


@inline_kernel
def _track_row(track, jumps, axis, variance, position, gains, dt) -> float:
    """One step of the jump-free position tracker; returns the innovation variance it kept."""
    predicted_position = track[0] + dt * track[1] + 0.5 * dt * dt * track[2]
    predicted_velocity = track[1] + dt * track[2]
    innovation = position - jumps[axis] - predicted_position
    gate = max(JUMP_GATE * math.sqrt(variance), SMALLEST_GATE)
    track[0] = predicted_position
    track[1] = predicted_velocity
    if abs(innovation) > gate or not math.isfinite(innovation):
        if math.isfinite(innovation):
            jumps[axis] += innovation  # a jump of the sensor, not a move of the rover
        return variance
    track[0] += gains[TRACKER_GAINS] * innovation
    track[1] += gains[TRACKER_GAINS + 1] * innovation
    track[2] += gains[TRACKER_GAINS + 2] * innovation
    return variance + gains[FORGETTING] * (innovation * innovation - variance)


@inline_kernel
def _filter_sample(row, measured, world_accel_x, world_accel_y) -> float:
    """What row ``row`` of the filter bank filters."""
    if row == POSITION_X:
        return measured[0]
    if row == POSITION_Y:
        return measured[1]
    if row == YAW_ANGLE:
        return measured[YAW]
    if row == YAW_RATE:
        return measured[GYRO_Z]
    if row == WORLD_ACCEL_X:
        return world_accel_x
    if row == WORLD_ACCEL_Y:
        return world_accel_y
    return measured[ENCODER + row - ENCODERS]


@kernel
def redundant_estimates_row(
    states, transition, input_gain, gains, measured, time, dt, estimate, filtered
) -> None:
    """Advance one rover's redundancy filters and observers by a sample; fill its estimates.

    ``time`` [s] is the time since the episode started (the yaw observer's gain schedule).

    ``estimate`` gets the redundant estimator's outputs, ``filtered`` the measurement through the
    redundancy filter (the reference of :data:`FILTERED_CHANNELS`).
    """
    cos_yaw = math.cos(measured[YAW])
    sin_yaw = math.sin(measured[YAW])
    accel_x = measured[ACCEL_X]
    accel_y = measured[ACCEL_X + 1]
    world_accel_x = cos_yaw * accel_x - sin_yaw * accel_y
    world_accel_y = sin_yaw * accel_x + cos_yaw * accel_y
    for row in range(N_FILTER_ROWS):  # one loop: the filter is inlined once, not ten times
        sample = _filter_sample(row, measured, world_accel_x, world_accel_y)
        third_order_step_row(states[row], transition, input_gain, sample)
    # Accelerations: world frame (filtered) back into the body frame at the filtered heading.
    cos_yaw = math.cos(states[YAW_ANGLE, 0])
    sin_yaw = math.sin(states[YAW_ANGLE, 0])
    world_x = states[POSITION_X, 2]
    world_y = states[POSITION_Y, 2]
    estimate[ACCEL_X] = cos_yaw * world_x + sin_yaw * world_y
    estimate[ACCEL_X + 1] = -sin_yaw * world_x + cos_yaw * world_y
    world_x = states[WORLD_ACCEL_X, 0]
    world_y = states[WORLD_ACCEL_Y, 0]
    filtered[ACCEL_X] = cos_yaw * world_x + sin_yaw * world_y
    filtered[ACCEL_X + 1] = -sin_yaw * world_x + cos_yaw * world_y
    estimate[GYRO_Z] = states[YAW_ANGLE, 1]
    filtered[GYRO_Z] = states[YAW_RATE, 0]
    # Yaw: the gyro integrated (trapezoidal: the end-of-step rate alone would lag by half a step,
    # 5 mrad over a 1 rad/s turn), pulled slowly toward the measured yaw (bias learnt).
    observer = states[YAW_OBSERVER]
    mean_rate = 0.5 * (measured[GYRO_Z] + observer[2])
    predicted = observer[0] + dt * (mean_rate - observer[1])
    yaw_error = measured[YAW] - predicted
    if math.isfinite(yaw_error):
        boost = 1.0 + YAW_OBSERVER_BOOST * math.exp(-time / YAW_OBSERVER_SETTLING)
        bandwidth = gains[YAW_BANDWIDTH] * boost
        observer[0] = predicted + dt * 2.0 * bandwidth * yaw_error
        observer[1] -= dt * bandwidth * bandwidth * yaw_error
        observer[2] = measured[GYRO_Z]
    estimate[YAW] = observer[0]
    # Position: the jump-free track.
    jumps = states[JUMPS]
    variance = _track_row(states[TRACK_X], jumps, 0, jumps[2], measured[0], gains, dt)
    variance = _track_row(states[TRACK_Y], jumps, 1, variance, measured[1], gains, dt)
    jumps[2] = variance
    estimate[0] = states[TRACK_X, 0]
    estimate[1] = states[TRACK_Y, 0]
    for motor in range(N_MOTORS):  # twins: 1 <-> 2 (left), 3 <-> 4 (right)
        estimate[ENCODER + motor] = measured[ENCODER + (motor ^ 1)]
