"""rover-fdir: fault detection and isolation for a skid-steer planetary rover.

The rover model, its closed loop, faults, and a residual suite of forward and Genisa inverse
simulation (Ireland et al., ESA GNC 2017), wrapped for Gymnasium and for learned isolation.
"""

from .disturbances import Disturbance
from .faults import Fault
from .guidance import ControllerConfig
from .invsim import ENCODER_MODULE, IMU_MODULE, InvSimModule, NewtonSettings
from .noise import SensorNoise
from .parameters import RoverParameters
from .residuals import ResidualSuite, SuiteConfig
from .scenarios import Scenario
from .simulation import Run, simulate, simulate_batch

__version__ = "0.1.0"

__all__ = [
    "ENCODER_MODULE",
    "IMU_MODULE",
    "ControllerConfig",
    "Disturbance",
    "Fault",
    "InvSimModule",
    "NewtonSettings",
    "ResidualSuite",
    "RoverParameters",
    "Run",
    "Scenario",
    "SensorNoise",
    "SuiteConfig",
    "simulate",
    "simulate_batch",
]
