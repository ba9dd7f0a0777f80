"""Scenario: everything that makes one episode what it is (faults, noise, mismatch, path, seed).

:class:`ScenarioSampler` draws scenarios from the distribution a :class:`SamplerConfig`
describes, one per seed (dataset generation, the Gymnasium env, the benchmark).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from .disturbances import Disturbance
from .fault_classes import FAULT_CLASSES, MERGED_MODES
from .faults import CHANNELS, LOCATIONS, PROFILES, PROFILES_BY_LOCATION, Fault, magnitude_limit
from .guidance import DEFAULT_PATH, ControllerConfig
from .model import INPUT_NAMES
from .noise import SensorNoise
from .parameters import PARAMETER_NAMES, RoverParameters
from .plumbing import check_seed, is_finite_number
from .timing import steps_in


@dataclass(frozen=True)
class Scenario:
    """One episode's conditions.  The defaults are the paper's: exact model, no noise, no load.

    ``parameter_mismatch`` maps :class:`RoverParameters` field names to relative changes of the
    *true* rover against the nominal model the estimators use (``{"mass": 0.1}``: 10 % heavier).
    ``start_pose`` is (x [m], y [m], yaw [rad]).  ``seed`` drives every random draw of the
    episode (noise, biases) through ``numpy.random.SeedSequence``.

    The frozen defaults are one shared instance each, not one per scenario: a vector env of
    100,000 envs keeps its scenarios, and the copies took 0.4 kB of each one's 2.5 kB.
    """

    faults: tuple[Fault, ...] = ()
    duration: float = 30.0
    seed: int = 0
    noise: SensorNoise = SensorNoise()
    parameter_mismatch: dict[str, float] = field(default_factory=dict)
    disturbance: Disturbance = Disturbance()
    waypoints: tuple[tuple[float, float], ...] = DEFAULT_PATH
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    parameters: RoverParameters = RoverParameters()
    controller: ControllerConfig = ControllerConfig()

    def __post_init__(self) -> None:
        object.__setattr__(self, "faults", tuple(self.faults))
        if not all(isinstance(f, Fault) for f in self.faults):
            raise ValueError("Scenario.faults must be a sequence of Fault objects")
        for name, kind, example in (
            ("noise", SensorNoise, "SensorNoise.realistic()"),
            ("disturbance", Disturbance, "Disturbance(body_force_x=-0.2)"),
            ("parameters", RoverParameters, "RoverParameters()"),
            ("controller", ControllerConfig, "ControllerConfig()"),
        ):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(
                    f"Scenario.{name} must be a {kind.__name__} (e.g. {example}), got "
                    f"{getattr(self, name)!r}"
                )
        top = SAMPLER_LIMITS["duration"]
        if not is_finite_number(self.duration) or not 0.0 < self.duration <= top:
            raise ValueError(
                f"Scenario.duration must be in (0, {top:g}] s (an episode of {top:g} s already "
                f"takes about 0.3 GB of residuals), got {self.duration!r}"
            )
        steps_in(self.duration, what="Scenario.duration")  # a whole number of kernel steps
        for fault in self.faults:
            if fault.onset >= self.duration:
                raise ValueError(
                    f"Fault.onset {fault.onset} s of {fault.name} is past the end of the run "
                    f"({self.duration} s); allowed: 0 <= onset < duration"
                )
        check_seed("Scenario.seed", self.seed)
        waypoints = np.asarray(self.waypoints, dtype=float)
        if len(waypoints) > MAX_WAYPOINTS:
            raise ValueError(
                f"Scenario.waypoints holds {len(waypoints)}; allowed: <= {MAX_WAYPOINTS}"
            )
        if waypoints.ndim != 2 or waypoints.shape[1] != 2 or len(waypoints) == 0:
            raise ValueError("Scenario.waypoints must be a non-empty sequence of (x, y) pairs [m]")
        if not np.all(np.isfinite(waypoints)) or not np.all(np.isfinite(self.start_pose)):
            raise ValueError("Scenario.waypoints and Scenario.start_pose must be finite")
        if len(self.start_pose) != 3:
            raise ValueError("Scenario.start_pose must be (x [m], y [m], yaw [rad])")
        for name, change in self.parameter_mismatch.items():
            if not math.isfinite(change) or change <= -1.0:
                raise ValueError(
                    f"Scenario.parameter_mismatch[{name!r}] must be a finite relative change > -1, "
                    f"got {change!r}"
                )
        self.true_parameters  # noqa: B018 (validates the names)

    @property
    def true_parameters(self) -> RoverParameters:
        """The faulted rover's own parameters (nominal ones with the mismatch applied)."""
        return self.parameters.scaled(self.parameter_mismatch)


# --- Sampling scenarios -------------------------------------------------------------------------

FAULT_SCALES: dict[str, float] = {
    **{f"output.position_{axis}": 0.01 for axis in "xyz"},  # m
    **{f"output.{angle}": 0.02 for angle in ("roll", "pitch", "yaw")},  # rad
    **{f"output.accel_{axis}": 0.5 for axis in "xyz"},  # m/s^2 (the paper's case 1)
    **{f"output.gyro_{axis}": 0.02 for axis in "xyz"},  # rad/s
    **{f"output.encoder_{motor}": 0.5 for motor in range(1, 5)},  # rad/s
    **{f"input.{voltage}": 1.0 for voltage in INPUT_NAMES},  # V (the paper's case 2)
    **{f"process.{torque}": 0.05 for torque in CHANNELS["process"]},  # N m (the paper's case 3)
}
"""Reference magnitude of an additive fault on each ``location.channel``: the sampler's magnitude
ranges are multiples of it.  A multiple of 0.05 sits at the noise floor of
``SensorNoise.realistic()`` (accel 0.028 m/s^2, gyro bias 1e-3 rad/s, attitude 8.7e-4 rad, encoder
quantum 0.052 rad/s); a multiple of 2 is four times the paper's accel_x fault."""

VALUE_FAULT_EXCLUSIONS: dict[str, tuple[str, ...]] = {
    **{
        f"output.{c}": ("stuck", "gain")
        for c in ("position_z", "roll", "pitch", "gyro_x", "gyro_y")
    },
    "output.accel_z": ("stuck",),
}
"""Profiles the sampler does not draw for a channel: on flat ground these channels are constant
(zero, or gravity for accel_z), so freezing or scaling them changes nothing a residual can see."""

DEFAULT_MISMATCH_PARAMETERS: tuple[str, ...] = (
    "mass",
    "inertia_zz",
    "friction_surge",
    "friction_sway",
    "friction_yaw",
    "resistance",
    "inductance",
    "back_emf_constant",
    "torque_constant",
    "motor_inertia",
    "viscous_friction",
    "base_friction",
)
"""Parameters a sampled true rover differs in from the nominal model: the ones identified from
tests (mass, inertia, friction, motor constants), not geometry or physical constants."""

SAMPLER_LIMITS: dict[str, float] = {
    "noise_level": 10.0,  # x SensorNoise.realistic()
    "disturbance_level": 20.0,  # N, about the drive's whole traction
    "mismatch_level": 0.5,  # relative: a parameter at half or one and a half times nominal
    "duration": 3600.0,  # s, an hour of driving in one episode
    "n_waypoints": 1000,
}
"""Largest values the sampler accepts: beyond them the simulated rover diverges or an episode no
longer fits in memory (the magnitude ranges are bounded by ``faults.MAGNITUDE_LIMITS``)."""

MAX_WAYPOINTS = 10_000
"""Most waypoints a scenario may list (the controller scans them per step)."""

MIN_FAULT_FREE_START = 1.0
"""Seconds every sampled episode runs fault-free at least (the estimators settle in the first)."""

_RANGE_FIELDS = (
    "output_magnitude",
    "input_magnitude",
    "process_magnitude",
    "gain_magnitude",
    "onset",
    "ramp_time",
    "intermittent_period",
    "duty_cycle",
    "segment_length",
)


@dataclass(frozen=True)
class SamplerConfig:
    """The distribution :class:`ScenarioSampler` draws episodes from.  Ranges are ``(low, high)``.

    Faults (one per faulty episode, lasting to the end of the run):

    * ``no_fault_probability``: share of fault-free episodes.
    * ``locations`` and ``channels``: the fault modes drawn from, as ``location.channel`` names
      (``process.torque_left`` is a fault on both left wheels); no ``channels`` means every
      channel of ``locations``.  The class (:data:`~rover_fdir_env.fault_classes.FAULT_CLASSES`)
      is drawn uniformly among those the modes cover, then a mode of that class uniformly.
    * ``profiles``: drawn uniformly among those that apply to the mode (process faults cannot
      be ``stuck``; :data:`VALUE_FAULT_EXCLUSIONS`).
    * ``output_magnitude``, ``input_magnitude``, ``process_magnitude``: additive magnitudes in
      multiples of the channel's :data:`FAULT_SCALES` entry, log-uniform, random sign.
    * ``gain_magnitude``: relative change of a ``gain`` fault (0.1 = 10 %), log-uniform, random
      sign.  A ``stuck`` signal freezes at its value at onset (magnitude 0).
    * ``onset`` [s], uniform; ``onset[0] >= MIN_FAULT_FREE_START``, ``onset[1] < duration``.
    * ``ramp_time`` [s] of ramps; ``intermittent_period`` [s] and ``duty_cycle`` of intermittent
      faults; all uniform.

    Conditions (none of them a fault):

    * ``noise_level``: scale of ``SensorNoise.realistic()`` (0 = exact sensors, 1 = realistic).
    * ``mismatch_level``: each of ``mismatch_parameters`` of the true rover differs from the
      nominal model by a uniform relative change in ``[-level, level]`` (0 = exact model).
    * ``disturbance_probability`` of an external load; ``disturbance_level`` [N] bounds it: a
      slope pull of uniform size up to the level in a uniform direction, a soil resistance along
      the body up to half the level, a yaw moment up to ``0.05 m`` times the level, all scaled by
      ``1 + v sin(2 pi t / T)`` with ``v`` uniform in [0, 0.5] and ``T`` in [5, 30] s.
    * ``random_paths``: ``n_waypoints`` waypoints (uniform integer) from the start at the origin
      heading +x, each ``segment_length`` [m] on from the last, turning by a uniform angle within
      ``+-max_turn_deg`` from the previous heading; otherwise the default path (paper Fig. 7).
    * ``duration`` [s] of the episode.
    """

    no_fault_probability: float = 0.3
    locations: tuple[str, ...] = LOCATIONS
    channels: tuple[str, ...] = ()
    profiles: tuple[str, ...] = PROFILES
    output_magnitude: tuple[float, float] = (0.05, 2.0)
    input_magnitude: tuple[float, float] = (0.05, 2.0)
    process_magnitude: tuple[float, float] = (0.05, 2.0)
    gain_magnitude: tuple[float, float] = (0.02, 0.5)
    onset: tuple[float, float] = (2.0, 25.0)
    ramp_time: tuple[float, float] = (2.0, 10.0)
    intermittent_period: tuple[float, float] = (1.0, 4.0)
    duty_cycle: tuple[float, float] = (0.2, 0.8)
    noise_level: float = 1.0
    mismatch_level: float = 0.05
    mismatch_parameters: tuple[str, ...] = DEFAULT_MISMATCH_PARAMETERS
    disturbance_probability: float = 0.2
    disturbance_level: float = 1.0
    random_paths: bool = True
    n_waypoints: tuple[int, int] = (4, 6)
    segment_length: tuple[float, float] = (1.5, 3.0)
    max_turn_deg: float = 90.0
    duration: float = 30.0

    def __post_init__(self) -> None:
        for name in (
            "locations",
            "channels",
            "profiles",
            "mismatch_parameters",
            "n_waypoints",
            *_RANGE_FIELDS,
        ):
            value = getattr(self, name)
            if isinstance(value, list | tuple):
                object.__setattr__(self, name, tuple(value))
        self._check_choices("locations", self.locations, LOCATIONS)
        self._check_choices("profiles", self.profiles, PROFILES)
        self._check_choices(
            "mismatch_parameters", self.mismatch_parameters, PARAMETER_NAMES, allow_empty=True
        )
        allowed_modes = [f"{loc}.{ch}" for loc in self.locations for ch in CHANNELS[loc]]
        self._check_choices("channels", self.channels, allowed_modes, allow_empty=True)
        for mode in self.fault_modes:
            if not self.profiles_for(mode):
                raise ValueError(
                    f"SamplerConfig.profiles {self.profiles} has no profile that applies to "
                    f"{mode}; allowed there: {', '.join(_applicable_profiles(mode))}"
                )
        for name in ("no_fault_probability", "disturbance_probability"):
            _check_number(name, getattr(self, name), 0.0, 1.0)
        for name in ("noise_level", "disturbance_level", "mismatch_level"):
            _check_number(name, getattr(self, name), 0.0, SAMPLER_LIMITS[name])
        _check_number("max_turn_deg", self.max_turn_deg, 0.0, 180.0)
        _check_number("duration", self.duration, 0.0, SAMPLER_LIMITS["duration"], open_low=True)
        steps_in(self.duration, what="SamplerConfig.duration")  # before the onsets it bounds
        for name in _RANGE_FIELDS:
            low = MIN_FAULT_FREE_START if name == "onset" else 0.0
            _check_range(name, getattr(self, name), low, open_low=name != "onset")
        for location in LOCATIONS:
            name = f"{location}_magnitude"
            largest = min(
                magnitude_limit(f"{location}.{c}", "step") / FAULT_SCALES[f"{location}.{c}"]
                for c in CHANNELS[location]
                if f"{location}.{c}" in FAULT_SCALES
            )
            if getattr(self, name)[1] > largest:
                raise ValueError(
                    f"SamplerConfig.{name} is in multiples of FAULT_SCALES and must stay <= "
                    f"{largest:g} (faults.MAGNITUDE_LIMITS), got {getattr(self, name)!r}"
                )
        if self.gain_magnitude[1] >= 1.0:
            raise ValueError(
                f"SamplerConfig.gain_magnitude must stay below 1 (a gain of -100 % or less flips "
                f"or kills the signal), got {self.gain_magnitude!r}"
            )
        if self.duty_cycle[1] > 1.0:
            raise ValueError(
                f"SamplerConfig.duty_cycle must lie in (0, 1], got {self.duty_cycle!r}"
            )
        if self.onset[1] >= self.duration:  # its low end is checked with the other ranges
            raise ValueError(
                f"SamplerConfig.onset must satisfy {MIN_FAULT_FREE_START} <= low <= high < "
                f"duration ({self.duration} s), got {self.onset!r}"
            )
        if not isinstance(self.random_paths, bool):
            raise ValueError(
                f"SamplerConfig.random_paths must be true or false, got {self.random_paths!r}"
            )
        counts = self.n_waypoints if isinstance(self.n_waypoints, tuple) else ()
        integers = all(
            isinstance(v, numbers.Integral) and not isinstance(v, bool | np.bool_) for v in counts
        )
        top = SAMPLER_LIMITS["n_waypoints"]
        if len(counts) != 2 or not integers or not 1 <= counts[0] <= counts[1] <= top:
            raise ValueError(
                f"SamplerConfig.n_waypoints must be integers (low, high) with "
                f"1 <= low <= high <= {top}, got {self.n_waypoints!r}"
            )

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> SamplerConfig:
        """Build from a TOML table or dict (lists become tuples); unknown keys are refused."""
        unknown = sorted(set(mapping) - set(SAMPLER_FIELDS))
        if unknown:
            raise ValueError(
                f"unknown SamplerConfig keys {unknown}; allowed: {', '.join(SAMPLER_FIELDS)}"
            )
        return cls(**mapping)

    @property
    def fault_modes(self) -> tuple[str, ...]:
        """The ``location.channel`` modes faults are drawn from."""
        if self.channels:
            return self.channels
        return tuple(f"{loc}.{ch}" for loc in self.locations for ch in CHANNELS[loc])

    def profiles_for(self, mode: str) -> tuple[str, ...]:
        """The profiles drawn for a ``location.channel`` mode."""
        return tuple(p for p in self.profiles if p in _applicable_profiles(mode))

    @staticmethod
    def _check_choices(name: str, values: tuple, allowed, allow_empty: bool = False) -> None:
        if not isinstance(values, tuple) or not all(isinstance(v, str) for v in values):
            raise ValueError(
                f"SamplerConfig.{name} must be a list of names from: {', '.join(allowed)}; "
                f"got {values!r}"
            )
        bad = [v for v in values if v not in allowed]
        if bad or len(set(values)) != len(values) or (not values and not allow_empty):
            raise ValueError(
                f"SamplerConfig.{name} must be distinct entries of: {', '.join(allowed)}; "
                f"got {values!r}" + ("" if allow_empty else " (at least one)")
            )


SAMPLER_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(SamplerConfig))


def _applicable_profiles(mode: str) -> tuple[str, ...]:
    location = mode.split(".", 1)[0]
    excluded = VALUE_FAULT_EXCLUSIONS.get(mode, ())
    return tuple(p for p in PROFILES_BY_LOCATION[location] if p not in excluded)


def _check_number(
    name: str,
    value: Any,
    low: float,
    high: float,
    open_low: bool = False,
    open_high: bool = False,
) -> None:
    ok = is_finite_number(value)
    ok = ok and (value > low if open_low else value >= low)
    ok = ok and (value < high if open_high else value <= high)
    if not ok:
        interval = f"{'(' if open_low else '['}{low}, {high}{')' if open_high else ']'}"
        raise ValueError(
            f"SamplerConfig.{name} must be a finite number in {interval}, got {value!r}"
        )


def _check_range(name: str, value: Any, low: float = 0.0, open_low: bool = True) -> None:
    ok = isinstance(value, tuple) and len(value) == 2 and all(is_finite_number(v) for v in value)
    if not ok or not (low < value[0] if open_low else low <= value[0]) or value[0] > value[1]:
        raise ValueError(
            f"SamplerConfig.{name} must be a range (low, high) of finite numbers with "
            f"{low:g} {'<' if open_low else '<='} low <= high, got {value!r}"
        )


def _child_seeds(root: np.random.SeedSequence, n: int) -> list[np.random.SeedSequence]:
    """``root.spawn(n)`` without advancing ``root``'s spawn counter (same root, same seeds)."""
    return [
        np.random.SeedSequence(
            root.entropy, spawn_key=(*root.spawn_key, i), pool_size=root.pool_size
        )
        for i in range(n)
    ]


class ScenarioSampler:
    """Draws :class:`Scenario` objects from a :class:`SamplerConfig`, one per seed.

    ``sample(seed)`` takes an int or a ``numpy.random.SeedSequence``; the same seed gives the same
    scenario.  Faults, noise, mismatch, disturbance and path each draw from their own child of the
    seed, so changing one part of the config leaves the others' draws alone.
    """

    def __init__(self, config: SamplerConfig | None = None) -> None:
        self.config = config or SamplerConfig()
        modes = self.config.fault_modes
        covered = {MERGED_MODES.get(mode, mode) for mode in modes}
        self._classes = tuple(c for c in FAULT_CLASSES if c in covered)
        self._modes_by_class = {
            c: tuple(m for m in modes if MERGED_MODES.get(m, m) == c) for c in self._classes
        }
        self._noise = SensorNoise.realistic().scaled(self.config.noise_level)

    @property
    def fault_classes(self) -> tuple[str, ...]:
        """The fault classes this sampler can draw (besides ``no_fault``)."""
        return self._classes

    def sample(self, seed: int | np.random.SeedSequence) -> Scenario:
        """The scenario of ``seed``."""
        if isinstance(seed, np.random.SeedSequence):
            root = seed
        elif isinstance(seed, int | np.integer) and not isinstance(seed, bool) and seed >= 0:
            root = np.random.SeedSequence(int(seed))
        else:
            raise ValueError(f"seed must be a non-negative int or a SeedSequence, got {seed!r}")
        fault_rng, noise_rng, mismatch_rng, disturbance_rng, path_rng = (
            np.random.default_rng(child) for child in _child_seeds(root, 5)
        )
        config = self.config
        return Scenario(
            faults=self._faults(fault_rng),
            duration=config.duration,
            seed=int(noise_rng.integers(2**63 - 1)),
            noise=self._noise,
            parameter_mismatch={
                name: float(mismatch_rng.uniform(-config.mismatch_level, config.mismatch_level))
                for name in config.mismatch_parameters
            }
            if config.mismatch_level > 0.0
            else {},
            disturbance=self._disturbance(disturbance_rng),
            waypoints=self._waypoints(path_rng) if config.random_paths else DEFAULT_PATH,
        )

    def _faults(self, rng: np.random.Generator) -> tuple[Fault, ...]:
        config = self.config
        if rng.random() < config.no_fault_probability:
            return ()
        fault_class = self._classes[rng.integers(len(self._classes))]
        modes = self._modes_by_class[fault_class]
        mode = modes[rng.integers(len(modes))]
        location, channel = mode.split(".", 1)
        profiles = config.profiles_for(mode)
        profile = profiles[rng.integers(len(profiles))]
        onset = float(rng.uniform(*config.onset))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if profile == "stuck":
            magnitude = 0.0
        elif profile == "gain":
            magnitude = sign * _log_uniform(rng, config.gain_magnitude)
        else:
            span = getattr(config, f"{location}_magnitude")
            magnitude = sign * FAULT_SCALES[mode] * _log_uniform(rng, span)
        extra: dict[str, float] = {}
        if profile == "ramp":
            extra["ramp_time"] = float(rng.uniform(*config.ramp_time))
        elif profile == "intermittent":
            extra["period"] = float(rng.uniform(*config.intermittent_period))
            extra["duty_cycle"] = float(rng.uniform(*config.duty_cycle))
        return (Fault(location, channel, magnitude, onset=onset, profile=profile, **extra),)

    def _disturbance(self, rng: np.random.Generator) -> Disturbance:
        config = self.config
        if config.disturbance_level == 0.0 or rng.random() >= config.disturbance_probability:
            return _NO_DISTURBANCE
        level = config.disturbance_level
        pull = level * rng.random()
        direction = rng.uniform(-math.pi, math.pi)
        return Disturbance(
            world_force=(pull * math.cos(direction), pull * math.sin(direction)),
            body_force_x=-0.5 * level * rng.random(),
            yaw_moment=0.05 * level * rng.uniform(-1.0, 1.0),
            variation=0.5 * rng.random(),
            variation_period=float(rng.uniform(5.0, 30.0)),
        )

    def _waypoints(self, rng: np.random.Generator) -> tuple[tuple[float, float], ...]:
        config = self.config
        low, high = config.n_waypoints
        max_turn = math.radians(config.max_turn_deg)
        x = y = heading = 0.0
        waypoints = []
        for _ in range(int(rng.integers(low, high + 1))):
            heading += rng.uniform(-max_turn, max_turn)
            length = rng.uniform(*config.segment_length)
            x += length * math.cos(heading)
            y += length * math.sin(heading)
            waypoints.append((float(x), float(y)))
        return tuple(waypoints)


_NO_DISTURBANCE = Disturbance()


def _log_uniform(rng: np.random.Generator, span: tuple[float, float]) -> float:
    return float(math.exp(rng.uniform(math.log(span[0]), math.log(span[1]))))
