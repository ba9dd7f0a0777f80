"""rover-fdir: fault detection and isolation for a skid-steer planetary rover.

The rover model, its closed loop, faults, and a residual suite of forward and Genisa inverse
simulation (Ireland et al., ESA GNC 2017), wrapped for Gymnasium and for learned isolation.
"""

from . import envs  # registers RoverFDIR-v0 with gymnasium
from .disturbances import Disturbance
from .fault_classes import FAULT_CLASSES
from .faults import Fault
from .guidance import ControllerConfig
from .invsim import ENCODER_MODULE, IMU_MODULE, InvSimModule, NewtonSettings
from .jit import get_num_threads, num_threads, set_num_threads
from .noise import SensorNoise
from .noise_adaptation import NominalNoise
from .nominal_fit import FitChange
from .parameters import RoverParameters
from .residuals import ResidualSuite, SuiteConfig
from .scenarios import SamplerConfig, Scenario, ScenarioSampler
from .simulation import Run, simulate, simulate_batch, simulate_means

__version__ = "0.2.0"

__all__ = [
    "ENCODER_MODULE",
    "FAULT_CLASSES",
    "IMU_MODULE",
    "ControllerConfig",
    "Disturbance",
    "Fault",
    "FitChange",
    "InvSimModule",
    "NewtonSettings",
    "NominalNoise",
    "ResidualSuite",
    "RoverParameters",
    "Run",
    "SamplerConfig",
    "Scenario",
    "ScenarioSampler",
    "SensorNoise",
    "SuiteConfig",
    "envs",
    "get_num_threads",
    "num_threads",
    "set_num_threads",
    "simulate",
    "simulate_batch",
    "simulate_means",
]
