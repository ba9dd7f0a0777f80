"""The residual suite (paper Fig. 12): forward model and InvSim modules side by side.

Estimators: ``measured`` (the rover's own signals), ``forward`` (the nominal model driven by the
measured inputs) and one estimator per :class:`~rover_fdir_env.invsim.InvSimModule`
(``invsim_imu``, ``invsim_encoder`` by default).  Each estimator carries a *variable vector* per
step: outputs (16), inputs (2), process torques (4) and model states (20).  A residual is the
difference of one variable between two estimators, named
``<group>.<variable>:<estimate>-<reference>``:

* ``output.<channel>:measured-forward`` (eq 3) and ``output.<channel>:<module>-measured``;
* ``input.<voltage>:<module>-measured`` (eq 6);
* ``process.<torque>:<module>-forward`` (eq 8);
* ``state.<state>:<module>-forward`` for the states no sensor reads (surge and sway velocity,
  motor currents);
* between every pair of modules, their inputs, process variables and those states.

Comparisons that are identically zero (the forward model's input is the measured one) or mere
sums of others (module-minus-forward outputs) are left out.

Timing: one suite step consumes ``(u_k, y_{k+1}, dy/dt_{k+1})`` and produces the residual row of
time ``t_{k+1}``: outputs, states and torques at ``t_{k+1}``, inputs held over ``[t_k, t_{k+1})``.

Measured derivatives: ``derivatives="exact"`` takes the rates the true system provides (the
noise-free paper cases); ``"filter"`` estimates value and rate of every channel causally with a
critically damped second-order state-variable filter, ``w^2 / (s + w)^2`` and
``w^2 s / (s + w)^2`` with ``w = filter_bandwidth`` (40 rad/s: group delay ``2 / w`` = 50 ms),
discretised exactly for a zero-order-held input; InvSim then matches filtered quantities.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from numba import prange

from .integrators import RK4_SCRATCH_ROWS, rk4_step_row
from .invsim import (
    ENCODER_MODULE,
    IMU_MODULE,
    N_DIAGNOSTICS,
    N_GENISA_WORK_ROWS,
    N_MODULE_FIELDS,
    InvSimModule,
    NewtonSettings,
    genisa_step_row,
    measured_quantities_row,
)
from .jit import kernel, threads_for
from .model import (
    INPUT_NAMES,
    N_MOTORS,
    N_OUTPUTS,
    N_STATES,
    OUTPUT_NAMES,
    PROCESS_NAMES,
    STATE_NAMES,
    process_torques_row,
    sensor_outputs_row,
)
from .parameters import RoverParameters

MEASURED, FORWARD = 0, 1
FIRST_INPUT_VARIABLE = N_OUTPUTS
FIRST_PROCESS_VARIABLE = FIRST_INPUT_VARIABLE + len(INPUT_NAMES)
FIRST_STATE_VARIABLE = FIRST_PROCESS_VARIABLE + len(PROCESS_NAMES)
N_VARIABLES = FIRST_STATE_VARIABLE + N_STATES
VARIABLE_NAMES = OUTPUT_NAMES + INPUT_NAMES + PROCESS_NAMES + STATE_NAMES
UNMEASURED_STATES = (
    "surge_velocity",
    "sway_velocity",
    "motor_current_1",
    "motor_current_2",
    "motor_current_3",
    "motor_current_4",
)
DERIVATIVE_SOURCES = ("exact", "filter")


@dataclass(frozen=True)
class SuiteConfig:
    """What the residual suite runs: its modules, nominal model, Newton and derivative settings."""

    modules: tuple[InvSimModule, ...] = (IMU_MODULE, ENCODER_MODULE)
    parameters: RoverParameters = field(default_factory=RoverParameters)
    newton: NewtonSettings = field(default_factory=NewtonSettings)
    derivatives: str = "exact"
    filter_bandwidth: float = 40.0  # rad/s
    dt: float = 0.01  # s

    def __post_init__(self) -> None:
        object.__setattr__(self, "modules", tuple(self.modules))
        names = [m.name for m in self.modules]
        if len(set(names)) != len(names):
            raise ValueError(f"SuiteConfig.modules must have distinct names, got {names}")
        if self.derivatives not in DERIVATIVE_SOURCES:
            raise ValueError(
                f"SuiteConfig.derivatives must be one of {', '.join(DERIVATIVE_SOURCES)}; "
                f"got {self.derivatives!r}"
            )
        for name in ("filter_bandwidth", "dt"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"SuiteConfig.{name} must be positive, got {value!r}")

    @property
    def estimator_names(self) -> tuple[str, ...]:
        """``measured``, ``forward`` and the modules, in the kernel's order."""
        return ("measured", "forward") + tuple(m.name for m in self.modules)


def residual_table(config: SuiteConfig) -> tuple[tuple[str, ...], np.ndarray]:
    """Residual names and the ``(R, 3)`` table (estimate, reference, variable) the kernel reads."""
    estimators = config.estimator_names
    modules = range(2, len(estimators))
    rows: list[tuple[str, int, int, int]] = []

    def add(group: str, variable: str, estimate: int, reference: int) -> None:
        name = f"{group}.{variable}:{estimators[estimate]}-{estimators[reference]}"
        rows.append((name, estimate, reference, VARIABLE_NAMES.index(variable)))

    for channel in OUTPUT_NAMES:
        add("output", channel, MEASURED, FORWARD)
    for module in modules:
        for channel in OUTPUT_NAMES:
            add("output", channel, module, MEASURED)
    for module in modules:
        for voltage in INPUT_NAMES:
            add("input", voltage, module, MEASURED)
    for module in modules:
        for torque in PROCESS_NAMES:
            add("process", torque, module, FORWARD)
    for module in modules:
        for state in UNMEASURED_STATES:
            add("state", state, module, FORWARD)
    for first, second in itertools.combinations(modules, 2):
        for voltage in INPUT_NAMES:
            add("input", voltage, first, second)
        for torque in PROCESS_NAMES:
            add("process", torque, first, second)
        for state in UNMEASURED_STATES:
            add("state", state, first, second)
    names = tuple(r[0] for r in rows)
    table = np.array([r[1:] for r in rows], dtype=np.int64)
    return names, table


def derivative_filter_matrices(bandwidth: float, dt: float) -> np.ndarray:
    """Exact zero-order-hold discretisation of the state-variable filter, flattened ``[Ad, Bd]``."""
    a = np.array([[0.0, 1.0], [-(bandwidth**2), -2.0 * bandwidth]])
    b = np.array([[0.0], [bandwidth**2]])
    augmented = np.zeros((3, 3))
    augmented[:2, :2] = a * dt
    augmented[:2, 2:] = b * dt
    discrete = scipy.linalg.expm(augmented)
    return np.concatenate([discrete[:2, :2].ravel(), discrete[:2, 2]])


@kernel
def _fill_model_variables(state, side_voltage, parameters, zeros4, zeros6, values) -> None:
    sensor_outputs_row(state, zeros4, zeros4, zeros6, parameters, values[:N_OUTPUTS])
    values[FIRST_INPUT_VARIABLE] = side_voltage[0]
    values[FIRST_INPUT_VARIABLE + 1] = side_voltage[1]
    process_torques_row(
        state, zeros4, zeros4, parameters, values[FIRST_PROCESS_VARIABLE:FIRST_STATE_VARIABLE]
    )
    values[FIRST_STATE_VARIABLE:] = state


@kernel(parallel=True)
def advance_suite(
    inputs,
    outputs,
    rates,
    forward_states,
    module_states,
    module_voltages,
    module_voltage_steps,
    module_jacobians,
    filter_states,
    parameters,
    modules,
    settings,
    filter_matrices,
    use_filter,
    dt,
    table,
    residuals_out,
    diagnostics_out,
    estimates_out,
):
    """Run the suite over ``K = inputs.shape[1]`` steps for every env, updating states in place.

    ``estimates_out`` is ``(N, K, estimators, 42)`` to record every estimator's variables, or
    ``(N, 0, ...)`` not to.
    """
    n_steps = inputs.shape[1]
    n_modules = modules.shape[0]
    record = estimates_out.shape[1] > 0
    for env in prange(inputs.shape[0]):
        # Thread-local copies: views into the shared batch arrays would make both cores bump the
        # same reference count at every step.
        env_parameters = parameters[env].copy()
        module_table = modules.copy()
        env_settings = settings.copy()
        residual_table = table.copy()
        forward_state = forward_states[env].copy()
        states = module_states[env].copy()
        voltages = module_voltages[env].copy()
        voltage_steps = module_voltage_steps[env].copy()
        jacobians = module_jacobians[env].copy()
        filter_state = filter_states[env].copy()
        scratch = np.empty((RK4_SCRATCH_ROWS, N_STATES))
        work = np.empty((N_GENISA_WORK_ROWS, N_STATES))
        next_state = np.empty(N_STATES)
        values = np.full((2 + n_modules, N_VARIABLES), np.nan)
        zeros4 = np.zeros(N_MOTORS)
        zeros6 = np.zeros(6)
        side_voltage = np.empty(2)
        measured = np.empty(N_OUTPUTS)
        measured_rate = np.empty(N_OUTPUTS)
        target = np.empty(2)
        guess = np.empty(2)
        previous = np.empty(2)
        filtered_value = np.empty(N_OUTPUTS)
        filtered_rate = np.empty(N_OUTPUTS)
        for step in range(n_steps):
            side_voltage[0] = inputs[env, step, 0]
            side_voltage[1] = inputs[env, step, 1]
            for channel in range(N_OUTPUTS):
                measured[channel] = outputs[env, step, channel]
                measured_rate[channel] = rates[env, step, channel]
            values[MEASURED, :N_OUTPUTS] = measured
            values[MEASURED, FIRST_INPUT_VARIABLE] = side_voltage[0]
            values[MEASURED, FIRST_INPUT_VARIABLE + 1] = side_voltage[1]
            # Forward model driven by the measured inputs.
            rk4_step_row(
                forward_state,
                side_voltage,
                zeros4,
                zeros4,
                zeros6,
                env_parameters,
                dt,
                scratch,
                next_state,
            )
            forward_state[:] = next_state
            _fill_model_variables(
                forward_state, side_voltage, env_parameters, zeros4, zeros6, values[FORWARD]
            )
            # Measured driving quantities: exact rates, or the causal derivative filter.
            if use_filter:
                for channel in range(N_OUTPUTS):
                    value = filter_state[channel, 0]
                    rate = filter_state[channel, 1]
                    filter_state[channel, 0] = (
                        filter_matrices[0] * value
                        + filter_matrices[1] * rate
                        + filter_matrices[4] * measured[channel]
                    )
                    filter_state[channel, 1] = (
                        filter_matrices[2] * value
                        + filter_matrices[3] * rate
                        + filter_matrices[5] * measured[channel]
                    )
                    filtered_value[channel] = filter_state[channel, 0]
                    filtered_rate[channel] = filter_state[channel, 1]
            # Each InvSim module: Genisa from its own accepted state.
            for module in range(n_modules):
                row = module_table[module]
                if use_filter:
                    measured_quantities_row(row, filtered_value, filtered_rate, target)
                else:
                    measured_quantities_row(row, measured, measured_rate, target)
                # Initial guess: the last solution carried on by its last change.
                voltage = voltages[module]
                voltage_step = voltage_steps[module]
                guess[0] = voltage[0] + voltage_step[0]
                guess[1] = voltage[1] + voltage_step[1]
                previous[0] = voltage[0]
                previous[1] = voltage[1]
                iterations, converged, mismatch = genisa_step_row(
                    states[module],
                    guess,
                    target,
                    row,
                    env_parameters,
                    env_settings,
                    dt,
                    work,
                    jacobians[module],
                    next_state,
                    voltage,
                )
                voltage_step[0] = voltage[0] - previous[0]
                voltage_step[1] = voltage[1] - previous[1]
                states[module] = next_state
                diagnostics_out[env, step, module, 0] = iterations
                diagnostics_out[env, step, module, 1] = 1.0 if converged else 0.0
                diagnostics_out[env, step, module, 2] = mismatch
                _fill_model_variables(
                    next_state, voltage, env_parameters, zeros4, zeros6, values[2 + module]
                )
            for row in range(residual_table.shape[0]):
                estimate, reference, variable = (
                    residual_table[row, 0],
                    residual_table[row, 1],
                    residual_table[row, 2],
                )
                residuals_out[env, step, row] = (
                    values[estimate, variable] - values[reference, variable]
                )
            if record:
                for estimator in range(2 + n_modules):
                    for variable in range(N_VARIABLES):
                        estimates_out[env, step, estimator, variable] = values[estimator, variable]
        forward_states[env] = forward_state
        module_states[env] = states
        module_voltages[env] = voltages
        module_voltage_steps[env] = voltage_steps
        module_jacobians[env] = jacobians
        filter_states[env] = filter_state


@dataclass
class SuiteOutput:
    """What :meth:`ResidualSuite.advance` returns; arrays are ``(N, K, ...)``."""

    residuals: np.ndarray  # (N, K, R)
    diagnostics: np.ndarray  # (N, K, modules, 3): iterations, converged, mismatch
    estimates: np.ndarray | None  # (N, K, estimators, 42) when recorded


class ResidualSuite:
    """Causal residual generator for ``n_envs`` rovers, one step (or a chunk of steps) at a time.

    >>> suite = ResidualSuite()
    >>> suite.reset(initial_state, initial_output)          # doctest: +SKIP
    >>> residual_vector = suite.step(u_k, y_next, dy_next)  # doctest: +SKIP
    """

    def __init__(self, config: SuiteConfig | None = None, n_envs: int = 1) -> None:
        self.config = config or SuiteConfig()
        if int(n_envs) != n_envs or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        self.n_envs = int(n_envs)
        self.names, self._table = residual_table(self.config)
        self.estimator_names = self.config.estimator_names
        self.module_names = tuple(m.name for m in self.config.modules)
        self._modules = np.array(
            [m.to_vector() for m in self.config.modules], dtype=np.float64
        ).reshape(len(self.config.modules), N_MODULE_FIELDS)
        self._settings = self.config.newton.to_vector()
        self._filter = derivative_filter_matrices(self.config.filter_bandwidth, self.config.dt)
        n, m = self.n_envs, len(self.config.modules)
        self.parameters = np.tile(self.config.parameters.to_vector(), (n, 1))
        self.forward_states = np.zeros((n, N_STATES))
        self.module_states = np.zeros((n, m, N_STATES))
        self.module_voltages = np.zeros((n, m, 2))
        self.module_voltage_steps = np.zeros((n, m, 2))
        self.module_jacobians = np.full((n, m, 2, 2), np.nan)  # NaN: compute at the next step
        self.filter_states = np.zeros((n, N_OUTPUTS, 2))
        self.last_diagnostics = np.zeros((n, m, N_DIAGNOSTICS))
        self._is_reset = False

    @property
    def n_residuals(self) -> int:
        """Length of the residual vector."""
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of a residual in the vector."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"no residual named {name!r}; see ResidualSuite.names") from None

    def reset(
        self,
        initial_states: np.ndarray,
        initial_outputs: np.ndarray,
        parameters: np.ndarray | None = None,
    ) -> None:
        """Start every estimator at the known initial state ``(N, 20)`` (the rover at rest).

        ``initial_outputs`` ``(N, 16)`` seeds the derivative filter; ``parameters`` optionally
        gives each env its own nominal model row.
        """
        self.reset_envs(np.arange(self.n_envs), initial_states, initial_outputs, parameters)

    def reset_envs(
        self,
        envs: np.ndarray,
        initial_states: np.ndarray,
        initial_outputs: np.ndarray,
        parameters: np.ndarray | None = None,
    ) -> None:
        """Restart the estimators of ``envs`` only (as :meth:`reset`, arrays ``(len(envs), ...)``).

        The other envs carry on; a vector env uses this to autoreset one episode.
        """
        envs = np.asarray(envs, dtype=np.int64).reshape(-1)
        n = len(envs)
        initial_states = np.broadcast_to(np.asarray(initial_states, np.float64), (n, N_STATES))
        initial_outputs = np.broadcast_to(np.asarray(initial_outputs, np.float64), (n, N_OUTPUTS))
        if parameters is not None:
            self.parameters[envs] = np.broadcast_to(parameters, (n, self.parameters.shape[1]))
        self.forward_states[envs] = initial_states
        self.module_states[envs] = initial_states[:, None, :]
        self.module_voltages[envs] = 0.0
        self.module_voltage_steps[envs] = 0.0
        self.module_jacobians[envs] = np.nan
        self.filter_states[envs, :, 0] = initial_outputs
        self.filter_states[envs, :, 1] = 0.0
        self.last_diagnostics[envs] = 0.0
        self._is_reset = True

    def advance(
        self,
        inputs: np.ndarray,
        outputs: np.ndarray,
        rates: np.ndarray | None = None,
        record_estimates: bool = False,
    ) -> SuiteOutput:
        """Consume ``K`` steps: inputs ``(N, K, 2)``, outputs and rates ``(N, K, 16)``."""
        if not self._is_reset:
            raise RuntimeError("call ResidualSuite.reset() before stepping it")
        inputs = np.ascontiguousarray(inputs, dtype=np.float64)
        outputs = np.ascontiguousarray(outputs, dtype=np.float64)
        n, k = inputs.shape[:2]
        if inputs.shape != (self.n_envs, k, 2) or outputs.shape != (self.n_envs, k, N_OUTPUTS):
            raise ValueError(
                f"inputs must be ({self.n_envs}, K, 2) and outputs "
                f"({self.n_envs}, K, {N_OUTPUTS}); "
                f"got {inputs.shape} and {outputs.shape}"
            )
        use_filter = self.config.derivatives == "filter"
        if rates is None:
            if not use_filter:
                raise ValueError(
                    "derivatives='exact' needs measured rates; pass rates= or use 'filter'"
                )
            rates = np.zeros_like(outputs)
        rates = np.ascontiguousarray(rates, dtype=np.float64)
        n_estimators = len(self.estimator_names)
        residuals = np.empty((n, k, self.n_residuals))
        diagnostics = np.empty((n, k, len(self.module_names), N_DIAGNOSTICS))
        estimates = np.empty((n, k if record_estimates else 0, n_estimators, N_VARIABLES))
        with threads_for(self.n_envs):
            advance_suite(
                inputs,
                outputs,
                rates,
                self.forward_states,
                self.module_states,
                self.module_voltages,
                self.module_voltage_steps,
                self.module_jacobians,
                self.filter_states,
                self.parameters,
                self._modules,
                self._settings,
                self._filter,
                use_filter,
                self.config.dt,
                self._table,
                residuals,
                diagnostics,
                estimates,
            )
        if k:
            self.last_diagnostics[:] = diagnostics[:, -1]
        return SuiteOutput(residuals, diagnostics, estimates if record_estimates else None)

    def step(
        self,
        measured_input: np.ndarray,
        measured_output: np.ndarray,
        measured_rate: np.ndarray | None = None,
    ) -> np.ndarray:
        """One step of measurements in, that step's residual vector out (``(R,)``, or ``(N, R)``).

        The input is the voltage held over the step, the output (and rate) its end.  The step's
        InvSim diagnostics are in :attr:`last_diagnostics`.
        """
        single = np.ndim(measured_input) == 1
        shape_in = (self.n_envs, 1, 2)
        shape_out = (self.n_envs, 1, N_OUTPUTS)
        rate = None if measured_rate is None else np.reshape(measured_rate, shape_out)
        result = self.advance(
            np.reshape(measured_input, shape_in), np.reshape(measured_output, shape_out), rate
        )
        residuals = result.residuals[:, 0]
        return residuals[0] if single and self.n_envs == 1 else residuals
