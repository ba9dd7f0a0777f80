"""Each sensor's own noise level, watched: a frozen sensor loses its noise.

Why.  A ``stuck`` sensor holds the value it read at onset.  On a channel that hovers near a
constant (the body accelerations on a straight, the yaw rate between turns) that value is within
the noise of the truth, so every residual that compares *values* sees nothing: under the
benchmark's training conditions 4 of 11 stuck ``accel_x`` faults and 3 of 8 stuck ``accel_y``
faults were buried (``../shared/tools/buried_faults.py``, 1,024 faults).  What a frozen reading
does lose at once is its noise.  A live MEMS accelerometer or a motion-capture marker is never
exactly still from one sample to the next.

What.  For each channel of :data:`NOISE_CHANNELS`, the third difference of the measurement
``d_k = y_k - 3 y_{k-1} + 3 y_{k-2} - y_{k-3}`` removes a smooth signal (a rover's jerk over three
10 ms steps is micrometres and millimetres per second squared, far below the noise) and keeps
white noise ``sigma`` at variance ``20 sigma^2``.  So ``d_k^2 / 20`` estimates the noise variance
at every sample.  Two averages of it are kept:

* the *running* level, an exponential mean with time constant :data:`NOISE_TIME_CONSTANT` (an
  expanding mean over its first samples, so it starts unbiased);
* the *early* level, the plain mean over the first :data:`REFERENCE_TIME` of the episode (the
  readings up to and including the one at ``REFERENCE_TIME``, as the motor identification's),
  then frozen: the stretch every sampled episode keeps fault-free
  (``scenarios.MIN_FAULT_FREE_START``).

The residual ``noise.<channel>:measured-early`` is the ratio of the two levels' square roots,
minus 1: about 0 on a healthy sensor, ``-1`` on a frozen one (within a time constant), ``+g`` on a
gain change ``g`` (the noise is scaled too), and a short positive spike at a jump.  Relative, so
it reads the same whatever the sensor's noise: a sensor twice as noisy as the training's (the
benchmark's ``double_noise``) does not look faulty to an isolator that never saw it.  It uses no
model parameter, so mismatch and loads do not move it either.

Part of the suite for noisy runs since 0.2.0 (``SuiteConfig.noise_levels``; off gives the
suite of 0.1.0).  Measured on the default benchmark run, false alarms per hour on
``double_noise`` (without the levels: analytic 2.2, ``features`` 4.4, the DQN policy 4.0):
levels in the channel's unit gave 1.8, 0.9 and 155 (the DQN has no noise adaptation, and such a
level doubles with the noise); relative ones gave 24.8, 23.0 and 1.8.  The analytic and
``features`` alarms came from the isolators' noise ratio, which counted the levels although they
do not grow with the noise; they take no part in it
(:func:`~rover_fdir_env.noise_adaptation.measures_noise_ratio`).  With the levels the training
conditions' buried share falls from 0.073 to 0.069 (2,048 faults) and no stuck fault is buried.
Over three training seeds of the quick benchmark (2026-12-25) they raised the analytic scheme's
isolation accuracy by 0.004-0.010 and left the learned methods within their seed noise; on the
default run (3,964 test episodes) analytic 0.812 -> 0.823, the ensemble 0.914 either way, 253
buried faults of 2,800 instead of 267, and on ``double_noise`` false alarms an hour of 1.8
(analytic), 1.3 (``features``) and 0 (DQN) (README, "How well it isolates").

Channels.  Those the sampler freezes (``scenarios.VALUE_FAULT_EXCLUSIONS`` lists the others) and
whose realistic noise is continuous.  The encoders are left out: their only noise is the 0.052
rad/s quantum, so at a steady speed a healthy encoder can read the same count for many samples
and look frozen; their twin makes a stuck encoder plain anyway (``redundancy``).

Until the first difference (three steps), and wherever the early level is 0 (an exact sensor),
the ratio reads 1, so the residual reads 0, not NaN.
A non-finite sample is skipped, and so are the three differences after it, which would span
the gap (each new difference needs four finite samples in a row).  The yaw is read as the model
gives it, unwrapped; a sensor that wraps it to +-pi would need its 2 pi jumps taken out first.
"""

from __future__ import annotations

import math

import numpy as np

from .jit import kernel
from .model import OUTPUT_NAMES

NOISE_CHANNELS = ("position_x", "position_y", "yaw", "accel_x", "accel_y", "gyro_z")
"""Outputs whose noise level the suite watches (``noise.<channel>:measured-early``)."""
NOISE_OUTPUTS = tuple(OUTPUT_NAMES.index(c) for c in NOISE_CHANNELS)
NOISE_TIME_CONSTANT = 0.5  # s, the running level's memory
REFERENCE_TIME = 1.0  # s, the early level's stretch (scenarios.MIN_FAULT_FREE_START)
WHITE_NOISE_GAIN = 20.0  # variance of a third difference of unit white noise: 1 + 9 + 9 + 1

# Columns of a channel's row of the per-env state array ``(len(NOISE_CHANNELS), N_FIELDS)``:
# the last three samples, how many of them are finite samples in a row (at most 3), the running
# level and the differences it has taken in, the early level's sum and count.
LAST, BEFORE_LAST, THIRD_LAST, IN_A_ROW, RUNNING, TAKEN, EARLY_SUM, EARLY_COUNT = range(8)
N_FIELDS = 8


@kernel
def noise_levels_row(states, measured, steps, decay, reference_steps, running, early) -> None:
    """Advance one rover's noise levels by the sample ``measured`` (its ``steps``-th, from 0).

    ``decay`` is ``dt / NOISE_TIME_CONSTANT`` and ``reference_steps`` the number of steps in
    ``REFERENCE_TIME``.  ``running`` gets each channel's running level relative to its early
    one (1 until there is an early level), ``early`` 1, both at the channel's output index.  The
    reset put the reading at rest in the history, so the first third difference is sample 2's.
    """
    for row in range(states.shape[0]):
        output = NOISE_OUTPUTS[row]
        state = states[row]
        sample = measured[output]
        if not math.isfinite(sample):
            state[IN_A_ROW] = 0.0  # the next three differences would span the gap
        else:
            if state[IN_A_ROW] >= 3.0:
                difference = (
                    sample - 3.0 * state[LAST] + 3.0 * state[BEFORE_LAST] - state[THIRD_LAST]
                )
                variance = difference * difference / WHITE_NOISE_GAIN
                state[TAKEN] += 1.0
                weight = max(decay, 1.0 / state[TAKEN])
                state[RUNNING] += weight * (variance - state[RUNNING])
                if steps < reference_steps:
                    state[EARLY_SUM] += variance
                    state[EARLY_COUNT] += 1.0
            state[THIRD_LAST] = state[BEFORE_LAST]
            state[BEFORE_LAST] = state[LAST]
            state[LAST] = sample
            state[IN_A_ROW] = min(state[IN_A_ROW] + 1.0, 3.0)
        counted = state[EARLY_COUNT]
        early_variance = state[EARLY_SUM] / counted if counted > 0.0 else 0.0
        ratio = state[RUNNING] / early_variance if early_variance > 0.0 else 1.0
        running[output] = math.sqrt(ratio)
        early[output] = 1.0


def reset_noise_levels(states: np.ndarray, initial_outputs: np.ndarray) -> None:
    """Start ``(N, len(NOISE_CHANNELS), N_FIELDS)`` states for rovers at rest reading
    ``(N, 16)``: that reading is the first sample of each history."""
    states[:] = 0.0
    for row in range(states.shape[1]):  # none when the suite watches no noise
        output = NOISE_OUTPUTS[row]
        states[:, row, LAST] = initial_outputs[:, output]
        states[:, row, IN_A_ROW] = np.where(np.isfinite(initial_outputs[:, output]), 1.0, 0.0)
