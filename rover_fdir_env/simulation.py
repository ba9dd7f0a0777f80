"""``simulate()``: scenarios through the true rover and the residual suite, whole runs at once."""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .cold_start import compile_closed_loop, is_cold
from .disturbances import Disturbance
from .faults import Fault
from .guidance import DEFAULT_PATH
from .invsim import DIAGNOSTIC_NAMES
from .jit import for_each_env
from .noise import SensorNoise
from .nominal_fit import FitChange
from .plumbing import check_count
from .residuals import (
    VARIABLE_NAMES,
    ResidualSuite,
    SuiteConfig,
    SuiteOutput,
    advance_suite,
    suite_scratch,
)
from .rover import Measurements, RoverBatch, advance_rovers, rover_scratch
from .scenarios import Scenario
from .timing import KERNEL_STEP, steps_in

CHUNK_STEPS = 500  # steps per kernel call of simulate_means: bounds its every-step buffers


@dataclass(frozen=True)
class Run:
    """One simulated episode: residuals and the signals behind them, one row per step.

    Row ``k`` is time ``t = (k + 1) dt``; its input entries are the voltages held over the step
    that ends there.
    """

    scenario: Scenario
    time: np.ndarray  # (T,) s
    names: tuple[str, ...]  # residual names
    residuals: np.ndarray  # (T, R)
    module_names: tuple[str, ...]
    diagnostics: np.ndarray  # (T, modules, 3): iterations, converged, mismatch
    inputs: np.ndarray  # (T, 2) commanded voltages [V]
    outputs: np.ndarray  # (T, 16) measurements
    true_states: np.ndarray  # (T, 20)
    estimator_names: tuple[str, ...]  # the recorded rows: SuiteConfig.record_names
    estimates: np.ndarray | None  # (T, estimators, 42) when recorded
    fit_change: FitChange | None = None  # where the nominal fit's change test stopped it

    @property
    def divergence_time(self) -> float | None:
        """First time [s] the simulated rover's state is not finite (or beyond ``1e6``), None
        when it stayed sound: a diverged run is no result and is flagged, never stored as one."""
        bad = _unsound(self.true_states)
        return float(self.time[np.argmax(bad)]) if bad.any() else None

    def residual(self, name: str) -> np.ndarray:
        """One residual's time series ``(T,)``."""
        try:
            return self.residuals[:, self.names.index(name)]
        except ValueError:
            raise ValueError(f"no residual named {name!r}; see Run.names") from None

    def estimate(self, estimator: str, variable: str) -> np.ndarray:
        """One estimator's value of one variable over time, e.g. ``("invsim_imu", "torque_1")``."""
        if self.estimates is None:
            raise ValueError(
                "this run did not record estimates; simulate(..., record_estimates=True)"
            )
        if estimator not in self.estimator_names or variable not in VARIABLE_NAMES:
            raise ValueError(
                f"unknown estimator {estimator!r} or variable {variable!r}; estimators: "
                f"{', '.join(self.estimator_names)}"
            )
        return self.estimates[
            :, self.estimator_names.index(estimator), VARIABLE_NAMES.index(variable)
        ]

    def diagnostic(self, module: str, name: str) -> np.ndarray:
        """A module's per-step InvSim diagnostic: ``iterations``, ``converged`` or ``mismatch``."""
        if module not in self.module_names or name not in DIAGNOSTIC_NAMES:
            raise ValueError(
                f"modules: {', '.join(self.module_names)}; "
                f"diagnostics: {', '.join(DIAGNOSTIC_NAMES)}"
            )
        return self.diagnostics[:, self.module_names.index(module), DIAGNOSTIC_NAMES.index(name)]

    def fault_signal(self, fault_index: int = 0) -> np.ndarray:
        """The additive value of one of the scenario's faults at each row's time."""
        return self.scenario.faults[fault_index].value(self.time)


N_ROVER_ARGUMENTS = len(inspect.signature(advance_rovers.py_func).parameters) - 3
"""How many of :func:`advance_diagnosed`'s arrays are the rovers' (those
:func:`~rover_fdir_env.rover.advance_rovers` takes after its envs and its workspace)."""

BLOCK_ENVS = 64
"""Envs whose rovers step before their suites do, in :func:`advance_diagnosed`: their measured
signals of a 0.1 s call (1.4 kB an env) stay in the core's cache between the two."""


def advance_diagnosed(first_env: int, stop_env: int, n_records: int, *arrays) -> None:
    """Envs ``first_env..stop_env`` (one thread's), :data:`BLOCK_ENVS` at a time: the block's
    rovers (:func:`~rover_fdir_env.rover.advance_rovers`), then their suites
    (:func:`~rover_fdir_env.residuals.advance_suite`).

    ``arrays`` are ``RoverBatch.kernel_arguments`` then ``ResidualSuite.kernel_arguments``,
    whose inputs and outputs are the same arrays: the rovers write, and their suites read, the
    suite's.  Where they hold no env (``signals_through_scratch``), a block's go through a
    scratch of :data:`BLOCK_ENVS` rows instead (both kernels read env ``e``'s from row
    ``e % rows``), which the next block overwrites: 1.4 kB per env of a 0.1 s call kept out of
    the batch's memory.

    Two compiled kernels called from here, not one that runs each env's rover and then its
    suite: numba generates the machine code of everything a kernel calls again for it, so such
    a kernel was the last 3.5-4.5 s of every cold start, compiled after both halves (which
    compile side by side in :mod:`~rover_fdir_env.cold_start`'s helpers).
    Measured against it (2026-12-24, same process, interleaved): within the machine's 5 %
    noise either way on 1 and 2 threads, for 1024 envs a 0.1 s call and for one 30 s episode,
    and bit for bit the same residuals.
    """
    rover_workspace = rover_scratch()
    suite_workspace = suite_scratch(n_records)
    rover_arrays = arrays[:N_ROVER_ARGUMENTS]
    suite_arrays = arrays[N_ROVER_ARGUMENTS:]
    inputs, outputs = suite_arrays[0], suite_arrays[1]  # the rover's inputs_out, outputs_out
    if inputs.shape[0] == 0:
        rows = min(BLOCK_ENVS, stop_env - first_env)
        inputs = np.empty((rows, inputs.shape[1], inputs.shape[2]))
        outputs = np.empty((rows, outputs.shape[1], outputs.shape[2]))
    rover_arrays = rover_arrays[:-4] + (inputs, outputs) + rover_arrays[-2:]
    suite_arrays = (inputs, outputs) + suite_arrays[2:]
    for block_start in range(first_env, stop_env, BLOCK_ENVS):
        block_stop = min(block_start + BLOCK_ENVS, stop_env)
        advance_rovers(block_start, block_stop, *rover_workspace, *rover_arrays)
        advance_suite(block_start, block_stop, *suite_workspace, *suite_arrays)


class DiagnosedRover:
    """Rovers in closed loop and the residual suite that watches them, reset and stepped as one.

    :func:`simulate_batch` runs whole episodes through it and the env batch a decision period at a
    time, so both assemble the rover and its suite in one place.  ``rovers`` and ``suite`` are the
    parts (:class:`~rover_fdir_env.rover.RoverBatch`, :class:`ResidualSuite`).
    """

    def __init__(self, scenarios: Sequence[Scenario], suite_config: SuiteConfig) -> None:
        compile_closed_loop(advance_rovers, advance_suite)  # a cold start on two cores
        scenarios = list(scenarios)
        self.rovers = RoverBatch(scenarios, dt=suite_config.dt)
        self.suite = ResidualSuite(suite_config, n_envs=len(scenarios))
        self.suite.reset(
            self.rovers.states,
            self.rovers.measured_outputs,
            parameters=np.stack([s.parameters.to_vector() for s in scenarios]),
        )
        self._buffers: tuple[Measurements, SuiteOutput] | None = None
        self._buffers_key: tuple[int, bool, int, bool] | None = None

    def reset_envs(self, envs: np.ndarray, scenarios: Sequence[Scenario]) -> None:
        """New episodes on rows ``envs`` (one scenario each); the other rows carry on."""
        self.rovers.reset_envs(envs, list(scenarios))
        self.suite.reset_envs(
            envs,
            self.rovers.states[envs],
            self.rovers.measured_outputs[envs],
            parameters=np.stack([s.parameters.to_vector() for s in scenarios]),
        )

    def advance(
        self,
        n_steps: int,
        record_estimates: bool = False,
        mean_block: int = 1,
        every_state: bool = True,
    ) -> tuple[Measurements, SuiteOutput]:
        """``n_steps`` kernel steps of every rover, and the suite's residuals for them (means of
        ``mean_block`` steps, see ``ResidualSuite.output_buffers``).  ``every_state=False``: the
        true states and Newton diagnostics of the last step only (``(N, 1, ...)``) and no
        measured inputs or outputs (``(0, K, ...)``: they go from each rover to its suite through
        scratch), as a vector env needs; the rates are then kept only where the suite reads them
        (exact derivatives).

        The arrays returned are this object's buffers, written again by the next call of the
        same length: a vector env steps a thousand rovers every decision, and fresh arrays cost
        their page faults every time (about a third of the step at 10 kernel steps a call).
        Copy what must outlive the next call.
        """
        key = (n_steps, record_estimates, mean_block, every_state)
        if self._buffers_key != key:
            every_rate = every_state or self.suite.config.derivatives != "filter"
            self._buffers = (
                self.rovers.measurement_buffers(n_steps, every_rate, every_state, every_state),
                self.suite.output_buffers(n_steps, record_estimates, mean_block, every_state),
            )
            self._buffers_key = key
        measured, result = self._buffers
        through_scratch = not every_state
        rover_arguments = self.rovers.kernel_arguments(
            n_steps, measured, signals_through_scratch=through_scratch
        )
        result, suite_arguments = self.suite.kernel_arguments(
            measured.inputs,
            measured.outputs,
            measured.rates,
            record_estimates,
            result,
            signals_through_scratch=through_scratch,
        )
        for_each_env(
            advance_diagnosed,
            len(self.rovers.scenarios),
            len(self.suite.record_names),
            *rover_arguments,
            *suite_arguments,
        )
        self.suite.finish(result)
        return measured, result


def suite_config_for(scenario: Scenario, config: SuiteConfig | None = None) -> SuiteConfig:
    """The suite settings a scenario needs (:meth:`SuiteConfig.for_measurements`)."""
    if config is not None:
        return config
    return SuiteConfig.for_measurements(not scenario.noise.is_silent, scenario.parameters)


def _unsound(true_states: np.ndarray) -> np.ndarray:
    """Where the rover's state ``(..., N_STATES)`` is not finite or beyond ``1e6``: the
    simulation diverged there."""
    return ~np.all(np.isfinite(true_states) & (np.abs(true_states) < 1e6), axis=-1)


def _batch_settings(
    caller: str, scenarios: Sequence[Scenario], suite_config: SuiteConfig | None, dt: float
) -> tuple[SuiteConfig, int]:
    """The suite settings and step count of a batch of scenarios, which must share a duration
    (and, without an explicit ``suite_config``, be all noisy or all exact)."""
    if isinstance(scenarios, Scenario):
        raise ValueError(f"{caller} needs a sequence of Scenario objects, e.g. [Scenario()]")
    for scenario in scenarios:
        if not isinstance(scenario, Scenario):
            raise ValueError(f"{caller} needs a sequence of Scenario objects, got {scenario!r}")
    if suite_config is not None and not isinstance(suite_config, SuiteConfig):
        raise ValueError(f"{caller}: suite_config must be a SuiteConfig, got {suite_config!r}")
    durations = {s.duration for s in scenarios}
    if len(durations) != 1:
        raise ValueError(f"{caller} needs scenarios of one duration, got {sorted(durations)}")
    if suite_config is None and len({s.noise.is_silent for s in scenarios}) > 1:
        raise ValueError("mixing noisy and exact scenarios needs an explicit suite_config")
    n_steps = steps_in(durations.pop(), dt, f"{caller}: the duration")
    return replace(suite_config_for(scenarios[0], suite_config), dt=dt), n_steps


def simulate_batch(
    scenarios: Sequence[Scenario],
    suite_config: SuiteConfig | None = None,
    record_estimates: bool = False,
    dt: float = KERNEL_STEP,
) -> list[Run]:
    """Simulate several scenarios in one batch (they must share a duration).

    One kernel call runs the whole duration into the buffers the runs then keep: the runs hold
    every step anyway, so calls of fewer steps only added their buffers and a copy of each into
    the runs' arrays (a tenth of a 30 s ``simulate()``, 2026-12-24).  The peak memory is about
    the same: a 30 s noisy run's exact rates and standard normals for the whole duration (0.8
    MB) instead of 500-step buffers of everything (0.7 MB), beside the runs' own 3.2 MB.
    """
    config, n_steps = _batch_settings("simulate_batch", scenarios, suite_config, dt)
    rover = DiagnosedRover(scenarios, config)
    suite = rover.suite
    measured, result = rover.advance(n_steps, record_estimates)
    time = np.arange(1, n_steps + 1) * dt
    return [
        Run(
            scenario=scenario,
            time=time,
            names=suite.names,
            residuals=result.residuals[env],
            module_names=suite.module_names,
            diagnostics=result.diagnostics[env],
            inputs=measured.inputs[env],
            outputs=measured.outputs[env],
            true_states=measured.true_states[env],
            estimator_names=suite.record_names,
            estimates=None if result.estimates is None else result.estimates[env],
            fit_change=fit_change,
        )
        for env, (scenario, fit_change) in enumerate(
            zip(scenarios, suite.fit_changes(), strict=True)
        )
    ]


def simulate_means(
    scenarios: Sequence[Scenario],
    block: int,
    suite_config: SuiteConfig | None = None,
    dt: float = KERNEL_STEP,
) -> tuple[np.ndarray, np.ndarray]:
    """The residuals of several scenarios as means of ``block`` consecutive steps, and which
    runs diverged: what a dataset stores, without :func:`simulate_batch`'s every-step arrays.

    Returns ``(N, T // block, R)`` means (block ``k`` ends at step ``(k + 1) block - 1``, bit
    for bit ``observations.block_means`` of the every-step residuals; a trailing part block
    gives none) and ``(N,)`` flags, True where the rover's state left the finite range at any
    step, the trailing ones included (:attr:`Run.divergence_time` is not None).  The kernel
    averages as it goes (``DiagnosedRover.advance(mean_block=...)``), so a 30 s batch of 256
    runs keeps 54 MB of means instead of 0.8 GB of every-step arrays, and copies none of them.
    """
    check_count("simulate_means: block (steps)", block)
    block = int(block)
    config, n_steps = _batch_settings("simulate_means", scenarios, suite_config, dt)
    n_blocks = n_steps // block
    if n_blocks < 1:
        raise ValueError(f"simulate_means: block is {block} steps, the runs {n_steps}")
    rover = DiagnosedRover(scenarios, config)
    means = np.empty((len(scenarios), n_blocks, rover.suite.n_residuals))
    diverged = np.zeros(len(scenarios), dtype=bool)
    chunk = max(1, CHUNK_STEPS // block)  # blocks per kernel call
    for start in range(0, n_blocks, chunk):
        stop = min(start + chunk, n_blocks)
        measured, result = rover.advance((stop - start) * block, mean_block=block)
        means[:, start:stop] = result.residuals
        diverged |= _unsound(measured.true_states).any(axis=1)
    if n_steps % block:  # the trailing steps: no mean, but a divergence there still counts
        measured, _ = rover.advance(n_steps % block, mean_block=n_steps % block)
        diverged |= _unsound(measured.true_states).any(axis=1)
    return means, diverged


def simulate(
    faults: Sequence[Fault] = (),
    duration: float = 30.0,
    seed: int = 0,
    noise: SensorNoise | None = None,
    parameter_mismatch: dict[str, float] | None = None,
    disturbance: Disturbance | None = None,
    waypoints: Sequence[tuple[float, float]] = DEFAULT_PATH,
    suite_config: SuiteConfig | None = None,
    record_estimates: bool = False,
    dt: float = KERNEL_STEP,
) -> Run:
    """Simulate one episode and its full residual suite.

    With no ``noise`` argument the run is the paper's: exact model, exact sensors.
    """
    if isinstance(faults, Fault):
        raise ValueError("simulate: faults must be a sequence of Fault objects, e.g. [Fault(...)]")
    scenario = Scenario(
        faults=tuple(faults),
        duration=duration,
        seed=seed,
        noise=SensorNoise() if noise is None else noise,
        parameter_mismatch=dict(parameter_mismatch or {}),
        disturbance=Disturbance() if disturbance is None else disturbance,
        waypoints=tuple(map(tuple, waypoints)),
    )
    return simulate_batch([scenario], suite_config, record_estimates, dt)[0]


def compile_kernels() -> bool:
    """Compile the closed loop's kernels into the on-disk cache now, not at the first simulation
    (``rover-fdir compile``, which ``make`` runs before the demo and the tests).

    One short closed-loop run reaches every kernel that simulations, datasets and the envs run;
    with an empty cache it compiles them in two helper processes
    (:func:`~rover_fdir_env.cold_start.compile_closed_loop`), as a first ``simulate()`` would,
    and with a warm one it only loads them.  Returns whether the cache was cold.  The test
    suite's two workers then start warm instead of both compiling the same kernels on the same
    two cores (a fresh clone's ``make test`` on 2026-12-24: the suite 328 s after a 30 s compile,
    against 417 s without it).
    """
    cold = is_cold(advance_rovers) or is_cold(advance_suite)
    simulate(duration=0.1)
    return cold
