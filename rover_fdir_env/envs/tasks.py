"""The task an agent solves on RoverFDIR-v0, and the reward of each: swappable parts.

Both tasks score an action with the one rule of :mod:`rover_fdir_env.diagnosis` (the rule the
benchmark's metrics use), at the time of the observation the action answers.

``task="diagnose"`` (the default): **say at every step what is wrong.**  Action ``0`` means "no
fault", ``i >= 1`` names ``FAULT_CLASSES[i - 1]``.  Each step pays :class:`DiagnoseReward` for
that step's outcome and the episode runs to the horizon (truncated).  The action never changes
what the rover does, so a step's value is its own reward: ``gamma = 0`` is exact, the problem is
a contextual bandit, and an SB3 policy learns it from reward alone.  Its greedy action is an
isolator the benchmark scores like a supervised classifier.

``task="declare"``: **the speed/accuracy game: declare once.**  Action ``0`` keeps watching,
``i >= 1`` declares ``FAULT_CLASSES[i - 1]`` and (by default) ends the episode.  The reward is
:class:`DeclareReward`.  So that a discounting learner does not find that waiting dominates:

* the cost of delay is paid as it accrues (each watching step while a fault acts costs
  ``delay_penalty`` per second of it), not discounted into the declaration's bonus;
* the horizon *terminates* the episode (the missed-fault penalty ends the task, so there is
  nothing to bootstrap past it), and the observation carries the time to go
  (``task.time_to_go_s``, its last entry), so the horizon is part of the state;
* ``wrong_class_ends=False`` lets a wrong declaration cost its penalty and the episode go on.

Undiscounted, a correct declaration still returns ``correct_bonus - delay_penalty * delay``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..diagnosis import CORRECT, FALSE_ALARM, STEP_OUTCOMES, UNDETECTED, WRONG_CLASS
from ..plumbing import is_finite_number

TASKS = ("diagnose", "declare")
"""The env's task modes; the first is the default."""
DECLARE_OUTCOMES = ("watching", "correct", "wrong_class", "false_alarm", "missed", "no_alarm")
"""``info["outcome"]`` under ``task="declare"``: still running, or how the episode ended."""
WATCHING, DECLARED_CORRECT, DECLARED_WRONG, DECLARED_FALSE, MISSED, NO_ALARM = range(6)
DIAGNOSE_OUTCOMES = ("start", *STEP_OUTCOMES)
"""``info["outcome"]`` under ``task="diagnose"``: the outcome of the step just scored
(``start`` after a reset); code ``k + 1`` is :data:`~rover_fdir_env.diagnosis.STEP_OUTCOMES`
``[k]``."""
RECOMMENDED_GAMMA = {"diagnose": 0.0, "declare": 0.99}
"""Discount per decision step each task is meant for (``diagnose``: exact, see above)."""


def _check_weights(reward: object) -> None:
    """Every float field of a reward must be a finite number >= 0 (named in the error)."""
    for field in dataclasses.fields(reward):
        value = getattr(reward, field.name)
        if field.type in (bool, "bool"):
            if not isinstance(value, bool):
                raise ValueError(
                    f"{type(reward).__name__}.{field.name} must be True or False, got {value!r}"
                )
            continue
        if not is_finite_number(value) or value < 0.0:
            raise ValueError(
                f"{type(reward).__name__}.{field.name} must be a finite number >= 0, got {value!r}"
            )


@dataclass(frozen=True)
class DiagnoseReward:
    """Per-step reward of ``task="diagnose"`` (weights >= 0; a quiet step earns 0).

    With the defaults, naming a class one is sure of beats saying "no fault" only while
    P(no fault acts) < 3/7 (0.15 (1 - p) > 0.2 p), so false alarms are priced above misses.
    """

    right_class_reward: float = 0.1  # names exactly the acting fault
    false_alarm_cost: float = 0.2  # names a fault while none acts
    wrong_class_cost: float = 0.05  # names another fault than the acting one
    undetected_cost: float = 0.05  # says "no fault" while a fault acts

    def __post_init__(self) -> None:
        _check_weights(self)

    def __call__(self, outcomes: np.ndarray) -> np.ndarray:
        """Rewards of :mod:`~rover_fdir_env.diagnosis` step outcome codes, looked up by code
        (``np.select`` over one mask per outcome took a fifth of a single env's step)."""
        by_code = np.zeros(len(STEP_OUTCOMES))  # quiet: 0
        by_code[[CORRECT, FALSE_ALARM, WRONG_CLASS, UNDETECTED]] = (
            self.right_class_reward,
            -self.false_alarm_cost,
            -self.wrong_class_cost,
            -self.undetected_cost,
        )
        return by_code[np.asarray(outcomes)]


@dataclass(frozen=True)
class DeclareReward:
    """Reward of ``task="declare"`` (weights >= 0); see the module docstring.

    ========================================  ==========================================
    declares the acting fault's class         ``+correct_bonus`` [1], ends the episode
    declares another class while a fault acts ``-wrong_class_penalty`` [0.5]; ends it
                                              unless ``wrong_class_ends`` is False
    declares while no fault acts              ``-false_alarm_penalty`` [1], ends it
    watches one step while a fault acts       ``-delay_penalty`` [0.02] per second of it
    reaches the horizon with a fault acting   ``-missed_fault_penalty`` [1] (terminated)
    reaches the horizon fault-free            0 (terminated)
    ========================================  ==========================================
    """

    correct_bonus: float = 1.0
    delay_penalty: float = 0.02  # per second a fault acts undeclared
    false_alarm_penalty: float = 1.0
    wrong_class_penalty: float = 0.5
    missed_fault_penalty: float = 1.0
    wrong_class_ends: bool = True

    def __post_init__(self) -> None:
        _check_weights(self)


REWARDS: dict[str, type] = {"diagnose": DiagnoseReward, "declare": DeclareReward}
"""The reward type of each task."""
REWARD_FIELDS: dict[str, tuple[str, ...]] = {
    task: tuple(f.name for f in dataclasses.fields(reward)) for task, reward in REWARDS.items()
}


def check_task(task: object) -> str:
    """The task name, or a ValueError naming the allowed ones."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    return str(task)
