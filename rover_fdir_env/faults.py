"""Faults: where they act, how they evolve in time, and how the kernels apply them.

A :class:`Fault` acts on one *slot*: an output channel (sensor), an input (a side voltage) or a
process variable (a wheel torque, between the motors and the rigid body).  Its *profile* says how
it evolves once active (``onset <= t < onset + duration``):

========== ===================================================================================
step        ``+ magnitude`` (the paper's faults)
ramp        ``+ magnitude * min(1, (t - onset) / ramp_time)``: an incipient drift
intermittent ``+ magnitude`` during the first ``duty_cycle`` of every ``period`` seconds
stuck       the signal freezes at its value at onset (plus ``magnitude``, normally 0); sensors
            and voltages only
gain        ``* (1 + magnitude)``: a multiplicative (scale-factor) fault
========== ===================================================================================

Several faults may act at once; on the same slot they compose in the order given.  The kernels
read faults as a float array with one row per slot (``torque_left`` becomes two rows), in the
column layout below; fault values are held over each 0.01 s step (zero-order hold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .jit import forced_inline_kernel, inline_kernel
from .model import INPUT_NAMES, N_OUTPUTS, OUTPUT_NAMES, PROCESS_NAMES
from .plumbing import is_finite_number

LOCATIONS = ("output", "input", "process")
PROFILES = ("step", "ramp", "intermittent", "stuck", "gain")
PAIRED_TORQUES = {"torque_left": ("torque_1", "torque_2"), "torque_right": ("torque_3", "torque_4")}
CHANNELS: dict[str, tuple[str, ...]] = {
    "output": OUTPUT_NAMES,
    "input": INPUT_NAMES,
    "process": PROCESS_NAMES + tuple(PAIRED_TORQUES),
}
PROFILES_BY_LOCATION: dict[str, tuple[str, ...]] = {
    "output": PROFILES,
    "input": PROFILES,
    "process": ("step", "ramp", "intermittent", "gain"),
}

# Slots: outputs 0..15, inputs 16..17, torques 18..21.
FIRST_INPUT_SLOT = N_OUTPUTS
FIRST_TORQUE_SLOT = N_OUTPUTS + len(INPUT_NAMES)
N_SLOTS = FIRST_TORQUE_SLOT + len(PROCESS_NAMES)

# Columns of the compiled fault table, and the profile codes.
SLOT, PROFILE, MAGNITUDE, ONSET, END, PERIOD, DUTY_CYCLE, RAMP_TIME = range(8)
N_FAULT_COLUMNS = 8
STEP, RAMP, INTERMITTENT, STUCK, GAIN = range(len(PROFILES))


@dataclass(frozen=True)
class Fault:
    """One fault: ``Fault("input", "voltage_left", 1.0, onset=15.0)`` is the paper's case 2.

    Units follow the channel (m, rad, m/s^2, rad/s, V or N m); a ``gain`` fault's magnitude is
    relative (0.1 = +10 %).  ``duration=None`` lasts to the end of the run.
    """

    location: str
    channel: str
    magnitude: float
    onset: float = 0.0
    profile: str = "step"
    duration: float | None = None
    ramp_time: float = 10.0
    period: float = 2.0
    duty_cycle: float = 0.5

    def __post_init__(self) -> None:
        if self.location not in LOCATIONS:
            raise ValueError(
                f"Fault.location must be one of {', '.join(LOCATIONS)}; got {self.location!r}"
            )
        allowed = CHANNELS[self.location]
        if self.channel not in allowed:
            raise ValueError(
                f"Fault.channel {self.channel!r} is not a channel of location {self.location!r}; "
                f"allowed: {', '.join(allowed)}"
            )
        if self.profile not in PROFILES:
            raise ValueError(
                f"Fault.profile must be one of {', '.join(PROFILES)}; got {self.profile!r}"
            )
        if self.profile not in PROFILES_BY_LOCATION[self.location]:
            raise ValueError(
                f"Fault.profile {self.profile!r} does not apply to {self.location} faults; "
                "allowed: "
                f"{', '.join(PROFILES_BY_LOCATION[self.location])}"
            )
        for name in ("magnitude", "onset", "ramp_time", "period", "duty_cycle"):
            _require_finite(name, getattr(self, name))
            object.__setattr__(self, name, float(getattr(self, name)))  # numpy scalars too
        limit = magnitude_limit(self.name, self.profile)
        if abs(self.magnitude) > limit:
            unit = "relative" if self.profile == "gain" else "in the channel's unit"
            raise ValueError(
                f"Fault.magnitude {self.magnitude!r} of {self.name} ({self.profile}) is beyond "
                f"what the model represents; allowed: |magnitude| <= {limit:g} ({unit})"
            )
        if self.onset < 0.0:
            raise ValueError(f"Fault.onset must be >= 0 s, got {self.onset!r}")
        if self.duration is not None:
            _require_finite("duration", self.duration)
            if self.duration <= 0.0:
                raise ValueError(f"Fault.duration must be > 0 s or None, got {self.duration!r}")
        for name in ("ramp_time", "period"):
            value = getattr(self, name)
            _require_finite(name, value)
            if value <= 0.0:
                raise ValueError(f"Fault.{name} must be > 0 s, got {value!r}")
        _require_finite("duty_cycle", self.duty_cycle)
        if not 0.0 < self.duty_cycle <= 1.0:
            raise ValueError(f"Fault.duty_cycle must be in (0, 1], got {self.duty_cycle!r}")

    @property
    def end(self) -> float:
        """Time [s] the fault stops acting (inf when it never does)."""
        return math.inf if self.duration is None else self.onset + self.duration

    @property
    def name(self) -> str:
        """``location.channel`` as residual names and the CLI spell it."""
        return f"{self.location}.{self.channel}"

    def slots(self) -> tuple[int, ...]:
        """Kernel slots this fault acts on."""
        if self.location == "output":
            return (OUTPUT_NAMES.index(self.channel),)
        if self.location == "input":
            return (FIRST_INPUT_SLOT + INPUT_NAMES.index(self.channel),)
        torques = PAIRED_TORQUES.get(self.channel, (self.channel,))
        return tuple(FIRST_TORQUE_SLOT + PROCESS_NAMES.index(t) for t in torques)

    def value(self, time: np.ndarray) -> np.ndarray:
        """The additive fault signal over ``time`` [s] (gain and stuck faults: their magnitude
        where active), as the kernels apply it at each step."""
        return np.array([_profile_offset(self._row(0), float(t)) for t in np.asarray(time)])

    def _row(self, slot: int) -> np.ndarray:
        row = np.empty(N_FAULT_COLUMNS)
        row[SLOT] = slot
        row[PROFILE] = PROFILES.index(self.profile)
        row[MAGNITUDE] = self.magnitude
        row[ONSET] = self.onset
        row[END] = self.end
        row[PERIOD] = self.period
        row[DUTY_CYCLE] = self.duty_cycle
        row[RAMP_TIME] = self.ramp_time
        return row


MAGNITUDE_LIMITS: dict[str, float] = {
    "position": 100.0,  # m
    "roll": math.pi,  # rad
    "pitch": math.pi,
    "yaw": math.pi,
    "accel": 100.0,  # m/s^2, ten g
    "gyro": 50.0,  # rad/s
    "encoder": 500.0,  # rad/s, twenty times the motors' top speed at the supply limit
    "voltage": 24.0,  # V, twice the supply limit
    "torque": 1.0,  # N m, four times a motor's peak torque
}
"""Largest additive fault magnitude per channel prefix the model represents: beyond them the
simulated rover itself diverges (a 100 N m torque fault gave 46 % NaN residuals)."""
GAIN_LIMIT = 10.0
"""Largest |relative change| of a ``gain`` fault (+-1000 %)."""


def magnitude_limit(fault_name: str, profile: str) -> float:
    """Largest |magnitude| of a fault of mode ``location.channel`` and ``profile``."""
    if profile == "gain":
        return GAIN_LIMIT
    channel = fault_name.split(".", 1)[1]
    for prefix, limit in MAGNITUDE_LIMITS.items():
        if channel.startswith(prefix):
            return limit
    raise ValueError(f"no magnitude limit for {fault_name!r}")


def _require_finite(name: str, value: float) -> None:
    if not is_finite_number(value):
        raise ValueError(f"Fault.{name} must be a finite number, got {value!r}")


def parse_fault(text: str) -> Fault:
    """Parse the CLI form ``LOCATION.CHANNEL=MAGNITUDE@ONSET[:PROFILE]``.

    For example ``input.voltage_left=1@15`` is the paper's case 2.
    """
    try:
        target, rest = text.split("=", 1)
        location, channel = target.split(".", 1)
        magnitude_text, onset_text = rest.split("@", 1)
        profile = "step"
        if ":" in onset_text:
            onset_text, profile = onset_text.split(":", 1)
        magnitude, onset = float(magnitude_text), float(onset_text)
    except ValueError:
        raise ValueError(
            f"--fault {text!r} must look like LOCATION.CHANNEL=MAGNITUDE@ONSET[:PROFILE], "
            "e.g. input.voltage_left=1@15"
        ) from None
    return Fault(location, channel, magnitude, onset=onset, profile=profile)


def compile_faults(faults: list[Fault] | tuple[Fault, ...]) -> np.ndarray:
    """The ``(rows, 8)`` fault table the kernels read (one row per slot)."""
    rows = [fault._row(slot) for fault in faults for slot in fault.slots()]
    return np.array(rows, dtype=np.float64).reshape(len(rows), N_FAULT_COLUMNS)


@inline_kernel
def _is_active(row, time: float) -> bool:
    if time < row[ONSET] or time >= row[END]:
        return False
    if int(row[PROFILE]) == INTERMITTENT:
        phase = (time - row[ONSET]) % row[PERIOD]
        return phase < row[DUTY_CYCLE] * row[PERIOD]
    return True


@inline_kernel
def _profile_offset(row, time: float) -> float:
    """Additive value of one fault row at ``time`` (its magnitude for gain/stuck rows)."""
    if not _is_active(row, time):
        return 0.0
    if int(row[PROFILE]) == RAMP:
        return row[MAGNITUDE] * min(1.0, (time - row[ONSET]) / row[RAMP_TIME])
    return row[MAGNITUDE]


@forced_inline_kernel
def apply_faults_row(faults, held, time, values, first_slot) -> None:
    """Apply the faults on slots ``first_slot .. first_slot + len(values)`` to ``values`` in place.

    ``held`` (one entry per fault row, NaN until onset) remembers what a stuck signal froze at.
    ``first_slot`` is a float: numba compiles a version of a kernel for every int constant it is
    called with, and it is called with two.
    """
    for row_index in range(faults.shape[0]):
        row = faults[row_index]
        channel = int(row[SLOT] - first_slot)
        if channel < 0 or channel >= values.shape[0] or not _is_active(row, time):
            continue
        profile = int(row[PROFILE])
        if profile == GAIN:
            values[channel] *= 1.0 + row[MAGNITUDE]
        elif profile == STUCK:
            if math.isnan(held[row_index]):
                held[row_index] = values[channel]
            values[channel] = held[row_index] + row[MAGNITUDE]
        else:
            values[channel] += _profile_offset(row, time)


@inline_kernel
def apply_fault_rates_row(faults, time, rates, first_slot) -> None:
    """Apply the faults' effect on the time derivatives of the signals in ``rates`` (in place)."""
    for row_index in range(faults.shape[0]):
        row = faults[row_index]
        channel = int(row[SLOT]) - first_slot
        if channel < 0 or channel >= rates.shape[0] or not _is_active(row, time):
            continue
        profile = int(row[PROFILE])
        if profile == GAIN:
            rates[channel] *= 1.0 + row[MAGNITUDE]
        elif profile == STUCK:
            rates[channel] = 0.0
        elif profile == RAMP and time - row[ONSET] < row[RAMP_TIME]:
            rates[channel] += row[MAGNITUDE] / row[RAMP_TIME]


@forced_inline_kernel
def torque_fault_row(faults, time, torque_gain, torque_offset) -> None:
    """Process faults as the affine map ``tau -> tau * (1 + gain) + offset`` per wheel."""
    torque_gain[:] = 0.0
    torque_offset[:] = 0.0
    for row_index in range(faults.shape[0]):
        row = faults[row_index]
        motor = int(row[SLOT]) - FIRST_TORQUE_SLOT
        if motor < 0 or not _is_active(row, time):
            continue
        if int(row[PROFILE]) == GAIN:
            scale = 1.0 + row[MAGNITUDE]
            torque_gain[motor] = (1.0 + torque_gain[motor]) * scale - 1.0
            torque_offset[motor] *= scale
        else:
            torque_offset[motor] += _profile_offset(row, time)
