"""The residual suite (paper Fig. 12): forward model, InvSim modules and model-free redundancy.

Estimators: ``measured`` (the rover's own signals), ``forward`` (the nominal model driven by the
measured inputs), one estimator per :class:`~rover_fdir_env.invsim.InvSimModule` (``invsim_imu``,
``invsim_encoder`` by default) and ``redundant`` (each sensor estimated from *other* sensors
without the dynamic model; below).  Each estimator carries a *variable vector* per step: outputs
(16), inputs (2), process torques (4) and model states (20).  A residual is the difference of one
variable between two estimators, named ``<group>.<variable>:<estimate>-<reference>``:

* ``output.<channel>:measured-forward`` (eq 3) and ``output.<channel>:<module>-measured``;
* ``input.<voltage>:<module>-measured`` (eq 6);
* ``process.<torque>:<module>-forward`` (eq 8);
* ``state.<state>:<module>-forward`` for the states no sensor reads (surge and sway velocity,
  motor currents);
* between every pair of modules, their inputs, process variables and those states;
* ``output.<channel>:measured-redundant`` for the channels of
  :data:`~rover_fdir_env.redundancy.REDUNDANT_CHANNELS` (appended after the model-based ones, so
  the paper's residuals keep their positions);
* ``noise.<channel>:measured-early`` for the channels of
  :data:`~rover_fdir_env.sensor_noise_level.NOISE_CHANNELS` when ``SuiteConfig.noise_levels``
  is on (last): the sensor's running noise level against its level early in the episode, which a
  frozen sensor loses (:mod:`~rover_fdir_env.sensor_noise_level`).

Comparisons that are identically zero (the forward model's input is the measured one) or mere
sums of others (module-minus-forward outputs) are left out.

The ``redundant`` estimator (:mod:`~rover_fdir_env.redundancy`) uses no model parameter, so
neither mismatch nor an external load moves it.  Noisy runs get the robust options of
:meth:`SuiteConfig.for_measurements`: motor identification, like-with-like comparisons and no
open-loop pose residuals.

Timing: one suite step consumes ``(u_k, y_{k+1}, dy/dt_{k+1})`` and produces the residual row of
time ``t_{k+1}``: outputs, states and torques at ``t_{k+1}``, inputs held over ``[t_k, t_{k+1})``.

Measured derivatives: ``derivatives="exact"`` takes the rates the true system provides (the
noise-free paper cases); ``"filter"`` estimates value and rate of every channel causally with a
critically damped second-order state-variable filter, ``w^2 / (s + w)^2`` and
``w^2 s / (s + w)^2`` with ``w = filter_bandwidth`` (40 rad/s: group delay ``2 / w`` = 50 ms),
discretised exactly for a zero-order-held input; InvSim then matches filtered quantities.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from . import identification, nominal_fit, redundancy, sensor_noise_level
from .filters import second_order_step_row, state_variable_filter
from .identification import apply_coefficients_row, identification_step_row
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
from .jit import for_each_env, forced_inline_kernel, gather_pieces, inline_kernel, kernel
from .model import (
    CURRENT,
    INPUT_NAMES,
    LEVEL_STATES,
    N_MOTORS,
    N_OUTPUTS,
    N_STATES,
    OUTPUT_NAMES,
    PLANE_LOCKED_OUTPUTS,
    PROCESS_NAMES,
    SIDE_TWIN,
    SPEED,
    STATE_NAMES,
    body_force_moment,
    outputs_from_force_row,
    process_torques_row,
    rigid_body_derivative_row,
)
from .parameters import RoverParameters
from .plumbing import is_finite_number
from .redundancy import redundant_estimates_row
from .sensor_noise_level import noise_levels_row
from .timing import KERNEL_STEP, steps_in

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
_UNITS_BY_PREFIX = (
    ("position", "m"),
    ("roll", "rad"),
    ("pitch", "rad"),
    ("yaw_rate", "rad/s"),
    ("yaw", "rad"),
    ("accel", "m/s^2"),
    ("gyro", "rad/s"),
    ("encoder", "rad/s"),
    ("voltage", "V"),
    ("torque", "N m"),
    ("motor_current", "A"),
    ("motor_speed", "rad/s"),
    ("roll_rate", "rad/s"),
    ("pitch_rate", "rad/s"),
    ("surge_velocity", "m/s"),
    ("sway_velocity", "m/s"),
    ("heave_velocity", "m/s"),
)


def variable_unit(variable: str) -> str:
    """SI unit of an output, input, process variable or state (``"m/s^2"`` for ``accel_x``)."""
    for prefix, unit in sorted(_UNITS_BY_PREFIX, key=lambda pair: -len(pair[0])):
        if variable.startswith(prefix):
            return unit
    raise ValueError(f"{variable!r} is not a variable of the suite; see VARIABLE_NAMES")


def residual_unit(name: str) -> str:
    """SI unit of a residual, from its name ``group.variable:estimate-reference`` (``"1"`` for a
    noise level, which is relative to the sensor's own)."""
    group, variable, _, _ = parse_residual_name(name)
    return "1" if group == "noise" else variable_unit(variable)


DERIVATIVE_SOURCES = ("exact", "filter")
FILTERED_MEASUREMENTS = ("measured_derivative_filtered", "measured_redundancy_filtered")
NOISE_LEVELS = ("measured_noise_level", "early_noise_level")  # relative: the early one is 1
N_FILTERED = N_OUTPUTS + len(INPUT_NAMES)  # derivative filter: every output and both voltages


@dataclass(frozen=True)
class SuiteConfig:
    """What the residual suite runs: its modules, nominal model, filters and robustness options.

    The paper's suite is the default: exact derivatives, nothing identified, InvSim compared with
    the raw measurement.  :meth:`for_measurements` picks the settings for real sensors.

    * ``derivatives``: ``"exact"`` (rates from the true system, the paper cases) or ``"filter"``
      (the causal derivative filter of bandwidth ``filter_bandwidth`` [rad/s]).
    * ``compare_filtered``: InvSim outputs and voltages are compared with the measurement passed
      through the same derivative filter as the signals that drove InvSim (like with like); off,
      with the raw measurement, which InvSim trails by the filter's 50 ms (a spike at every turn).
      Needs ``derivatives="filter"``.
    * ``identify_motors``: learn the motors' voltage-to-speed coefficients from the first
      ``identification_time`` [s] of each episode and run every estimator on them
      (:mod:`~rover_fdir_env.identification`).
    * ``open_loop_pose``: compare the pose (``position_x``, ``position_y``, ``yaw``) of the
      estimators that integrate it open loop (the forward model, and every InvSim module without
      motion-capture velocity feedback, i.e. no accelerometer channel with a feedback gain) with
      the measurement.  Their nominal drift grows without bound under mismatch (metres over an
      episode) and buries every pose fault, so the robust suite leaves them out; the
      ``redundant`` estimator's pose residuals take their place.
    * ``open_loop_yaw_rate``: compare ``gyro_z`` of the same open-loop estimators with the
      measurement.  Their yaw rate follows the nominal yaw friction and inertia, which the
      motor identification cannot see, so under +-5 % mismatch its 2-s window spread is 6.2x
      (forward model) and 4.0x (encoder InvSim) its noise-only value even after the nominal
      fit, the only two residuals of the robust suite beyond 3x; a ``gyro_z`` fault still shows
      in the IMU module's voltages and torques and in the ``redundant`` estimator's yaw rate.
      But they carry much of what isolates a torque fault, so the robust suite keeps them.
      Measured (2026-12-24, without them): every residual within 3x, 0.074 of 2,048 faults
      buried against 0.073 with them (``benchmarks/residual_robustness.py``), but on the quick
      benchmark the analytic scheme isolated 4 of 76 torque faults instead of 17 and the GRU 26
      instead of 36 (isolation accuracy analytic 0.820 -> 0.800, features 0.877 -> 0.874, GRU
      0.815 -> 0.784, ensemble 0.896 -> 0.887).
    * ``redundancy_bandwidth`` [rad/s]: the order-3 filter of the ``redundant`` estimator and of
      the identification.
    * ``noise_levels``: add the ``noise.<channel>:measured-early`` residuals, each sensor's noise
      level now against early in the episode (:mod:`~rover_fdir_env.sensor_noise_level`): a
      stuck sensor loses its noise, whatever value it froze at.  Only noisy sensors have a level.
    * ``newton.input_bound``: InvSim's voltage bound.
    * ``fit_nominal``: every model-based residual has its nominal behaviour fitted per run on the
      operating point (speed, turn, their rates, heading) from data at least ``fit_delay`` [s]
      old, in ``fit_block`` [s] block means from ``identification_time`` on, until the first
      block that deviates from the fit (a fault, a new load); it reports what the fit does not
      explain (:mod:`~rover_fdir_env.nominal_fit`: why the delay and the change test keep a
      fault at its size, what is still learnt as normal, and the zeros until the fit is ready).
      Needs ``derivatives="filter"``.

    Defaults for noisy runs (:meth:`for_measurements`): the filter, like with like, motor
    identification, no open-loop pose, InvSim bounded to the supply, the sensor noise levels and
    the nominal fit.
    """

    modules: tuple[InvSimModule, ...] = (IMU_MODULE, ENCODER_MODULE)
    parameters: RoverParameters = field(default_factory=RoverParameters)
    newton: NewtonSettings = field(default_factory=NewtonSettings)
    derivatives: str = "exact"
    filter_bandwidth: float = 40.0  # rad/s
    compare_filtered: bool = False
    identify_motors: bool = False
    identification_time: float = 1.0  # s
    open_loop_pose: bool = True
    open_loop_yaw_rate: bool = True
    redundancy_bandwidth: float = 10.0  # rad/s
    noise_levels: bool = False
    fit_nominal: bool = False
    fit_delay: float = 2.5  # s
    fit_block: float = 0.5  # s
    dt: float = KERNEL_STEP  # s

    def __post_init__(self) -> None:
        object.__setattr__(self, "modules", tuple(self.modules))
        for name in (
            "compare_filtered",
            "identify_motors",
            "open_loop_pose",
            "open_loop_yaw_rate",
            "noise_levels",
            "fit_nominal",
        ):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(
                    f"SuiteConfig.{name} must be True or False, got {getattr(self, name)!r}"
                )
        names = [m.name for m in self.modules]
        if len(set(names)) != len(names):
            raise ValueError(f"SuiteConfig.modules must have distinct names, got {names}")
        if self.derivatives not in DERIVATIVE_SOURCES:
            raise ValueError(
                f"SuiteConfig.derivatives must be one of {', '.join(DERIVATIVE_SOURCES)}; "
                f"got {self.derivatives!r}"
            )
        for name in ("filter_bandwidth", "redundancy_bandwidth", "fit_delay", "fit_block", "dt"):
            value = getattr(self, name)
            if not is_finite_number(value) or value <= 0.0:
                raise ValueError(f"SuiteConfig.{name} must be a positive number, got {value!r}")
        for name in ("identification_time", "fit_block"):  # the suite counts them in steps
            steps_in(getattr(self, name), self.dt, f"SuiteConfig.{name}")
        if self.compare_filtered and self.derivatives != "filter":
            raise ValueError("SuiteConfig.compare_filtered needs derivatives='filter'")
        if self.fit_nominal and self.derivatives != "filter":
            raise ValueError("SuiteConfig.fit_nominal needs derivatives='filter'")

    @classmethod
    def for_measurements(
        cls, noisy: bool, parameters: RoverParameters | None = None
    ) -> SuiteConfig:
        """The one rule for the suite a run needs: the paper's when sensors are exact, else robust.

        Exact sensors: exact derivatives, the paper's suite unchanged.  Noisy sensors: the
        derivative filter, like-with-like comparisons, motor identification, no open-loop pose
        comparisons, InvSim bounded to the supply limit, the sensor noise levels and the nominal
        fit, the settings the robust-residuals measurements (``benchmarks/residual_robustness.py``)
        and the benchmark's figures were made with.  The noise levels are on since 0.2.0: they
        bury fewer faults (no stuck sensor) and raise the analytic scheme's isolation accuracy a
        little on every seed tried (:mod:`~rover_fdir_env.sensor_noise_level` has the figures).
        """
        parameters = parameters or RoverParameters()
        if not noisy:
            return cls(parameters=parameters)
        return cls(
            parameters=parameters,
            derivatives="filter",
            compare_filtered=True,
            identify_motors=True,
            open_loop_pose=False,
            newton=replace(NewtonSettings(), input_bound=parameters.voltage_limit),
            noise_levels=True,
            fit_nominal=True,
        )

    @property
    def estimator_names(self) -> tuple[str, ...]:
        """``measured``, ``forward``, the modules and ``redundant``, in the kernel's order."""
        return ("measured", "forward") + tuple(m.name for m in self.modules) + ("redundant",)

    @property
    def record_names(self) -> tuple[str, ...]:
        """The rows a recorded run holds: the estimators, then the measurement through each
        filter (the references that residual names call ``measured`` when they compare like with
        like, see :func:`residual_table`), then the noise levels (running and early) when
        ``noise_levels``."""
        return (
            self.estimator_names
            + FILTERED_MEASUREMENTS
            + (NOISE_LEVELS if self.noise_levels else ())
        )


def residual_table(config: SuiteConfig) -> tuple[tuple[str, ...], np.ndarray]:
    """Residual names and the ``(R, 3)`` table (estimate, reference, variable) the kernel reads.

    Rows index :attr:`SuiteConfig.record_names`.  Past the named estimators come the measurement
    through the derivative filter (InvSim's reference when ``compare_filtered``) and through the
    redundancy filter (the ``redundant`` estimator's), both called ``measured`` in a residual's
    name, then the noise levels, the running one (``measured``) and the early one (``early``).
    """
    n_modules = len(config.modules)
    modules = range(2, 2 + n_modules)
    redundant = 2 + n_modules
    derivative_filtered, redundancy_filtered = redundant + 1, redundant + 2
    running_noise, early_noise = redundant + 3, redundant + 4
    module_reference = derivative_filtered if config.compare_filtered else MEASURED
    rows: list[tuple[str, int, int, int]] = []
    names = config.estimator_names + ("measured",) * 3 + ("early",)  # as residual names say

    def add(group: str, variable: str, estimate: int, reference: int) -> None:
        name = f"{group}.{variable}:{names[estimate]}-{names[reference]}"
        rows.append((name, estimate, reference, VARIABLE_NAMES.index(variable)))

    open_loop_left_out = set()
    if not config.open_loop_pose:
        open_loop_left_out |= {"position_x", "position_y", "yaw"}
    if not config.open_loop_yaw_rate:
        open_loop_left_out.add("gyro_z")
    kept = tuple(c for c in OUTPUT_NAMES if c not in open_loop_left_out)
    for channel in kept:
        add("output", channel, MEASURED, FORWARD)
    for module, spec in zip(modules, config.modules, strict=True):
        for channel in OUTPUT_NAMES if spec.has_velocity_feedback else kept:
            add("output", channel, module, module_reference)
    for module in modules:
        for voltage in INPUT_NAMES:
            add("input", voltage, module, module_reference)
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
    for channel in redundancy.REDUNDANT_CHANNELS:
        filtered = channel in redundancy.FILTERED_CHANNELS
        add("output", channel, redundancy_filtered if filtered else MEASURED, redundant)
    for channel in sensor_noise_level.NOISE_CHANNELS if config.noise_levels else ():
        add("noise", channel, running_noise, early_noise)
    names = tuple(r[0] for r in rows)
    table = np.array([r[1:] for r in rows], dtype=np.int64)
    return names, table


def fit_columns(table: np.ndarray, n_modules: int, fit_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """The nominal fit's column of each of the first ``fit_rows`` rows of ``table``, and which
    rows gather their column's data: ``(columns, gathers)``, both ``(fit_rows,)``.

    Rows the models make equal by construction share a column, so the fit gathers, learns and
    scores each such residual once and the twins read the same fit (in the noisy default suite
    18 of the 78 regressed rows, 2.2 kB of fit state per env):

    * a motor's variable between two models (the forward model, the InvSim modules) equals its
      side twin's (:data:`~rover_fdir_env.model.SIDE_TWIN`): each model drives a side's motors with
      one voltage and the same parameters, from the same state (:meth:`ResidualSuite.reset_envs`
      refuses a start that gives them different ones);
    * a plane-locked output (:data:`~rover_fdir_env.model.PLANE_LOCKED_OUTPUTS`) of any InvSim
      module against one reference equals the first module's: every module starts from the same
      level state (:meth:`ResidualSuite.reset_envs` refuses a tilted one), from which the model
      holds those outputs whatever drives it.

    The raw residuals of such rows are bit-identical (``tests/test_nominal_fit.py`` checks it on
    noisy, loaded and faulty runs with the fit off), so sharing changes no fitted value.
    """
    models = range(FORWARD, 2 + n_modules)
    columns = np.empty(fit_rows, dtype=np.int64)
    gathers = np.zeros(fit_rows, dtype=np.bool_)
    keys: dict[tuple[int, int, int], int] = {}
    for row in range(fit_rows):
        estimate, reference, variable = (int(i) for i in table[row])
        name = VARIABLE_NAMES[variable]
        motor = _motor_of(name)
        if estimate in models and reference in models and motor is not None:
            variable = VARIABLE_NAMES.index(name[:-1] + str(min(motor, SIDE_TWIN[motor]) + 1))
        elif estimate > FORWARD and reference not in models and name in PLANE_LOCKED_OUTPUTS:
            estimate = FORWARD + 1  # the first module
        key = (estimate, reference, variable)
        if key not in keys:
            keys[key] = len(keys)
            gathers[row] = True
        columns[row] = keys[key]
    return columns, gathers


def _motor_of(variable: str) -> int | None:
    """The 0-based motor of a per-motor variable (``torque_2`` -> 1), None for the others."""
    head, _, number = variable.rpartition("_")
    per_motor = head in ("torque", "motor_current", "motor_speed", "encoder")
    return int(number) - 1 if per_motor and number.isdigit() else None


def value_runs(table: np.ndarray, fit_rows: int, fit_columns: np.ndarray) -> np.ndarray:
    """The residual table as the kernel reads it: runs of consecutive residuals whose entries
    in the ``values`` scratch ``(records, 42)``, read flat, are consecutive too, and so are the
    columns of the nominal fit of those regressed; ``(runs, 5)`` unsigned: the first estimate's
    entry, the first reference's, the first residual, how many, the first fit column (0 where
    not regressed).  No run crosses ``fit_rows``, so a run is all regressed on the operating
    point or none.

    The loop over the ``(R, 3)`` table itself was 8 % of the closed loop's env-step (perf,
    2026-12-24): per residual it loaded three indices, did the stride arithmetic and numba's
    wraparound test for signed indices.  In runs the loops vectorise, the fit's too (each
    residual still subtracts its coefficients' terms in order); the paper suite's 94 residuals
    are 19 runs, the robust suite's 94 are 38.
    """
    flat = table[:, :2] * N_VARIABLES + table[:, 2:3]
    columns = [int(c) for c in fit_columns[:fit_rows]] + [0] * (len(table) - fit_rows)
    runs: list[list[int]] = []
    for row, (estimate, reference) in enumerate(flat.tolist()):
        last = runs[-1] if runs else None
        if (
            last is not None
            and row != fit_rows
            and estimate == last[0] + last[3]
            and reference == last[1] + last[3]
            and (row > fit_rows or columns[row] == last[4] + last[3])
        ):
            last[3] += 1
        else:
            runs.append([estimate, reference, row, 1, columns[row]])
    return np.array(runs, dtype=np.uint64).reshape(len(runs), 5)


@functools.lru_cache(maxsize=16)
def _cached_residual_table(config: SuiteConfig) -> tuple[tuple[str, ...], np.ndarray]:
    """:func:`residual_table` once per config: a suite is built for every batch and episode."""
    return residual_table(config)


@functools.lru_cache(maxsize=16)
def _cached_fit_layout(config: SuiteConfig) -> tuple[int, np.ndarray, np.ndarray]:
    """``(fit_rows, columns, gathers)`` of a config's nominal fit (:func:`fit_columns`), once per
    config: the model-based residuals come first in :func:`residual_table`, the model-free ones
    (the redundant estimator's and the noise levels) after them."""
    _, table = _cached_residual_table(config)
    record_names = config.record_names
    model_free = [
        record_names.index(name)
        for name in ("redundant", *NOISE_LEVELS[1:])
        if name in record_names
    ]  # the references of model-free residuals
    is_model_based = ~np.isin(table[:, 1], model_free)
    if is_model_based[np.argmin(is_model_based) :].any():
        raise AssertionError("residual_table must list the model-based residuals first")
    fit_rows = int(is_model_based.sum()) if config.fit_nominal else 0
    return (fit_rows, *fit_columns(table, len(config.modules), fit_rows))


def parse_residual_name(name: str) -> tuple[str, str, str, str]:
    """``group.variable:estimate-reference`` -> ``(group, variable, estimate, reference)``."""
    try:
        head, pair = name.split(":")
        group, variable = head.split(".", 1)
        estimate, reference = pair.split("-")
    except ValueError:
        raise ValueError(
            f"residual name {name!r} is not 'group.variable:estimate-reference'"
        ) from None
    return group, variable, estimate, reference


def derivative_filter_matrices(bandwidth: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of the order-2 derivative filter (value and rate), ZOH-discretised."""
    return state_variable_filter(2, bandwidth, dt)


@forced_inline_kernel
def _fill_model_variables(
    state, side_voltage, parameters, zeros4, zeros6, values, body_rate_out
) -> None:
    """A nominal model's variables at ``state`` into its ``values`` row, and the body entries
    of its rate there (the first :data:`~rover_fdir_env.model.CURRENT`) into ``body_rate_out``,
    which the model's next step starts from: the body force is then computed once a state."""
    forces = body_force_moment(state, zeros4, zeros4, zeros6, parameters)
    outputs_from_force_row(state, forces, parameters, values[:N_OUTPUTS])
    rigid_body_derivative_row(state, forces, parameters, body_rate_out)
    values[FIRST_INPUT_VARIABLE] = side_voltage[0]
    values[FIRST_INPUT_VARIABLE + 1] = side_voltage[1]
    process_torques_row(
        state, zeros4, zeros4, parameters, values[FIRST_PROCESS_VARIABLE:FIRST_STATE_VARIABLE]
    )
    for index in range(N_STATES):
        values[FIRST_STATE_VARIABLE + index] = state[index]


@inline_kernel
def _load_body_rate(body_rate, slope_out) -> float:
    """``body_rate`` (a model's, :func:`_fill_model_variables`) into the body entries of the
    first RK4 slope ``slope_out``: 1.0, or 0.0 where it is not known (NaN after a reset or a
    change of parameters), the ``body_slope_known`` flag of
    :func:`~rover_fdir_env.integrators.rk4_step_row`."""
    if math.isnan(body_rate[0]):
        return 0.0
    for index in range(CURRENT):
        slope_out[index] = body_rate[index]
    return 1.0


@kernel
def advance_suite(
    first_env,
    stop_env,
    workspace,
    values,
    inputs,
    outputs,
    rates,
    forward_states,
    module_states,
    body_rates,
    module_voltages,
    module_voltage_steps,
    module_jacobians,
    filter_states,
    redundancy_states,
    noise_level_states,
    identified,
    identification_covariances,
    identification_filters,
    fit_pending,
    fit_normal,
    fit_cross,
    fit_records,
    steps_taken,
    parameters,
    modules,
    settings,
    derivative_transition,
    derivative_input_gain,
    redundancy_transition,
    redundancy_input_gain,
    redundancy_gains,
    noise_decay,
    noise_reference_steps,
    use_filter,
    identification_steps,
    fit_start_steps,
    fit_block_steps,
    fit_rows,
    fit_columns,
    fit_gathers,
    dt,
    value_runs,
    residuals_out,
    diagnostics_out,
    estimates_out,
):
    """Run the suites of envs ``first_env..stop_env`` over ``K = inputs.shape[1]`` steps each,
    one after another, updating their states in place.

    ``workspace`` ``(SUITE_WORK_ROWS, 20)`` and ``values`` ``(records, 42)`` are scratch
    (:func:`suite_scratch`), which the envs share: one of each per thread.  The loop over envs
    is in this kernel, with no compiled shell around it (see
    :func:`~rover_fdir_env.rover.advance_rovers`).  ``inputs`` and ``outputs`` may hold fewer
    envs than the batch, row ``e`` modulo their length read as env ``e``'s (the rovers'
    scratch, see :func:`~rover_fdir_env.simulation.advance_diagnosed`); ``diagnostics_out`` may
    hold the last step only (step ``k`` goes to row ``k`` modulo its length).  ``estimates_out``
    is ``(N, K, records, 42)`` to record every estimator's variables, the filtered measurements and
    the noise levels (:attr:`SuiteConfig.record_names`), or ``(N, 0, ...)`` not to.
    ``identification_steps`` is the number of steps from the episode's start that identify the
    motors (0: none); ``parameters`` rows get the identified values.  The first ``fit_rows``
    residuals are regressed on the operating point (0: none; :mod:`~rover_fdir_env.nominal_fit`),
    in blocks of ``fit_block_steps`` from step ``fit_start_steps`` on, row ``i`` in column
    ``fit_columns[i]`` of the fit, whose data the rows with ``fit_gathers`` gather
    (:func:`fit_columns`); the residuals are runs of entries of the flattened ``values`` minus
    as many others (:func:`value_runs`).  The noise levels
    (:mod:`~rover_fdir_env.sensor_noise_level`) forget with ``noise_decay`` (``dt`` over their
    time constant) and learn their early level over ``noise_reference_steps``;
    ``noise_level_states`` ``(N, 0, ...)`` turns them off.
    """
    for env in range(first_env, stop_env):
        n_steps = inputs.shape[1]
        signal_row = env % inputs.shape[0]
        n_modules = modules.shape[0]
        redundant = 2 + n_modules
        derivative_filtered = redundant + 1
        redundancy_filtered = redundant + 2
        running_noise, early_noise = redundant + 3, redundant + 4
        watch_noise = noise_level_states.shape[1] > 0
        record = estimates_out.shape[1] > 0
        block = n_steps // max(residuals_out.shape[1], 1)  # steps averaged into a residual row
        env_parameters = parameters[env]
        forward_state = forward_states[env]
        states = module_states[env]
        env_body_rates = body_rates[env]
        voltages = module_voltages[env]
        voltage_steps = module_voltage_steps[env]
        jacobians = module_jacobians[env]
        filter_state = filter_states[env]
        redundancy_state = redundancy_states[env]
        noise_state = noise_level_states[env]
        coefficients = identified[env]
        covariance = identification_covariances[env]
        identification_filter = identification_filters[env]
        pending = fit_pending[env]
        normal = fit_normal[env]
        cross = fit_cross[env]
        fit_record = fit_records[env]
        in_progress = pending.shape[0] - 1  # the running sum of the block in progress
        steps = steps_taken[env]
        scratch = workspace[:RK4_SCRATCH_ROWS]
        work = workspace[RK4_SCRATCH_ROWS:GENISA_WORK_END]
        next_state = workspace[NEXT_STATE]
        zeros4 = workspace[ZERO_ROW, :N_MOTORS]
        zeros6 = workspace[ZERO_ROW, N_MOTORS : N_MOTORS + 6]
        zeros4[:] = 0.0
        zeros6[:] = 0.0
        measured = workspace[MEASURED_ROW, :N_OUTPUTS]
        measured_rate = workspace[MEASURED_RATE_ROW, :N_OUTPUTS]
        filtered_value = workspace[FILTERED_VALUE_ROW, :N_OUTPUTS]
        filtered_rate = workspace[FILTERED_RATE_ROW, :N_OUTPUTS]
        side_voltage = workspace[SMALL_VECTORS_ROW, 0:2]
        target = workspace[SMALL_VECTORS_ROW, 2:4]
        guess = workspace[SMALL_VECTORS_ROW, 4:6]
        previous = workspace[SMALL_VECTORS_ROW, 6:8]
        identification_work = workspace[SMALL_VECTORS_ROW, 8 : 8 + identification.N_COEFFICIENTS]
        regressor = workspace[FIT_ROW, : nominal_fit.N_REGRESSORS]
        fit_weights = workspace[FIT_ROW, nominal_fit.N_REGRESSORS : 2 * nominal_fit.N_REGRESSORS]
        values[:, :] = np.nan
        flat_values = values.reshape(values.size)
        for step in range(n_steps):
            side_voltage[0] = inputs[signal_row, step, 0]
            side_voltage[1] = inputs[signal_row, step, 1]
            for channel in range(N_OUTPUTS):
                measured[channel] = outputs[signal_row, step, channel]
                values[MEASURED, channel] = measured[channel]
                if not use_filter:  # the filter estimates rates: then ``rates`` may be one row
                    measured_rate[channel] = rates[env, step, channel]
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
                _load_body_rate(env_body_rates[0], scratch[0]),
            )
            for index in range(N_STATES):
                forward_state[index] = next_state[index]
            _fill_model_variables(
                forward_state,
                side_voltage,
                env_parameters,
                zeros4,
                zeros6,
                values[FORWARD],
                env_body_rates[0],
            )
            # Model-free redundancy, and the identification it feeds.
            redundant_estimates_row(
                redundancy_state,
                redundancy_transition,
                redundancy_input_gain,
                redundancy_gains,
                measured,
                steps * dt,
                dt,
                values[redundant],
                values[redundancy_filtered],
            )
            if watch_noise:
                noise_levels_row(
                    noise_state,
                    measured,
                    steps,
                    noise_decay,
                    noise_reference_steps,
                    values[running_noise],
                    values[early_noise],
                )
            if steps < identification_steps:
                identification_step_row(
                    identification_filter,
                    redundancy_state,
                    side_voltage,
                    redundancy_transition,
                    redundancy_input_gain,
                    coefficients,
                    covariance,
                    identification_work,
                )
                if steps + 1 == identification_steps:
                    apply_coefficients_row(coefficients, env_parameters)
                    env_body_rates[:, 0] = np.nan  # computed under the parameters replaced
            steps += 1
            # Measured driving quantities: exact rates, or the causal derivative filter.
            if use_filter:
                for channel in range(N_FILTERED):
                    if channel < N_OUTPUTS:
                        sample = measured[channel]
                    else:
                        sample = side_voltage[channel - N_OUTPUTS]
                    second_order_step_row(
                        filter_state[channel],
                        derivative_transition,
                        derivative_input_gain,
                        sample,
                    )
                    values[derivative_filtered, channel] = filter_state[channel, 0]
                for channel in range(N_OUTPUTS):
                    filtered_value[channel] = filter_state[channel, 0]
                    filtered_rate[channel] = filter_state[channel, 1]
            # Each InvSim module: Genisa from its own accepted state.
            diagnostic_row = step % diagnostics_out.shape[1]
            for module in range(n_modules):
                row = modules[module]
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
                    settings,
                    dt,
                    work,
                    jacobians[module],
                    next_state,
                    voltage,
                    _load_body_rate(env_body_rates[1 + module], work[0]),
                )
                voltage_step[0] = voltage[0] - previous[0]
                voltage_step[1] = voltage[1] - previous[1]
                for index in range(N_STATES):
                    states[module, index] = next_state[index]
                diagnostics_out[env, diagnostic_row, module, 0] = iterations
                diagnostics_out[env, diagnostic_row, module, 1] = 1.0 if converged else 0.0
                diagnostics_out[env, diagnostic_row, module, 2] = mismatch
                _fill_model_variables(
                    next_state,
                    voltage,
                    env_parameters,
                    zeros4,
                    zeros6,
                    values[2 + module],
                    env_body_rates[1 + module],
                )
            # The nominal fit: this step's operating point joins the block in progress, and the
            # fit learnt so far (blocks older than the delay) gives each regressed residual's
            # nominal value.  A frozen fit (``fit_record[FROZEN]``) learns no more: its blocks
            # are not gathered.
            fitting = fit_rows > 0 and steps > fit_start_steps
            learning = fitting and fit_record[nominal_fit.FROZEN] == 0.0
            fit_ready = fitting and nominal_fit.blocks_learnt(normal) >= nominal_fit.MIN_FIT_BLOCKS
            if fitting:
                nominal_fit.operating_point_row(filtered_value, filtered_rate, regressor)
            if learning:
                for k in range(nominal_fit.N_REGRESSORS):
                    pending[in_progress, k] += regressor[k]
            if fit_ready:
                nominal_fit.fit_weights_row(normal, regressor, fit_weights)
            # Each output row is the mean of ``block`` steps (1: every step), summed in step order
            # and divided once, as numpy's mean over the steps would.
            out_row = step // block
            first = step % block == 0
            last = step % block == block - 1
            out = residuals_out[env, out_row]
            pending_residuals = pending[in_progress, nominal_fit.N_REGRESSORS :]
            for run in range(value_runs.shape[0]):
                estimate_start, reference_start = value_runs[run, 0], value_runs[run, 1]
                first_row, length = value_runs[run, 2], value_runs[run, 3]
                if first_row < fit_rows:  # regressed residuals, in consecutive fit columns
                    column_start = value_runs[run, 4]
                    if learning:
                        for j in range(length):
                            if fit_gathers[first_row + j]:
                                pending_residuals[column_start + j] += (
                                    flat_values[estimate_start + j]
                                    - flat_values[reference_start + j]
                                )
                    for j in range(length):
                        value = 0.0  # no nominal behaviour to compare with yet
                        if fit_ready:
                            value = (
                                flat_values[estimate_start + j] - flat_values[reference_start + j]
                            )
                            for k in range(nominal_fit.N_REGRESSORS):
                                value -= fit_weights[k] * cross[k, column_start + j]
                        if first:
                            out[first_row + j] = value
                        else:
                            out[first_row + j] += value
                elif first:  # contiguous on both sides: these loops vectorise
                    for j in range(length):
                        out[first_row + j] = (
                            flat_values[estimate_start + j] - flat_values[reference_start + j]
                        )
                else:
                    for j in range(length):
                        out[first_row + j] += (
                            flat_values[estimate_start + j] - flat_values[reference_start + j]
                        )
            if last and block > 1:
                for row in range(out.shape[0]):
                    out[row] /= block
            if learning and (steps - fit_start_steps) % fit_block_steps == 0:
                closed = (steps - fit_start_steps) // fit_block_steps - 1
                nominal_fit.close_block_row(
                    pending, normal, cross, fit_record, fit_weights, closed, fit_block_steps
                )
            if record:
                for estimator in range(values.shape[0]):
                    for variable in range(N_VARIABLES):
                        estimates_out[env, step, estimator, variable] = values[estimator, variable]
        steps_taken[env] = steps


# Rows of the suite's per-block workspace, each N_STATES wide.
GENISA_WORK_END = RK4_SCRATCH_ROWS + N_GENISA_WORK_ROWS
NEXT_STATE = GENISA_WORK_END
ZERO_ROW = NEXT_STATE + 1
MEASURED_ROW = ZERO_ROW + 1
MEASURED_RATE_ROW = MEASURED_ROW + 1
FILTERED_VALUE_ROW = MEASURED_RATE_ROW + 1
FILTERED_RATE_ROW = FILTERED_VALUE_ROW + 1
SMALL_VECTORS_ROW = FILTERED_RATE_ROW + 1  # voltage, target, guess, previous, RLS gain
FIT_ROW = SMALL_VECTORS_ROW + 1  # the nominal fit's regressors and weights
SUITE_WORK_ROWS = FIT_ROW + 1


def suite_scratch(n_records: int) -> tuple[np.ndarray, np.ndarray]:
    """The scratch :func:`advance_suite` takes after its envs: ``(workspace, values)``."""
    return np.empty((SUITE_WORK_ROWS, N_STATES)), np.empty((n_records, N_VARIABLES))


@dataclass
class SuiteOutput:
    """What :meth:`ResidualSuite.advance` returns; arrays are ``(N, K, ...)``, except the
    residuals' means of blocks of steps and the last step's diagnostics where
    :meth:`ResidualSuite.output_buffers` was asked for them."""

    residuals: np.ndarray  # (N, K / mean_block, R)
    diagnostics: np.ndarray  # (N, K or 1, modules, 3): iterations, converged, mismatch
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
        self.names, table = _cached_residual_table(self.config)  # rows index record_names
        self.table = table.copy()
        self.estimator_names = self.config.estimator_names
        self.record_names = self.config.record_names
        self.module_names = tuple(m.name for m in self.config.modules)
        self._modules = np.array(
            [m.to_vector() for m in self.config.modules], dtype=np.float64
        ).reshape(len(self.config.modules), N_MODULE_FIELDS)
        self._settings = self.config.newton.to_vector()
        self._derivative_filter = derivative_filter_matrices(
            self.config.filter_bandwidth, self.config.dt
        )
        self._redundancy_constants = redundancy.redundancy_constants(
            self.config.redundancy_bandwidth, self.config.dt
        )
        self._identification_steps = (
            steps_in(self.config.identification_time, self.config.dt)
            if self.config.identify_motors
            else 0
        )
        n, m = self.n_envs, len(self.config.modules)
        self.nominal_parameters = np.tile(self.config.parameters.to_vector(), (n, 1))
        self.parameters = self.nominal_parameters.copy()  # identified values replace nominal ones
        self.forward_states = np.zeros((n, N_STATES))
        self.module_states = np.zeros((n, m, N_STATES))
        # The body entries of each model's rate at its state (forward, then the modules'): their
        # next step starts from them (NaN: not known, computed then).
        self.body_rates = np.full((n, 1 + m, CURRENT), np.nan)
        self.module_voltages = np.zeros((n, m, 2))
        self.module_voltage_steps = np.zeros((n, m, 2))
        self.module_jacobians = np.full((n, m, 2, 2), np.nan)  # NaN: compute at the next step
        self.filter_states = np.zeros((n, N_FILTERED, 2))
        self.redundancy_states = np.zeros((n, redundancy.N_ROWS, 3))
        watched = len(sensor_noise_level.NOISE_CHANNELS) if self.config.noise_levels else 0
        self.noise_level_states = np.zeros((n, watched, sensor_noise_level.N_FIELDS))
        self._noise_constants = (
            self.config.dt / sensor_noise_level.NOISE_TIME_CONSTANT,
            steps_in(sensor_noise_level.REFERENCE_TIME, self.config.dt),
        )
        shape = (n, identification.N_COEFFICIENTS)
        self.identified_coefficients = np.zeros(shape)  # (a0, a1, a2) per env
        self.identification_covariances = np.zeros(shape + (identification.N_COEFFICIENTS,))
        self.identification_filters = np.zeros((n, identification.N_FILTER_ROWS, 3))
        # The nominal fit (a single unused slot when off): the first ``fit_rows`` residuals, the
        # model-based ones, are regressed, in the columns of fit_columns.
        self._fit_rows, columns, gathers = _cached_fit_layout(self.config)
        self._fit_columns, self._fit_gathers = columns.copy(), gathers.copy()
        self._value_runs = value_runs(table, self._fit_rows, columns)
        n_columns = int(gathers.sum())
        self._fit_start_steps = steps_in(self.config.identification_time, self.config.dt)
        self._fit_block_steps = max(1, steps_in(self.config.fit_block, self.config.dt))
        ring = nominal_fit.ring_length(self.config.fit_delay, self.config.fit_block)
        p = nominal_fit.N_REGRESSORS
        fit_shape = (ring + 1, p + n_columns) if n_columns else (1, 1)
        self.fit_pending = np.zeros((n, *fit_shape))
        self.fit_normal = np.zeros((n, p, p + 1) if n_columns else (n, 1, 2))
        self.fit_cross = np.zeros((n, p, n_columns) if n_columns else (n, 1, 1))
        self.fit_records = np.zeros((n, nominal_fit.N_RECORD_FIELDS + n_columns))
        self.steps_taken = np.zeros(n, dtype=np.int64)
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

    def fit_changes(self) -> list[nominal_fit.FitChange | None]:
        """Per env, where the nominal fit's change test stopped its learning so far
        (:class:`~rover_fdir_env.nominal_fit.FitChange`), None while it learns (or has no fit)."""
        if not self._fit_rows:
            return [None] * len(self.steps_taken)
        first_row_of = {}
        for row, column in enumerate(self._fit_columns.tolist()):
            first_row_of.setdefault(column, row)
        changes: list[nominal_fit.FitChange | None] = []
        for record in self.fit_records:
            if record[nominal_fit.FROZEN] == 0.0:
                changes.append(None)
                continue
            block_start = self._fit_start_steps + record[nominal_fit.CHANGE_BLOCK] * (
                self._fit_block_steps
            )
            row = first_row_of[int(record[nominal_fit.CHANGE_COLUMN])]
            changes.append(
                nominal_fit.FitChange(float(block_start * self.config.dt), self.names[row])
            )
        return changes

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

        The other envs carry on; a vector env uses this to autoreset one episode.  With the
        nominal fit on, a start that is not level or whose motors of a side differ is refused
        (``ValueError``): :func:`fit_columns` shares the fit of rows that such a start would
        make differ.  The rover's start (:class:`~rover_fdir_env.rover.RoverBatch`) is level
        and at rest.
        """
        envs = np.asarray(envs, dtype=np.int64).reshape(-1)
        n = len(envs)
        initial_states = np.broadcast_to(np.asarray(initial_states, np.float64), (n, N_STATES))
        initial_outputs = np.broadcast_to(np.asarray(initial_outputs, np.float64), (n, N_OUTPUTS))
        motors = initial_states[:, CURRENT:], initial_states[:, SPEED:]
        twins_apart = any((m[:, :N_MOTORS] != m[:, SIDE_TWIN]).any() for m in motors)
        tilted = (initial_states[:, LEVEL_STATES] != 0.0).any()
        if (twins_apart or tilted) and not self._fit_gathers.all():
            raise ValueError(
                "ResidualSuite.reset_envs: with the nominal fit on, initial_states must be level "
                "(roll, pitch and their rates 0) and give both motors of a side the same current "
                "and speed: the fit holds one column for rows the models then make equal "
                "(fit_columns)"
            )
        if parameters is not None:
            self.nominal_parameters[envs] = np.broadcast_to(
                parameters, (n, self.parameters.shape[1])
            )
        self.forward_states[envs] = initial_states
        self.module_states[envs] = initial_states[:, None, :]
        self.body_rates[envs] = np.nan
        self.module_voltages[envs] = 0.0
        self.module_voltage_steps[envs] = 0.0
        self.module_jacobians[envs] = np.nan
        self.filter_states[envs] = 0.0  # the rover starts at rest: zero rates, zero voltage
        self.filter_states[envs, :N_OUTPUTS, 0] = initial_outputs
        for piece in gather_pieces(n):  # gathered copies of a bounded number of envs' rows
            chunk, outputs = envs[piece], initial_outputs[piece]
            self.parameters[chunk] = self.nominal_parameters[chunk]
            redundant_states = self.redundancy_states[chunk]
            redundancy.reset_redundancy(redundant_states, outputs)
            self.redundancy_states[chunk] = redundant_states
            noise_states = self.noise_level_states[chunk]
            sensor_noise_level.reset_noise_levels(noise_states, outputs)
            self.noise_level_states[chunk] = noise_states
        for env in envs:
            identification.reset_identification_row(
                self.parameters[env],
                self.identified_coefficients[env],
                self.identification_covariances[env],
            )
        self.identification_filters[envs] = 0.0  # at rest: no voltage
        for fit_state in (
            self.fit_pending,
            self.fit_normal,
            self.fit_cross,
            self.fit_records,
        ):
            fit_state[envs] = 0.0
        self.steps_taken[envs] = 0
        self.last_diagnostics[envs] = 0.0
        self._is_reset = True

    def advance(
        self,
        inputs: np.ndarray,
        outputs: np.ndarray,
        rates: np.ndarray | None = None,
        record_estimates: bool = False,
        out: SuiteOutput | None = None,
    ) -> SuiteOutput:
        """Consume ``K`` steps: inputs ``(N, K, 2)``, outputs and rates ``(N, K, 16)``.

        ``out``: arrays of :meth:`output_buffers` to write into instead of fresh ones (a caller
        that steps over and over saves their allocation and page faults every call).
        """
        out, arguments = self.kernel_arguments(inputs, outputs, rates, record_estimates, out)
        scratch = functools.partial(suite_scratch, len(self.record_names))
        for_each_env(advance_suite, self.n_envs, *arguments, scratch=scratch)
        self.finish(out)
        return out

    def kernel_arguments(
        self,
        inputs: np.ndarray,
        outputs: np.ndarray,
        rates: np.ndarray | None,
        record_estimates: bool,
        out: SuiteOutput | None,
        *,
        signals_through_scratch: bool = False,
    ) -> tuple[SuiteOutput, tuple]:
        """The output arrays, and the arrays :func:`advance_suite` takes after its scratch
        (:meth:`advance` checks and assembles them here).  ``signals_through_scratch``:
        ``inputs`` and ``outputs`` hold no env (zero rows), because the caller hands each env's
        from its rover through scratch (:func:`~rover_fdir_env.simulation.advance_diagnosed`;
        any other caller would read past their zero rows)."""
        if not self._is_reset:
            raise RuntimeError("call ResidualSuite.reset() before stepping it")
        inputs = np.ascontiguousarray(inputs, dtype=np.float64)
        outputs = np.ascontiguousarray(outputs, dtype=np.float64)
        n, k = self.n_envs, inputs.shape[1] if inputs.ndim == 3 else -1
        rows = 0 if signals_through_scratch else n
        if inputs.shape != (rows, k, 2) or outputs.shape != (rows, k, N_OUTPUTS):
            raise ValueError(
                f"inputs must be ({rows}, K, 2) and outputs ({rows}, K, {N_OUTPUTS}); "
                f"got {inputs.shape} and {outputs.shape}"
            )
        use_filter = self.config.derivatives == "filter"
        if rates is None:
            if not use_filter:
                raise ValueError(
                    "derivatives='exact' needs measured rates; pass rates= or use 'filter'"
                )
            rates = np.zeros((n, 1, N_OUTPUTS))  # not read: the filter estimates them
        rates = np.ascontiguousarray(rates, dtype=np.float64)
        if not use_filter and rates.shape != (n, k, N_OUTPUTS):
            raise ValueError(f"rates must be shaped ({n}, {k}, {N_OUTPUTS}); got {rates.shape}")
        if out is None:
            out = self.output_buffers(k, record_estimates)
        elif (
            out.diagnostics.shape[0] != n
            or out.diagnostics.shape[1] not in (1, k)
            or out.residuals.shape[0] != n
            or k % max(out.residuals.shape[1], 1) != 0
            or (out.estimates is not None) != record_estimates
        ):
            raise ValueError(f"out must hold {k} steps of {n} envs, estimates {record_estimates}")
        n_estimators = len(self.record_names)
        estimates = out.estimates
        if estimates is None:
            estimates = np.empty((n, 0, n_estimators, N_VARIABLES))
        return out, (
            inputs,
            outputs,
            rates,
            self.forward_states,
            self.module_states,
            self.body_rates,
            self.module_voltages,
            self.module_voltage_steps,
            self.module_jacobians,
            self.filter_states,
            self.redundancy_states,
            self.noise_level_states,
            self.identified_coefficients,
            self.identification_covariances,
            self.identification_filters,
            self.fit_pending,
            self.fit_normal,
            self.fit_cross,
            self.fit_records,
            self.steps_taken,
            self.parameters,
            self._modules,
            self._settings,
            *self._derivative_filter,
            *self._redundancy_constants,
            *self._noise_constants,
            use_filter,
            self._identification_steps,
            self._fit_start_steps,
            self._fit_block_steps,
            self._fit_rows,
            self._fit_columns,
            self._fit_gathers,
            self.config.dt,
            self._value_runs,
            out.residuals,
            out.diagnostics,
            estimates,
        )

    def finish(self, out: SuiteOutput) -> None:
        """What :meth:`advance` does after the kernel ran."""
        if out.diagnostics.shape[1]:
            self.last_diagnostics[:] = out.diagnostics[:, -1]

    def output_buffers(
        self,
        n_steps: int,
        record_estimates: bool = False,
        mean_block: int = 1,
        every_diagnostic: bool = True,
    ) -> SuiteOutput:
        """Fresh arrays for what :meth:`advance` returns for ``n_steps`` steps.

        ``mean_block``: the residuals come as means of that many consecutive steps, ``(N,
        n_steps // mean_block, R)`` (what the env observes; every 10 ms row of a 100,000-env
        batch took 0.6 GiB).  ``every_diagnostic=False``: the Newton diagnostics of the last
        step only, ``(N, 1, modules, 3)``.
        """
        if mean_block < 1 or n_steps % mean_block:
            raise ValueError(f"mean_block must divide n_steps ({n_steps}), got {mean_block!r}")
        n = self.n_envs
        return SuiteOutput(
            residuals=np.empty((n, n_steps // mean_block, self.n_residuals)),
            diagnostics=np.empty(
                (n, n_steps if every_diagnostic else 1, len(self.module_names), N_DIAGNOSTICS)
            ),
            estimates=np.empty((n, n_steps, len(self.record_names), N_VARIABLES))
            if record_estimates
            else None,
        )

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
