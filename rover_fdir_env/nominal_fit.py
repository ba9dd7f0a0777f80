"""Each residual's nominal behaviour, fitted per run on the operating point, and taken out.

Why.  A true rover a few per cent off its datasheet (mass, friction, yaw inertia, the torque a
current makes) or pulled by a steady load moves every model-based residual by an amount that
follows what the rover is doing: to first order in the parameter errors, a linear function of
its speed, its turn and their rates.  Under the benchmark's training conditions that made the
InvSim family (voltages, torques, motor currents, encoder estimates) 5-10 times wider than with
exact parameters, and it hid torque faults.  Identifying the body parameters from the first
second failed (``identification.py`` says why: the start barely excites yaw), but each run has
plenty of excitation *later*.

What.  Every model-based residual ``r`` (all but the ``redundant`` estimator's and the sensor
noise levels, which use no parameter) is regressed, per run, on the operating point ``phi``::

    phi = (1, wheel speed, left - right wheel speed, wheel acceleration,
           yaw rate, yaw acceleration, cos yaw, sin yaw)

from the derivative filter's value and rate of the encoders, the gyro and the yaw (the signals
InvSim is driven by), each divided by its typical size so one ridge weight suits all.  The
heading terms take a steady pull fixed in the world (a slope) as the body sees it while turning;
a steady drag or yaw moment fixed to the body goes into the constant.  The fit is least
squares over 0.5 s block means of ``(phi, r)`` from ``fit_start`` on, using only blocks older
than ``delay``; the suite reports ``r - phi . theta``.  Blocks wait their turn in a ring of
``ceil(delay / block)`` block means; ridge regularisation on every coefficient but the constant
(``PRIOR_RIDGE`` plus ``RIDGE`` times the number of blocks) keeps a short or poorly excited fit
near a constant.

The delay is what keeps faults visible: a fault enters the fit only ``delay`` seconds after its
onset (2.5 s, the window in which the robust-residuals measurement looks for a fault's response),
so until then it shows at its full size.  Learnt, a fault would vanish fast: the operating point
moves with it (the controller answers a voltage fault with a turn), so a fit that went on
learning explained 85 % of a 1 V input fault within 5 s.  So each block, before it is learnt, is
scored against the fit so far: a residual off by more than ``FREEZE_SIGMAS`` of its RMS
deviation over the blocks scored before (after ``MIN_SCORED_BLOCKS`` of them) is a change, and
the fit holds what it has for the rest of the run.  A fault then stays at its size; so does a
new load.  Fault-free runs also stop at some sharp manoeuvre (74 % of the training sampler's
runs, after a median 8 s of scored blocks), which only means their fit learns no more.  A fault
that creeps in below the change test, or starts before the fit is ready, is partly learnt as
normal behaviour.  Until the fit holds ``MIN_FIT_BLOCKS`` blocks (``fit_start + delay + 1 s``,
4.5 s by default) the regressed residuals read 0: there is no nominal behaviour to compare with
yet.

Storage.  Per env the fit keeps the ring, the cross products ``Phi^T R`` (one column per
residual the models do not make equal to another, ``residuals.fit_columns``), the per-residual
deviation record, and the normal equations in one ``(p, p + 1)`` array ``normal``: the
regularised Cholesky factor in its lower triangle (``L[i, j] = normal[i, j]``, ``j <= i``) and
the symmetric Gram matrix ``Phi^T Phi`` in the part above it (``G[i, j] = G[j, i] = normal[j, i +
1]``, ``j <= i``), 0.45 kB per env less than two square matrices (a 100,000-env batch must fit
in 2 GB).

A block holding a non-finite value is not learnt (an InvSim blow-up must not poison the rest of
the run); the residual of that step is non-finite as before.

Measured (``benchmarks/residual_robustness.py``, training conditions): see the README's robust
residuals table.

Tried and not kept (quick benchmark figures against the fit as it was on the day: on 2026-12-23
analytic 0.820, features 0.869, GRU 0.815, ensemble 0.887; from 2026-12-24 on, with the tree's
later changes, 0.820, 0.877, 0.815 and 0.896):

* *Yaw-moment regressors* for the yaw rate's rows only: the left-minus-right wheel acceleration
  and ``W W'`` difference, the torque error ``dJm W' + dB W`` (and the efficiency's ``W W'``
  term) that motor identification cannot see, passed to the yaw moment.  A numpy study without
  the change test took ``gyro_z:measured-forward`` from 7.7x to 2.7x its noise-only spread and
  ``gyro_z:invsim_encoder-measured`` from 3.5x to 2.95x.  In the kernel the change test leaves
  too few blocks for two more coefficients: 7.4x -> 4.5x and 4.1x -> 4.9x (the training spreads
  fell 23 % and 30 %, the noise-only one of the second more), the worst excursions doubled
  (0.13 -> 0.29 rad/s), and the quick benchmark fell (analytic 0.809, features 0.849, GRU 0.810,
  ensemble 0.874).
* *No change test* (never stop learning): with the yaw-moment regressors every residual's
  spread is within 3x (the worst excursions still beyond 10 spreads for 53 of 84), but faults
  are learnt as normal behaviour; without them, the quick benchmark gave analytic 0.775,
  features 0.861, GRU 0.787, ensemble 0.882.
* *A gentler change test*, measured by how many fault-free training-condition runs it stops
  (``FitChange``; 73 % of 512 as it is) against how many faulty runs it stops late (after onset +
  6 s) or never (19 %): two consecutive deviating blocks, 68 -> 62 % (with the yaw-moment
  regressors); two residuals beyond ``FREEZE_SIGMAS``, 65 % and 25 %; leaving the InvSim
  modules against the forward model out of the test (74 % of the fault-free stops), 56 % and
  26 %, and ``gyro_z:measured-forward`` then stops most of them.  Each lets more faults be
  learnt than it saves fault-free fits.
* *Both*: the yaw-moment regressors with the InvSim-against-forward residuals and the yaw
  rate's own left out of the change test: 51 % of fault-free runs stopped, 29 % of faulty runs
  late or never, ``gyro_z`` 3.8x and 4.3x, and the quick benchmark lower for every method
  (analytic 0.807, features 0.851, GRU 0.800, ensemble 0.869).
* *A change test weighed by leverage* (2026-12-24): each block's squared deviation divided by
  ``1 + phi^T A^-1 phi``, least squares' prediction-error variance, so a block at an operating
  point the fit has not seen is held to a looser bound and learnt.  Over the 1,000 fault-free
  training-condition runs of ``residual_robustness.py`` it stopped 611 fits instead of 718, the
  model-based spreads came out 3-10 % narrower and 0.340 of the faults were partly or wholly
  learnt (0.348); buried 0.082 either way.  But no figure the robust-residuals issue asks for
  moved (82 of 84 residuals within 3x, 31 of 84 within 10 spreads: the worst windows are the
  loaded runs', which it leaves as they were), and the quick benchmark moved within its noise
  (analytic 0.820 both, features 0.877 -> 0.890, GRU 0.815 -> 0.807, DQN 0.621 -> 0.586,
  ensemble 0.896 -> 0.899), too little to change every dataset and the default run's figures.
* *Studentised residuals* (2026-12-25): each regressed residual divided by ``sqrt(1 + h)``, or
  by ``sqrt(max(1, h))``, with ``h = phi^T A^-1 phi`` the step's leverage (``fit_weights_row``
  already solves ``A^-1 phi``), so a residual at an operating point the fit has not learnt
  (standing still at the path's end after cruising, a first sharp turn) is scaled to the
  extrapolation's uncertainty.  On 256 fault-free runs and 512 faults of
  ``residual_robustness.py`` it kept 64-65 of 84 residuals within 10 spreads over the unloaded
  runs (46 without it), 40 of 84 over all (32), buried 0.070-0.072 of the faults (0.076), 77 of
  84 within 3x (78).  But faults are operating points the fit has not learnt either: the
  controller answers a voltage or torque fault with a steady left-right asymmetry, and the
  scaling shrank them as it shrank nominal extrapolation.  On the quick benchmark the analytic
  scheme's fault sizes within 10 % fell from 0.82 to 0.09-0.14 of 22 (median relative error
  0.015 -> 0.35-0.49, the same for every method), and isolation moved within its noise
  (``max(1, h)``: analytic 0.820 -> 0.810, features 0.877 -> 0.875, GRU 0.815 -> 0.782, ensemble
  0.896 -> 0.901).
* *Residuals divided by their expected spread at the operating point* (the robust-residuals
  issue's third option), a numpy prototype: per residual a non-negative combination of (1, yaw
  rate^2, yaw acceleration^2, wheel acceleration^2, wheel speed^2, standing still) fitted to its
  squared 0.1 s block means over 512 fault-free training-condition runs.  Same 256 runs and 512
  faults: 52 of 84 within 10 spreads over the unloaded runs (46), 34 over all (32), buried
  0.074 (0.076).  Not kept: a calibration table tied to the sampler's conditions, for a small
  gain; and it leaves the loaded runs' windows, which hold the worst, as they were
  (``benchmarks/load_kinds.py``: the world-fixed force).
* *Left-minus-right differences* of the IMU module's torque, current and voltage residuals,
  meant to cancel a slope's force at the body's centre: their worst windows were 22-38 spreads
  against 49-98 for one side's, halved but not within 10 (a slope's sideways force reaches the
  yaw through the wheels' slip), and they buried no fewer faults.
* *Each run's residual divided by its own RMS* (2026-12-25, numpy on 512 fault-free runs): by
  the RMS of the run's earlier 2-s windows (causal), 0 of 84 residuals stay within 10 spreads,
  since the first windows' RMS is tiny; by the RMS over the whole run (not causal) every window
  is bounded by the square root of the run's 13 windows by construction, which says nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .jit import inline_kernel, kernel
from .model import OUTPUT_NAMES

REGRESSOR_NAMES = (
    "constant",
    "wheel_speed",
    "wheel_speed_difference",
    "wheel_acceleration",
    "yaw_rate",
    "yaw_acceleration",
    "cos_yaw",
    "sin_yaw",
)
"""The operating point's entries, in the order of :func:`operating_point_row`."""
N_REGRESSORS = len(REGRESSOR_NAMES)
# Typical sizes under the sampler's random paths (RMS over 32 nominal runs, rounded), so the
# normalised regressors are all about 1.
WHEEL_SPEED_SCALE = 5.0  # rad/s, mean of the four encoders and left minus right
WHEEL_ACCELERATION_SCALE = 1.0  # rad/s^2
YAW_RATE_SCALE = 0.3  # rad/s
YAW_ACCELERATION_SCALE = 1.0  # rad/s^2
RIDGE = 1e-2
"""Ridge weight per block on the normalised coefficients other than the constant."""
PRIOR_RIDGE = 0.5
"""Ridge weight the fit starts with, whatever its length: half a block of unit regressors.  A
weight in proportion to the blocks alone left the first few blocks' fit free to learn their
noise on 7 coefficients, and it then extrapolated that noise: pure-noise residuals (roll,
pitch, gyro x/y, accel z against the plane-locked models) had 2-s windows 8-17 spreads off in
1,000 fault-free runs where Gaussian windows reach about 4, and spreads 20-30 % wider.  With
this prior (``benchmarks/residual_robustness.py``, training conditions) their worst windows are
5-6 spreads, and 31 of 84 residuals stay within 10 spreads (12 without); 0.25 gave 28, 1.0 left
4 more residuals beyond 3x their noise-only spread."""
MIN_FIT_BLOCKS = 2
"""Blocks the fit must hold before the regressed residuals are reported (1 s of 0.5 s blocks)."""
MIN_SCORED_BLOCKS = 8
"""Blocks scored against the fit before a change can freeze it (their deviations set the scale)."""
FREEZE_SIGMAS = 10.0
"""A block that deviates from the fit by more than this many of a residual's RMS deviations is a
change (a fault, a new load): the fit stops learning for the rest of the run.  Measured on the
training sampler's fault-free runs: 6 sigmas after 4 scored blocks froze every one of them after
a median 3.5 s of scoring; 10 after 8 freezes 74 %, after a median 8 s."""

# Layout of a fit's record: whether its change test fired, the blocks scored, the block and
# column that fired it, then each column's sum of squared deviations.
FROZEN, SCORED, CHANGE_BLOCK, CHANGE_COLUMN = range(4)
N_RECORD_FIELDS = 4


@dataclass(frozen=True)
class FitChange:
    """Where a run's change test stopped its nominal fit: the 0.5 s block that deviated (its
    start, ``time`` s into the run; the fit stops learning when the block comes out of the delay,
    ``fit_delay + fit_block`` later) and the residual that deviated most in it, in units of its
    own RMS deviation (the first of the residuals that share its fit column).  A fault's first
    clear sign, and, in a fault-free run, the manoeuvre the fit could not explain."""

    time: float
    residual: str


_GYRO_Z = OUTPUT_NAMES.index("gyro_z")
_YAW = OUTPUT_NAMES.index("yaw")
_ENCODER_1 = OUTPUT_NAMES.index("encoder_1")  # motors 1, 2 left; 3, 4 right


def ring_length(delay: float, block: float) -> int:
    """Block means waiting for the delay to pass: the fit uses data at least ``delay`` s old."""
    return max(1, math.ceil(delay / block - 1e-9))


@inline_kernel
def operating_point_row(filtered_value, filtered_rate, out) -> None:
    """The normalised regressors of one step from the derivative filter's value and rate."""
    left = 0.5 * (filtered_value[_ENCODER_1] + filtered_value[_ENCODER_1 + 1])
    right = 0.5 * (filtered_value[_ENCODER_1 + 2] + filtered_value[_ENCODER_1 + 3])
    acceleration = 0.25 * (
        filtered_rate[_ENCODER_1]
        + filtered_rate[_ENCODER_1 + 1]
        + filtered_rate[_ENCODER_1 + 2]
        + filtered_rate[_ENCODER_1 + 3]
    )
    out[0] = 1.0
    out[1] = 0.5 * (left + right) / WHEEL_SPEED_SCALE
    out[2] = (left - right) / WHEEL_SPEED_SCALE
    out[3] = acceleration / WHEEL_ACCELERATION_SCALE
    out[4] = filtered_value[_GYRO_Z] / YAW_RATE_SCALE
    out[5] = filtered_rate[_GYRO_Z] / YAW_ACCELERATION_SCALE
    out[6] = math.cos(filtered_value[_YAW])
    out[7] = math.sin(filtered_value[_YAW])


def gram_matrix(normal: np.ndarray) -> np.ndarray:
    """The symmetric Gram matrix ``Phi^T Phi`` ``(p, p)`` held in ``normal`` ``(p, p + 1)``."""
    n = normal.shape[0]
    lower = np.array([[normal[j, i + 1] if j <= i else 0.0 for j in range(n)] for i in range(n)])
    return lower + np.tril(lower, -1).T


@inline_kernel
def blocks_learnt(normal) -> float:
    """Blocks the fit has learnt: the Gram matrix's first entry (the constant regressor's)."""
    return normal[0, 1]


@inline_kernel
def fit_weights_row(factor, regressor, weights) -> None:
    """``weights = A^-1 phi`` from the Cholesky factor ``L`` of the regularised normal matrix
    ``A = L L^T`` (the lower triangle of ``factor``, e.g. ``normal``): the fitted value of every
    residual is then ``weights . cross[:, row]``."""
    n = N_REGRESSORS
    for i in range(n):
        total = regressor[i]
        for j in range(i):
            total -= factor[i, j] * weights[j]
        weights[i] = total / factor[i, i]
    for i in range(n - 1, -1, -1):
        total = weights[i]
        for j in range(i + 1, n):
            total -= factor[j, i] * weights[j]
        weights[i] = total / factor[i, i]


@inline_kernel
def _learn_block_row(block, normal, cross) -> None:
    """Add one block mean ``(phi, r)`` to the normal equations and refactor them."""
    n = N_REGRESSORS
    for i in range(n):
        for j in range(i + 1):
            normal[j, i + 1] += block[i] * block[j]  # G[i, j]
        for row in range(cross.shape[1]):
            cross[i, row] += block[i] * block[n + row]
    ridge = PRIOR_RIDGE + RIDGE * blocks_learnt(normal)
    for i in range(n):  # Cholesky of G + ridge (not on the constant) into the lower triangle
        for j in range(i + 1):
            total = normal[j, i + 1] + (ridge if i == j and i > 0 else 0.0)
            for k in range(j):
                total -= normal[i, k] * normal[j, k]
            if i == j:
                normal[i, i] = math.sqrt(max(total, 1e-12 * blocks_learnt(normal)))
            else:
                normal[i, j] = total / normal[j, j]


@inline_kernel
def _block_deviations_row(block, cross, factor, weights, record, learn):
    """Score one block against the fit so far: ``(worst, column)``, the largest squared
    deviation of a residual in units of that residual's mean square deviation over the blocks
    scored before, and its column (0 and -1 while fewer than ``MIN_SCORED_BLOCKS``); when
    ``learn``, add its deviations to ``record`` instead (and return 0 and -1)."""
    n = N_REGRESSORS
    fit_weights_row(factor, block[:n], weights)
    scored = record[SCORED]
    worst = 0.0
    worst_column = -1
    for row in range(cross.shape[1]):
        deviation = block[n + row]
        for k in range(n):
            deviation -= weights[k] * cross[k, row]
        squared = deviation * deviation
        deviations = N_RECORD_FIELDS + row
        if learn:
            record[deviations] += squared
        elif scored >= MIN_SCORED_BLOCKS and record[deviations] > 0.0:
            ratio = squared * scored / record[deviations]
            if ratio > worst:
                worst = ratio
                worst_column = row
    if learn:
        record[SCORED] = scored + 1.0
    return worst, worst_column


@kernel
def close_block_row(pending, normal, cross, record, weights, closed, block_steps) -> None:
    """Block ``closed`` (0-based) of the run has ended: learn the block that is now older than
    the delay, unless it shows a change, and put the new block's mean in its place in the ring.

    ``pending`` is ``(ring + 1, N_REGRESSORS + R)`` for the fit's ``R`` columns: the ring of
    block means, then the running sum of the block in progress, which is cleared.  ``normal``
    ``(N_REGRESSORS, N_REGRESSORS + 1)`` holds the normal equations and their factor (module
    docstring), ``cross`` ``(N_REGRESSORS, R)``.  ``record`` is ``(N_RECORD_FIELDS + R,)``:
    frozen (1.0) or not, the blocks scored, the block (0-based from ``fit_start``) and column
    of the change that froze it, and each column's sum of squared deviations from the fit.
    ``weights`` is scratch of ``N_REGRESSORS``.
    """
    ring = pending.shape[0] - 1
    slot = closed % ring
    if closed >= ring and record[FROZEN] == 0.0:
        oldest = pending[slot]
        total = 0.0
        for k in range(oldest.shape[0]):
            total += oldest[k]
        if math.isfinite(total):
            if blocks_learnt(normal) >= MIN_FIT_BLOCKS:
                worst, column = _block_deviations_row(oldest, cross, normal, weights, record, False)
                if worst > FREEZE_SIGMAS * FREEZE_SIGMAS:
                    record[FROZEN] = 1.0  # a change: hold the fit for the rest of the run
                    record[CHANGE_BLOCK] = closed - ring
                    record[CHANGE_COLUMN] = column
                else:
                    _block_deviations_row(oldest, cross, normal, weights, record, True)
            if record[FROZEN] == 0.0:
                _learn_block_row(oldest, normal, cross)
    current = pending[ring]
    for k in range(pending.shape[1]):
        pending[slot, k] = current[k] / block_steps
        current[k] = 0.0
