"""Shared fixtures for the physics and residual-suite tests.

The helpers here are references, not the code under test: they wrap the library's right-hand
side for ``scipy.integrate.solve_ivp`` and compute the closed-form steady state of a motor from
the published equations (``shared/spec/model.md``).
"""

from __future__ import annotations

import numpy as np
import pytest

from rover_fdir_env import model
from rover_fdir_env.parameters import RoverParameters

DT = 0.01


@pytest.fixture(scope="session")
def nominal() -> RoverParameters:
    return RoverParameters()


@pytest.fixture(scope="session")
def pvec(nominal: RoverParameters) -> np.ndarray:
    return nominal.to_vector()


@pytest.fixture(scope="session")
def rhs(pvec: np.ndarray):
    """``f(t, x, voltages)`` for solve_ivp: ``model.state_derivative`` for one rover."""

    def f(t: float, x: np.ndarray, voltages) -> np.ndarray:
        return model.state_derivative(x[None, :], np.asarray(voltages, float)[None, :], pvec)[0]

    return f


@pytest.fixture(scope="session")
def motor_steady():
    """Closed-form steady state of one unloaded motor at ``voltage``: (speed, current, torque)."""

    def steady(p: RoverParameters, voltage: float) -> tuple[float, float, float]:
        damping = p.viscous_friction + p.base_friction
        speed = (
            p.torque_constant
            * voltage
            / (p.resistance * damping + p.torque_constant * p.back_emf_constant)
        )
        current = damping * speed / p.torque_constant
        torque = p.torque_constant * current * (p.efficiency_slope * current + p.efficiency_offset)
        return speed, current, torque

    return steady
