"""The true rover in closed loop: scenarios in, measurements out.

Each step ``k`` (time ``t_k = k dt``) the controller turns the latest measurement ``y_k`` into the
commanded voltages ``u_k`` (what the rover logs as its input), input faults corrupt what reaches
the motors, the faulted rover is integrated to ``x_{k+1}`` under process faults and disturbances,
and the sensors read ``y_{k+1}`` (noise, bias, quantisation, then output faults).  A step emits
``(u_k, y_{k+1}, dy/dt_{k+1})``: the exact output rates are what the noise-free paper cases feed
Genisa (accelerometer rates are not provided and read NaN).

:class:`RoverBatch` holds any number of rovers, each with its own scenario, as arrays; the work is
one compiled kernel over the batch (``advance_rovers``), so one rover and a thousand share code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .disturbances import N_DISTURBANCE_FIELDS, disturbance_row
from .faults import (
    FIRST_INPUT_SLOT,
    N_FAULT_COLUMNS,
    SLOT,
    apply_fault_rates_row,
    apply_faults_row,
    compile_faults,
    torque_fault_row,
)
from .guidance import (
    N_CONTROLLER_STATES,
    controller_step_row,
    reset_controller_row,
)
from .integrators import RK4_SCRATCH_ROWS, rk4_step_row
from .jit import allocating_kernel, for_each_env, gather_pieces, inline_kernel, kernel
from .model import (
    ATTITUDE,
    N_MOTORS,
    N_OUTPUTS,
    N_STATES,
    OUTPUT_STATE,
    POSITION,
    YAW,
    derivative_and_outputs_row,
    sensor_outputs_row,
)
from .noise import NormalStreams
from .parameters import N_PARAMETERS
from .scenarios import Scenario
from .timing import KERNEL_STEP


@kernel
def measure_row(
    state,
    time,
    faults,
    held,
    parameters,
    disturbance_spec,
    noise_std,
    noise_bias,
    quantum,
    noise_draw,
    work4a,
    work4b,
    load,
    output_out,
) -> None:
    """What the sensors read at ``time``: truth, then bias + noise, quantisation, output faults."""
    torque_fault_row(faults, time, work4a, work4b)
    disturbance_row(disturbance_spec, state[YAW], time, load)
    sensor_outputs_row(state, work4a, work4b, load, parameters, output_out)
    corrupt_outputs_row(time, faults, held, noise_std, noise_bias, quantum, noise_draw, output_out)


@inline_kernel
def corrupt_outputs_row(
    time, faults, held, noise_std, noise_bias, quantum, noise_draw, output_out
) -> None:
    """True readings ``output_out`` as the sensors give them: bias + noise, quantisation, then
    output faults."""
    if noise_draw.shape[0] > 0:
        for channel in range(N_OUTPUTS):
            value = (
                output_out[channel] + noise_bias[channel] + noise_std[channel] * noise_draw[channel]
            )
            if quantum[channel] > 0.0:
                value = np.round(value / quantum[channel]) * quantum[channel]
            output_out[channel] = value
    apply_faults_row(faults, held, time, output_out, 0.0)


@allocating_kernel
def reset_rovers(
    first_env,
    stop_env,
    start_poses,
    faults,
    held,
    parameters,
    disturbances,
    noise_std,
    noise_bias,
    quantum,
    noise_draws,
    states_out,
    controller_states_out,
    measured_outputs_out,
):
    """Put every rover at rest at its start pose and take its first measurement (t = 0)."""
    for env in range(first_env, stop_env):
        work4a = np.empty(N_MOTORS)
        work4b = np.empty(N_MOTORS)
        load = np.empty(6)
        state = states_out[env]
        state[:] = 0.0
        state[POSITION] = start_poses[env, 0]
        state[POSITION + 1] = start_poses[env, 1]
        state[ATTITUDE + 2] = start_poses[env, 2]
        held[env, :] = np.nan
        reset_controller_row(start_poses[env, 2], controller_states_out[env])
        measure_row(
            state,
            0.0,
            faults[env],
            held[env],
            parameters[env],
            disturbances[env],
            noise_std[env],
            noise_bias[env],
            quantum[env],
            noise_draws[env],
            work4a,
            work4b,
            load,
            measured_outputs_out[env],
        )


@kernel
def advance_rovers(
    first_env,
    stop_env,
    workspace,
    step_index,
    states,
    measured_outputs,
    controller_states,
    faults,
    held,
    parameters,
    controller_gains,
    waypoints,
    n_waypoints,
    disturbances,
    noise_std,
    noise_bias,
    quantum,
    noise_blocks,
    noise_first,
    dt,
    inputs_out,
    outputs_out,
    rates_out,
    true_states_out,
):
    """Advance rovers ``first_env..stop_env`` by ``inputs_out.shape[1]`` steps each, one after
    another, writing what each step emits.

    ``workspace`` is ``(ROVER_WORK_ROWS, 20)`` scratch (:func:`rover_scratch`), which the rovers
    share: one per thread.  The loop over rovers is in this kernel, with no compiled shell
    around it: numba generates the machine code of everything a compiled function calls again
    for the caller, so a shell cost a cold start seconds (:mod:`~rover_fdir_env.cold_start`),
    and this kernel cannot allocate its scratch itself (:mod:`~rover_fdir_env.jit`).

    Step ``k`` reads the standard normals ``noise_blocks[env, noise_first[env] + k]``
    (``NormalStreams.reserve``); ``noise_blocks`` is ``(N, 0, 0)`` for exact sensors.
    ``rates_out`` and ``true_states_out`` may hold fewer rows than steps: step ``k`` goes to row
    ``k`` modulo their length, so one row keeps the last step's
    (:meth:`RoverBatch.measurement_buffers`).  ``inputs_out`` and ``outputs_out`` may hold fewer
    envs than the batch: then env ``e``'s go to row ``e`` modulo their length (the scratch
    through which :func:`~rover_fdir_env.simulation.advance_diagnosed` hands a block's to its
    suites).  ``step_index``, ``states``, ``measured_outputs``, ``controller_states`` and
    ``held`` are updated in place so the next call carries on.
    """
    for env in range(first_env, stop_env):
        n_steps = inputs_out.shape[1]
        signal_row = env % inputs_out.shape[0]
        noisy = noise_blocks.shape[2] > 0
        state = states[env]
        measured = measured_outputs[env]
        control = controller_states[env]
        env_faults = faults[env]
        env_held = held[env]
        env_parameters = parameters[env]
        gains = controller_gains[env]
        path = waypoints[env]
        disturbance = disturbances[env]
        std = noise_std[env]
        bias = noise_bias[env]
        env_quantum = quantum[env]
        scratch = workspace[:RK4_SCRATCH_ROWS]
        next_state = workspace[NEXT_STATE]
        # The state's rate at t_{k+1}, for the readings' exact rates, is the next step's first RK4
        # slope: its body entries do not depend on the voltages, so that step computes only the
        # motors' (rk4_step_row's ``body_slope_known``; bit for bit the same).
        derivative = scratch[0]
        rates = workspace[RATES, :N_OUTPUTS]
        draw = workspace[DRAW, : N_OUTPUTS if noisy else 0]
        command = workspace[SMALL_VECTORS, 0:2]
        applied = workspace[SMALL_VECTORS, 2:4]
        torque_gain = workspace[SMALL_VECTORS, 4:8]
        torque_offset = workspace[SMALL_VECTORS, 8:12]
        load = workspace[SMALL_VECTORS, 12:18]
        for step in range(n_steps):
            time = step_index[env] * dt
            controller_step_row(
                measured, path, n_waypoints[env], gains, env_parameters, dt, control, command
            )
            applied[0] = command[0]
            applied[1] = command[1]
            apply_faults_row(env_faults, env_held, time, applied, float(FIRST_INPUT_SLOT))
            torque_fault_row(env_faults, time, torque_gain, torque_offset)
            disturbance_row(disturbance, state[YAW], time, load)
            rk4_step_row(
                state,
                applied,
                torque_gain,
                torque_offset,
                load,
                env_parameters,
                dt,
                scratch,
                next_state,
                0.0 if step == 0 else 1.0,
            )
            for index in range(N_STATES):
                state[index] = next_state[index]
            step_index[env] += 1
            time = step_index[env] * dt
            for channel in range(draw.shape[0]):
                draw[channel] = noise_blocks[env, noise_first[env] + step, channel]
            # The readings and the exact output rates of the true system at t_{k+1} (one body force
            # serves both; measure_row is the same without the rates).
            torque_fault_row(env_faults, time, torque_gain, torque_offset)
            disturbance_row(disturbance, state[YAW], time, load)
            derivative_and_outputs_row(
                state,
                applied,
                torque_gain,
                torque_offset,
                load,
                env_parameters,
                derivative,
                measured,
            )
            corrupt_outputs_row(time, env_faults, env_held, std, bias, env_quantum, draw, measured)
            for channel in range(N_OUTPUTS):
                source = OUTPUT_STATE[channel]
                rates[channel] = derivative[source] if source >= 0 else np.nan
            apply_fault_rates_row(env_faults, time, rates, 0)
            inputs_out[signal_row, step, 0] = command[0]
            inputs_out[signal_row, step, 1] = command[1]
            rate_row = step % rates_out.shape[1]
            state_row = step % true_states_out.shape[1]
            for channel in range(N_OUTPUTS):
                outputs_out[signal_row, step, channel] = measured[channel]
                rates_out[env, rate_row, channel] = rates[channel]
            for index in range(N_STATES):
                true_states_out[env, state_row, index] = state[index]


# Rows of a rover's workspace, each N_STATES wide.
NEXT_STATE = RK4_SCRATCH_ROWS
RATES = NEXT_STATE + 1
DRAW = RATES + 1
SMALL_VECTORS = DRAW + 1  # command, applied voltages, torque faults, load
ROVER_WORK_ROWS = SMALL_VECTORS + 1


def rover_scratch() -> tuple[np.ndarray]:
    """The workspace :func:`advance_rovers` takes after its envs, as a 1-tuple (a
    ``for_each_env`` scratch)."""
    return (np.empty((ROVER_WORK_ROWS, N_STATES)),)


@dataclass
class Measurements:
    """What ``K`` steps of ``N`` rovers emitted; arrays are ``(N, K, ...)``, except that
    ``rates`` and ``true_states`` hold only the last step (``(N, 1, ...)``), and ``inputs`` and
    ``outputs`` no env (``(0, K, ...)``), where the buffers were asked for so
    (:meth:`RoverBatch.measurement_buffers`)."""

    inputs: np.ndarray  # commanded (measured) side voltages u_k [V]
    outputs: np.ndarray  # sensor readings y_{k+1}
    rates: np.ndarray  # exact d(y)/dt at t_{k+1} (NaN for the accelerometer)
    true_states: np.ndarray  # x_{k+1} of the true rover


def _grow_rows(array: np.ndarray, n_rows: int, fill: float | np.ndarray) -> np.ndarray:
    """``array`` ``(N, rows, ...)`` padded with ``fill`` (a value or a row) to ``n_rows`` rows."""
    if array.shape[1] >= n_rows:
        return array
    grown = np.empty((array.shape[0], n_rows, *array.shape[2:]))
    grown[:] = fill
    grown[:, : array.shape[1]] = array
    return grown


# A fault-table padding row: acts on no slot.
_NO_FAULT_ROW = np.zeros(N_FAULT_COLUMNS)
_NO_FAULT_ROW[SLOT] = -1.0


class RoverBatch:
    """``N`` faulted rovers in closed loop, one :class:`Scenario` each.

    :meth:`reset_envs` restarts some rovers (optionally on new scenarios) while the others carry
    on, so a vector env can autoreset one episode without rebuilding the batch.
    """

    def __init__(self, scenarios: Sequence[Scenario], dt: float = KERNEL_STEP) -> None:
        if not scenarios:
            raise ValueError("RoverBatch needs at least one scenario")
        if not np.isfinite(dt) or dt <= 0.0:
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        self.dt = float(dt)
        n = len(scenarios)
        self.n_envs = n
        self.scenarios = list(scenarios)
        # Per-env tables; fault rows and waypoints are padded to the longest scenario's.
        self.faults = np.tile(_NO_FAULT_ROW, (n, 1, 1))
        self.held = np.full((n, 1), np.nan)
        self.waypoints = np.zeros((n, 1, 2))
        self.n_waypoints = np.zeros(n, dtype=np.int64)
        self.parameters = np.zeros((n, N_PARAMETERS))
        self.controller_gains = np.zeros((n, len(scenarios[0].controller.to_vector())))
        self.disturbances = np.zeros((n, N_DISTURBANCE_FIELDS))
        self.start_poses = np.zeros((n, 3))
        self.noise_std = np.zeros((n, N_OUTPUTS))
        self.quantum = np.zeros((n, N_OUTPUTS))
        self.noisy = False
        self.states = np.zeros((n, N_STATES))
        self.controller_states = np.zeros((n, N_CONTROLLER_STATES))
        self.measured_outputs = np.zeros((n, N_OUTPUTS))
        self.step_index = np.zeros(n, dtype=np.int64)
        self.noise_bias = np.zeros((n, N_OUTPUTS))
        self.noise_streams = NormalStreams(n, N_OUTPUTS)
        self.reset_envs(np.arange(n), self.scenarios)

    def reset(self) -> None:
        """Back to t = 0 with fresh, seed-determined noise streams and biases."""
        self.reset_envs(np.arange(self.n_envs))

    def reset_envs(
        self, envs: Sequence[int] | np.ndarray, scenarios: Sequence[Scenario] | None = None
    ) -> None:
        """Put the rovers ``envs`` back to t = 0, on new ``scenarios`` (one each) if given.

        The other rovers carry on untouched; each restarted rover gets the fresh noise stream and
        biases of its scenario's seed, exactly as a batch built from that scenario would.
        """
        envs = np.asarray(envs, dtype=np.int64).reshape(-1)
        if len(np.unique(envs)) != len(envs):
            raise ValueError(f"envs must name each env once, got {envs.tolist()[:20]}")
        if scenarios is not None:
            self._load_scenarios(envs, list(scenarios))
        for env in envs:
            scenario = self.scenarios[env]
            bias_seed, noise_seed = np.random.SeedSequence(scenario.seed).spawn(2)
            bias_rng = np.random.default_rng(bias_seed)
            self.noise_bias[env] = scenario.noise.bias_std_vector() * bias_rng.standard_normal(
                N_OUTPUTS
            )
            self.noise_streams.restart(env, np.random.default_rng(noise_seed))
        self.step_index[envs] = 0
        for piece in gather_pieces(len(envs)):
            chunk = envs[piece]
            held = self.held[chunk]
            states = self.states[chunk]
            controller_states = self.controller_states[chunk]
            measured_outputs = self.measured_outputs[chunk]
            for_each_env(
                reset_rovers,
                len(chunk),
                self.start_poses[chunk],
                self.faults[chunk],
                held,
                self.parameters[chunk],
                self.disturbances[chunk],
                self.noise_std[chunk],
                self.noise_bias[chunk],
                self.quantum[chunk],
                self._draw_noise(1, chunk)[:, 0],
                states,
                controller_states,
                measured_outputs,
            )
            self.held[chunk] = held
            self.states[chunk] = states
            self.controller_states[chunk] = controller_states
            self.measured_outputs[chunk] = measured_outputs

    def _load_scenarios(self, envs: np.ndarray, scenarios: list[Scenario]) -> None:
        """Write the scenarios' tables into rows ``envs``, growing the padded tables if needed."""
        if len(scenarios) != len(envs):
            raise ValueError(
                f"need one scenario per env: {len(envs)} envs, {len(scenarios)} scenarios"
            )
        tables = [compile_faults(s.faults) for s in scenarios]
        self.faults = _grow_rows(self.faults, max(len(t) for t in tables), _NO_FAULT_ROW)
        self.held = _grow_rows(self.held, self.faults.shape[1], np.nan)
        self.waypoints = _grow_rows(self.waypoints, max(len(s.waypoints) for s in scenarios), 0.0)
        for env, scenario, table in zip(envs, scenarios, tables, strict=True):
            self.scenarios[env] = scenario
            self.faults[env] = _NO_FAULT_ROW
            self.faults[env, : len(table)] = table
            self.waypoints[env] = 0.0
            self.waypoints[env, : len(scenario.waypoints)] = scenario.waypoints
            self.n_waypoints[env] = len(scenario.waypoints)
            self.parameters[env] = scenario.true_parameters.to_vector()
            self.controller_gains[env] = scenario.controller.to_vector()
            self.disturbances[env] = scenario.disturbance.to_vector()
            self.start_poses[env] = scenario.start_pose
            self.noise_std[env] = scenario.noise.std_vector()
            self.quantum[env] = scenario.noise.quantum_vector()
        self.noisy = not all(s.noise.is_silent for s in self.scenarios)

    def measurement_buffers(
        self,
        n_steps: int,
        every_rate: bool = True,
        every_state: bool = True,
        keep_signals: bool = True,
    ) -> Measurements:
        """Fresh arrays for what ``n_steps`` steps of this batch emit.

        ``every_rate=False`` or ``every_state=False``: that array holds the last step only.  A
        vector env reads only the last true position, and a suite on the derivative filter no
        rate; at 10 steps a call the two arrays would be 2.9 kB of the batch's memory per env.
        ``keep_signals=False``: ``inputs`` and ``outputs`` hold no env (zero rows); only
        :class:`~rover_fdir_env.simulation.DiagnosedRover`, whose kernel hands them from each
        rover to its suite through scratch, steps with such buffers.
        """
        n = self.n_envs
        rows = n if keep_signals else 0
        return Measurements(
            inputs=np.empty((rows, n_steps, 2)),
            outputs=np.empty((rows, n_steps, N_OUTPUTS)),
            rates=np.empty((n, n_steps if every_rate else 1, N_OUTPUTS)),
            true_states=np.empty((n, n_steps if every_state else 1, N_STATES)),
        )

    def _draw_noise(self, n_steps: int, envs: np.ndarray | None = None) -> np.ndarray:
        """Standard normals ``(len(envs), n_steps, 16)`` from each env's stream (default: all)."""
        envs = np.arange(self.n_envs) if envs is None else envs
        if not self.noisy:
            return np.zeros((len(envs), n_steps, 0))
        return self.noise_streams.draw(n_steps, envs)

    def _reserve_noise(self, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Every env's next ``n_steps`` standard normals, in place (``NormalStreams.reserve``)."""
        if not self.noisy:
            return np.zeros((self.n_envs, 0, 0)), np.zeros(self.n_envs, dtype=np.int64)
        return self.noise_streams.reserve(n_steps)

    def advance(self, n_steps: int, out: Measurements | None = None) -> Measurements:
        """Run every rover ``n_steps`` control periods further.

        ``out``: arrays of :meth:`measurement_buffers` to write into (a caller that steps
        over and over saves allocating, and the page faults of, fresh ones every call).
        """
        out = out or self.measurement_buffers(n_steps)
        arguments = self.kernel_arguments(n_steps, out)
        for_each_env(advance_rovers, self.n_envs, *arguments, scratch=rover_scratch)
        return out

    def kernel_arguments(
        self, n_steps: int, out: Measurements, *, signals_through_scratch: bool = False
    ) -> tuple:
        """The arrays :func:`advance_rovers` takes after its workspace, for ``n_steps``
        steps written into ``out``.  ``signals_through_scratch``: ``out`` keeps no inputs or
        outputs (``measurement_buffers(keep_signals=False)``); only for
        :func:`~rover_fdir_env.simulation.advance_diagnosed`, which substitutes scratch of its
        own (any other kernel would write past their zero rows)."""
        n = self.n_envs
        rows = 0 if signals_through_scratch else n
        if out.inputs.shape != (rows, n_steps, 2) or out.outputs.shape != (
            rows,
            n_steps,
            N_OUTPUTS,
        ):
            kept = "no inputs or outputs" if signals_through_scratch else f"{n} rovers"
            raise ValueError(f"out must hold {n_steps} steps of {kept}")
        for name, width in (("rates", N_OUTPUTS), ("true_states", N_STATES)):
            shape = getattr(out, name).shape
            if shape[::2] != (n, width) or shape[1] not in (1, n_steps):
                raise ValueError(f"out.{name} must hold 1 or {n_steps} steps of {n} rovers")
        return (
            self.step_index,
            self.states,
            self.measured_outputs,
            self.controller_states,
            self.faults,
            self.held,
            self.parameters,
            self.controller_gains,
            self.waypoints,
            self.n_waypoints,
            self.disturbances,
            self.noise_std,
            self.noise_bias,
            self.quantum,
            *self._reserve_noise(n_steps),
            self.dt,
            out.inputs,
            out.outputs,
            out.rates,
            out.true_states,
        )
