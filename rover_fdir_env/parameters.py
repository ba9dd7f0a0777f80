"""Physical parameters of the Lynxmotion 4WD3 rover model (paper eqs 9-22).

The values are the University of Glasgow group's published set (the table below gives each
source); the compiled kernels read them as one float64 vector, in the field order of
:class:`RoverParameters`, through the index constants at the bottom of this module.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields

import numpy as np

from .plumbing import is_finite_number

__all__ = ["RoverParameters", "PARAMETER_NAMES", "N_PARAMETERS"]


@dataclass(frozen=True)
class RoverParameters:
    """Rover and motor parameters (SI units).

    ======================  ===========  ==========  ===========  ================================
    field                   symbol       value       unit         source
    ======================  ===========  ==========  ===========  ================================
    mass                    m            2.148       kg           Glasgow code (Worrall 2008)
    inertia_xx              Ixx          0.0140      kg m^2       Glasgow code
    inertia_yy              Iyy          0.0252      kg m^2       Glasgow code
    inertia_zz              Izz          0.0334      kg m^2       Glasgow code
    gravity                 g            9.81        m/s^2        Earth lab (Mars: 3.71)
    wheel_radius            Rw           0.0635      m            Glasgow code
    wheel_moment_arm        rw           0.1245      m            Glasgow code (half track)
    area_x                  Ax           0.0316      m^2          Glasgow code
    area_y                  Ay           0.0448      m^2          Glasgow code
    drag_coefficient        Cd           0.89        -            Glasgow code
    air_density             rho          1.29        kg/m^3       Earth lab (Mars: 0.020)
    friction_surge          sigma_v,x    0.22        s/m          Glasgow code
    friction_sway           sigma_v,y    1.0         s/m          Glasgow code
    friction_heave          sigma_v,z    0.30        s/m          Glasgow code
    friction_roll           sigma_w,x    0.35        s/rad        Glasgow code
    friction_pitch          sigma_w,y    0.44        s/rad        Glasgow code
    friction_yaw            sigma_w,z    0.18        s/rad        Glasgow code
    resistance              R            4.0         ohm          Glasgow code
    inductance              L            0.1         H            Glasgow code
    back_emf_constant       Ke           0.35        V s/rad      Glasgow code
    torque_constant         Kt           0.35        N m/A        Glasgow code
    motor_inertia           Jm           0.005       kg m^2       Glasgow code (motor + wheel)
    viscous_friction        b            0.008       N m s/rad    Glasgow code
    base_friction           xi           0.002       N m s/rad    Glasgow code (times speed, eq 17)
    efficiency_slope        alpha        -0.133      1/A          Glasgow code (eq 18)
    efficiency_offset       gamma        0.6         -            Glasgow code (eq 18)
    voltage_limit           Vmax         12.0        V            chosen (supply limit)
    ======================  ===========  ==========  ===========  ================================

    Efficiency ``eta = alpha * i + gamma`` uses the signed current (eq 18 and the group's code), so
    reverse torque is slightly stronger than forward torque.  Every field but ``efficiency_slope``
    must be finite and positive.
    """

    mass: float = 2.148
    inertia_xx: float = 0.0140
    inertia_yy: float = 0.0252
    inertia_zz: float = 0.0334
    gravity: float = 9.81
    wheel_radius: float = 0.0635
    wheel_moment_arm: float = 0.1245
    area_x: float = 0.0316
    area_y: float = 0.0448
    drag_coefficient: float = 0.89
    air_density: float = 1.29
    friction_surge: float = 0.22
    friction_sway: float = 1.0
    friction_heave: float = 0.30
    friction_roll: float = 0.35
    friction_pitch: float = 0.44
    friction_yaw: float = 0.18
    resistance: float = 4.0
    inductance: float = 0.1
    back_emf_constant: float = 0.35
    torque_constant: float = 0.35
    motor_inertia: float = 0.005
    viscous_friction: float = 0.008
    base_friction: float = 0.002
    efficiency_slope: float = -0.133
    efficiency_offset: float = 0.6
    voltage_limit: float = 12.0

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if not is_finite_number(value):
                raise ValueError(
                    f"RoverParameters.{field.name} must be a finite number, got {value!r}"
                )
            if field.name != "efficiency_slope" and value <= 0.0:
                raise ValueError(f"RoverParameters.{field.name} must be positive, got {value!r}")

    @classmethod
    def mars(cls, **overrides: float) -> RoverParameters:
        """The same rover under Mars gravity (3.71 m/s^2) and atmosphere (0.020 kg/m^3)."""
        return cls(**{"gravity": 3.71, "air_density": 0.020, **overrides})

    def replace(self, **changes: float) -> RoverParameters:
        """A copy with some fields changed (validated like the constructor)."""
        return dataclasses.replace(self, **changes)

    def to_vector(self) -> np.ndarray:
        """The parameters as the float64 vector the compiled kernels read."""
        return np.array([getattr(self, name) for name in PARAMETER_NAMES], dtype=np.float64)

    @classmethod
    def from_vector(cls, vector: np.ndarray) -> RoverParameters:
        """Inverse of :meth:`to_vector`."""
        return cls(
            **{name: float(value) for name, value in zip(PARAMETER_NAMES, vector, strict=True)}
        )

    def scaled(self, relative_change: dict[str, float]) -> RoverParameters:
        """A copy with each named field multiplied by ``1 + relative_change[name]``."""
        unknown = sorted(set(relative_change) - set(PARAMETER_NAMES))
        if unknown:
            raise ValueError(
                f"mismatch names unknown parameters {unknown}; "
                f"allowed: {', '.join(PARAMETER_NAMES)}"
            )
        return self.replace(
            **{
                name: getattr(self, name) * (1.0 + change)
                for name, change in relative_change.items()
            }
        )


PARAMETER_NAMES: tuple[str, ...] = tuple(field.name for field in fields(RoverParameters))
N_PARAMETERS = len(PARAMETER_NAMES)

# Index of each parameter in RoverParameters.to_vector(); the kernels use these names.
(
    MASS,
    INERTIA_XX,
    INERTIA_YY,
    INERTIA_ZZ,
    GRAVITY,
    WHEEL_RADIUS,
    WHEEL_MOMENT_ARM,
    AREA_X,
    AREA_Y,
    DRAG_COEFFICIENT,
    AIR_DENSITY,
    FRICTION_SURGE,
    FRICTION_SWAY,
    FRICTION_HEAVE,
    FRICTION_ROLL,
    FRICTION_PITCH,
    FRICTION_YAW,
    RESISTANCE,
    INDUCTANCE,
    BACK_EMF_CONSTANT,
    TORQUE_CONSTANT,
    MOTOR_INERTIA,
    VISCOUS_FRICTION,
    BASE_FRICTION,
    EFFICIENCY_SLOPE,
    EFFICIENCY_OFFSET,
    VOLTAGE_LIMIT,
) = range(N_PARAMETERS)
