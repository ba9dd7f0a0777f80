"""What one diagnosis is at one step: the scoring rule the env's tasks and the metrics share.

A diagnoser at a step either raises an alarm or not, and names a set of fault classes (one class
for the env's actions and most isolators; none for an alarm of unknown cause).  Against the
faults acting at that step (the classes of every fault with ``onset <= t < end``):

=================  ===============================================
``quiet``          no alarm, no fault acts
``false_alarm``    an alarm while no fault acts
``undetected``     no alarm while a fault acts
``wrong_class``    an alarm while a fault acts, naming another set
``correct``        an alarm naming exactly the set of acting faults
=================  ===============================================

``RoverFDIR-v0`` rewards these outcomes (``rover_fdir_env.envs.tasks``) and ``training.metrics``
builds its episode scores (false alarms, detection, isolation) from them, so the env and the
benchmark cannot disagree on what a right answer is.
"""

from __future__ import annotations

import numpy as np

STEP_OUTCOMES = ("quiet", "false_alarm", "undetected", "wrong_class", "correct")
"""Names of :func:`step_outcomes`' codes, in code order."""
QUIET, FALSE_ALARM, UNDETECTED, WRONG_CLASS, CORRECT = range(len(STEP_OUTCOMES))


def step_outcomes(alarm: np.ndarray, diagnosed: np.ndarray, acting: np.ndarray) -> np.ndarray:
    """Outcome codes ``(...)`` of diagnoses against the truth (module docstring).

    ``alarm`` ``(...)`` bool: the diagnoser says a fault acts.  ``diagnosed`` ``(..., C)`` bool:
    the classes it names.  ``acting`` ``(..., C)`` bool: the classes of the faults acting.
    """
    alarm = np.asarray(alarm, dtype=bool)
    diagnosed = np.asarray(diagnosed, dtype=bool)
    acting = np.asarray(acting, dtype=bool)
    faulty = acting.any(axis=-1)
    exact = np.all(diagnosed == acting, axis=-1)
    return np.asarray(_BY_CASE[4 * alarm + 2 * faulty + exact])


# The outcome of each case, indexed 4 alarm + 2 faulty + exact (the table above: without an
# alarm what is named does not count, nor is it with an alarm while no fault acts).
_BY_CASE = np.array(
    [QUIET, QUIET, UNDETECTED, UNDETECTED, FALSE_ALARM, FALSE_ALARM, WRONG_CLASS, CORRECT],
    dtype=np.int64,
)
