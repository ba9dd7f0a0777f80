"""Scenario: everything that makes one episode what it is (faults, noise, mismatch, path, seed)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .disturbances import Disturbance
from .faults import Fault
from .guidance import DEFAULT_PATH, ControllerConfig
from .noise import SensorNoise
from .parameters import RoverParameters


@dataclass(frozen=True)
class Scenario:
    """One episode's conditions.  The defaults are the paper's: exact model, no noise, no load.

    ``parameter_mismatch`` maps :class:`RoverParameters` field names to relative changes of the
    *true* rover against the nominal model the estimators use (``{"mass": 0.1}``: 10 % heavier).
    ``start_pose`` is (x [m], y [m], yaw [rad]).  ``seed`` drives every random draw of the
    episode (noise, biases) through ``numpy.random.SeedSequence``.
    """

    faults: tuple[Fault, ...] = ()
    duration: float = 30.0
    seed: int = 0
    noise: SensorNoise = field(default_factory=SensorNoise)
    parameter_mismatch: dict[str, float] = field(default_factory=dict)
    disturbance: Disturbance = field(default_factory=Disturbance)
    waypoints: tuple[tuple[float, float], ...] = DEFAULT_PATH
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    parameters: RoverParameters = field(default_factory=RoverParameters)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "faults", tuple(self.faults))
        if not all(isinstance(f, Fault) for f in self.faults):
            raise ValueError("Scenario.faults must be a sequence of Fault objects")
        if not math.isfinite(self.duration) or self.duration <= 0.0:
            raise ValueError(f"Scenario.duration must be > 0 s, got {self.duration!r}")
        for fault in self.faults:
            if fault.onset >= self.duration:
                raise ValueError(
                    f"Fault.onset {fault.onset} s of {fault.name} is past the end of the run "
                    f"({self.duration} s); allowed: 0 <= onset < duration"
                )
        if not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ValueError(f"Scenario.seed must be a non-negative integer, got {self.seed!r}")
        waypoints = np.asarray(self.waypoints, dtype=float)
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
        self.true_parameters  # validates the names

    @property
    def true_parameters(self) -> RoverParameters:
        """The faulted rover's own parameters (nominal ones with the mismatch applied)."""
        return self.parameters.scaled(self.parameter_mismatch)
