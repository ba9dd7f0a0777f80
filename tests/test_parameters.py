"""RoverParameters: the kernels' vector layout, validation and the Mars variant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rover_fdir_env import model, parameters
from rover_fdir_env.parameters import N_PARAMETERS, PARAMETER_NAMES, RoverParameters

# The Glasgow set as tabulated in shared/spec/model.md (the independent reference).
SPEC_VALUES = {
    "mass": 2.148,
    "inertia_xx": 0.0140,
    "inertia_yy": 0.0252,
    "inertia_zz": 0.0334,
    "gravity": 9.81,
    "wheel_radius": 0.0635,
    "wheel_moment_arm": 0.1245,
    "area_x": 0.0316,
    "area_y": 0.0448,
    "drag_coefficient": 0.89,
    "air_density": 1.29,
    "friction_surge": 0.22,
    "friction_sway": 1.0,
    "friction_heave": 0.30,
    "friction_roll": 0.35,
    "friction_pitch": 0.44,
    "friction_yaw": 0.18,
    "resistance": 4.0,
    "inductance": 0.1,
    "back_emf_constant": 0.35,
    "torque_constant": 0.35,
    "motor_inertia": 0.005,
    "viscous_friction": 0.008,
    "base_friction": 0.002,
    "efficiency_slope": -0.133,
    "efficiency_offset": 0.6,
    "voltage_limit": 12.0,
}


def test_field_order_matches_index_constants():
    names = [f.name for f in dataclasses.fields(RoverParameters)]
    assert tuple(names) == PARAMETER_NAMES
    assert N_PARAMETERS == len(names) == 27
    vector = RoverParameters().to_vector()
    assert vector.shape == (N_PARAMETERS,) and vector.dtype == np.float64
    for index, name in enumerate(names):
        # Each index constant is the field name in capitals and points at that field.
        assert getattr(parameters, name.upper()) == index, name
        assert vector[index] == getattr(RoverParameters(), name)
    # The constants the model module imports are the same objects.
    assert model.MASS == parameters.MASS and model.TORQUE_CONSTANT == parameters.TORQUE_CONSTANT


def test_index_constants_are_distinct_and_dense():
    indices = sorted(getattr(parameters, name.upper()) for name in PARAMETER_NAMES)
    assert indices == list(range(N_PARAMETERS))


def test_defaults_are_the_published_set():
    p = RoverParameters()
    assert set(SPEC_VALUES) == set(PARAMETER_NAMES)
    for name, value in SPEC_VALUES.items():
        assert getattr(p, name) == value, name


def test_vector_round_trip():
    p = RoverParameters(mass=3.0, efficiency_slope=-0.2)
    assert RoverParameters.from_vector(p.to_vector()) == p
    with pytest.raises(ValueError):  # wrong length
        RoverParameters.from_vector(p.to_vector()[:-1])


@pytest.mark.parametrize(
    ("name", "bad"),
    [
        ("mass", 0.0),
        ("mass", -2.148),
        ("inductance", float("nan")),
        ("resistance", float("inf")),
        ("wheel_radius", -1e-9),
        ("voltage_limit", 0.0),
        ("efficiency_slope", float("nan")),
        ("efficiency_offset", -0.6),
        ("gravity", "9.81"),
    ],
)
def test_bad_parameter_raises_naming_field(name, bad):
    with pytest.raises(ValueError, match=rf"RoverParameters\.{name}\b"):
        RoverParameters(**{name: bad})


def test_every_positive_field_rejects_zero_and_nan():
    for name in PARAMETER_NAMES:
        with pytest.raises(ValueError, match=rf"\.{name}\b"):
            RoverParameters(**{name: float("nan")})
        if name != "efficiency_slope":
            with pytest.raises(ValueError, match=rf"\.{name}\b"):
                RoverParameters(**{name: 0.0})


def test_efficiency_slope_may_be_negative_or_positive():
    assert RoverParameters(efficiency_slope=-0.5).efficiency_slope == -0.5
    assert RoverParameters(efficiency_slope=0.1).efficiency_slope == 0.1


def test_replace_and_scaled_validate():
    p = RoverParameters()
    with pytest.raises(ValueError, match="mass"):
        p.replace(mass=-1.0)
    heavier = p.scaled({"mass": 0.1, "resistance": -0.5})
    assert heavier.mass == pytest.approx(2.148 * 1.1) and heavier.resistance == pytest.approx(2.0)
    with pytest.raises(ValueError, match="unknown parameters.*'wheels'"):
        p.scaled({"wheels": 0.1})
    with pytest.raises(ValueError, match="RoverParameters.mass"):
        p.scaled({"mass": -1.0})  # 1 + (-1) = 0


def test_mars_variant():
    earth, mars = RoverParameters(), RoverParameters.mars()
    assert mars.gravity == 3.71 and mars.air_density == 0.020
    for name in PARAMETER_NAMES:
        if name not in ("gravity", "air_density"):
            assert getattr(mars, name) == getattr(earth, name), name
    assert RoverParameters.mars(mass=3.0).mass == 3.0
    assert RoverParameters.mars(gravity=3.7).gravity == 3.7  # overrides win
    # The variant reaches the kernels: the accelerometer at rest reads -g of Mars.
    at_rest = model.sensor_outputs(np.zeros((1, model.N_STATES)), mars.to_vector())[0]
    assert at_rest[model.ACCEL + 2] == pytest.approx(-3.71, abs=1e-15)
    # Lower gravity means lower ground friction: surge time constant 1/(g sigma_x).
    assert 1.0 / (mars.gravity * mars.friction_surge) > 1.0 / (earth.gravity * earth.friction_surge)


def test_parameters_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        RoverParameters().mass = 1.0  # type: ignore[misc]
    assert math.isfinite(RoverParameters().mass)
