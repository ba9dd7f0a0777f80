"""The fault classes isolation decides between: the one place the class list lives.

A class is a fault *location and type* the residual suite can tell apart: the type is the
paper's (``output`` = sensor, ``input`` = supply voltage, ``process`` = wheel torque) and the
location its channel.  Fault modes the residuals cannot separate are merged into one class:

* ``torque_1`` / ``torque_2`` (and ``torque_3`` / ``torque_4``): both motors of a side get the
  same voltage, so the IMU-driven InvSim can only explain a torque fault as a change shared by the
  side, and the encoders never see torque faults (the body does not load the motors).  They merge
  into ``process.torque_left`` and ``process.torque_right``.

The fault profile (step, ramp, ...) is a label of an episode, not a class: it does not change
*where* a fault is.  ``classifiers.signatures`` recomputes isolability from the residuals and a
test holds it to this table.
"""

from __future__ import annotations

from .faults import CHANNELS, Fault
from .model import INPUT_NAMES, OUTPUT_NAMES

NO_FAULT = "no_fault"
MERGED_MODES: dict[str, str] = {
    "process.torque_1": "process.torque_left",
    "process.torque_2": "process.torque_left",
    "process.torque_3": "process.torque_right",
    "process.torque_4": "process.torque_right",
}
FAULT_CLASSES: tuple[str, ...] = (
    tuple(f"output.{c}" for c in OUTPUT_NAMES)
    + tuple(f"input.{c}" for c in INPUT_NAMES)
    + ("process.torque_left", "process.torque_right")
)
"""Every fault class, in the order of the env's declare actions and the classifiers' outputs."""
CLASSES_WITH_NO_FAULT: tuple[str, ...] = (NO_FAULT, *FAULT_CLASSES)


def fault_mode(fault: Fault) -> str:
    """The fault's mode before merging, ``location.channel``."""
    return fault.name


def fault_class(fault: Fault) -> str:
    """The class a fault belongs to."""
    return MERGED_MODES.get(fault.name, fault.name)


def fault_class_index(fault: Fault) -> int:
    """Index of the fault's class in :data:`FAULT_CLASSES`."""
    return FAULT_CLASSES.index(fault_class(fault))


def all_fault_modes() -> tuple[str, ...]:
    """Every single-fault mode of the catalogue (``torque_left``/``right`` are pairs, not modes)."""
    return tuple(
        f"{location}.{channel}"
        for location, channels in CHANNELS.items()
        for channel in channels
        if channel not in ("torque_left", "torque_right")
    )
