"""Benchmark: the compiled closed loop and residual suite against two per-env baselines.

Prints, each beside the baselines run on the same model in the same process, with the ratio:

* one 30 s episode (``simulate``), in ms, on all threads and on one;
* the time per 10 ms env-step, in microseconds, of ``simulate_batch`` (1024 episodes by default,
  with the ``Run`` records it builds) and of the closed loop alone (``DiagnosedRover.advance``,
  called a 0.1 s decision period at a time as the vector env does: controller, faulted true
  rover, sensors, forward model and both Genisa InvSim modules), on all threads and on one: the
  paper's suite on exact scenarios (the headline), and what the env runs by default, the
  training sampler's scenarios (noise, mismatch, loads, random paths) with the robust suite;
* one residual-suite step per env on recorded measurements (the paper's suite, the robust one
  over 10 s, and the robust one without its nominal fit, what the fit costs);
* the bytes per env of the batch state and of what a 0.1 s call returns, and what 100,000 envs
  take.

Baselines, each one env at a time in Python, checked against the library's input residuals:

* ``numpy RK4``: what a careful user writes without this library, the model's equations in plain
  numpy (``NumpyBaseline``), one fixed RK4 step per 10 ms, Newton-Raphson with a forward-
  difference Jacobian at every iteration;
* ``solve_ivp``: the accuracy reference, the library's right-hand side stepped by
  ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-10, atol 1e-12, the test suite's settings).

The controller is the library's compiled one in both.  They run a short stretch
(``--baseline-seconds``) and are extrapolated linearly, to 30 s for the episode.  Library
timings are warm (compiled first) and the best of ``repeats``.

This VM's speed moves by up to 1.7x from one hour to the next (README, "Speed"), so one run
says little about a target near its figure.  ``--rounds N`` measures everything, baselines
included, N times one round after another and prints each figure's median over the rounds, the
library's range beside it, and the ratios of the medians.

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/residual_suite.py [--batch N] [--quick]
        [--rounds N]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import statistics
import time

import numpy as np
from scipy.integrate import solve_ivp
from tqdm import tqdm

from rover_fdir_env import (
    Fault,
    Scenario,
    ScenarioSampler,
    get_num_threads,
    num_threads,
    simulate,
    simulate_batch,
)
from rover_fdir_env.guidance import N_CONTROLLER_STATES, controller_step_row, reset_controller_row
from rover_fdir_env.invsim import ENCODER_MODULE, IMU_MODULE, NewtonSettings
from rover_fdir_env.model import (
    MAX_SIN_SLIP,
    N_OUTPUTS,
    N_STATES,
    OUTPUT_NAMES,
    sensor_outputs,
    state_derivative,
)
from rover_fdir_env.parameters import RoverParameters
from rover_fdir_env.residuals import ResidualSuite, SuiteConfig
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.simulation import DiagnosedRover
from rover_fdir_env.timing import KERNEL_STEP
from training.presets import TRAIN_SAMPLER

ROBUST = SuiteConfig.for_measurements(True)
ROBUST_UNFITTED = dataclasses.replace(ROBUST, fit_nominal=False)

EPISODE = 30.0
IVP = {"method": "RK45", "rtol": 1e-10, "atol": 1e-12}
RATE_STATE = np.array([0, 1, 2, 3, 4, 5, -1, -1, -1, 9, 10, 11, 16, 17, 18, 19])
PAPER_FAULTS = (
    (),
    (Fault("output", "accel_x", 0.5, onset=15.0),),
    (Fault("input", "voltage_left", 1.0, onset=15.0),),
    (Fault("process", "torque_left", 0.05, onset=15.0),),
)


# ---------------------------------------------------------------------------------- baseline


class Baseline:
    """One env: truth, forward model and Genisa InvSim, stepped the way a user without this
    library would: Python per step, one rover at a time.  Subclasses say how a 10 ms step is
    integrated and where the right-hand side comes from."""

    name = "baseline"

    def __init__(self, fault_onset: float, fault_magnitude: float = 1.0) -> None:
        self.parameters = RoverParameters()
        self.p = self.parameters.to_vector()
        self.settings = NewtonSettings()
        self.modules = (IMU_MODULE, ENCODER_MODULE)
        self.onset, self.magnitude = fault_onset, fault_magnitude  # input.voltage_left step
        scenario = Scenario()
        self.waypoints = np.asarray(scenario.waypoints, float)
        self.gains = scenario.controller.to_vector()
        self.truth = np.zeros(N_STATES)
        self.forward = np.zeros(N_STATES)
        self.module_states = [np.zeros(N_STATES) for _ in self.modules]
        self.module_voltages = [np.zeros(2) for _ in self.modules]
        self.controller = np.zeros(N_CONTROLLER_STATES)
        reset_controller_row(0.0, self.controller)
        self.measured = self.outputs(self.truth)
        self.integrations = 0
        self.truth_seconds = 0.0
        self.suite_seconds = 0.0

    def derivative(self, state: np.ndarray, voltages: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def outputs(self, state: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def integrate(self, state: np.ndarray, voltages: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def quantities(self, state: np.ndarray, voltages: np.ndarray, module) -> np.ndarray:
        """The module's driving quantities (its definition, from the outputs and the RHS)."""
        outputs = self.outputs(state)
        derivative = self.derivative(state, voltages)
        out = np.empty(2)
        for j, (channel, order, gain) in enumerate(
            zip(module.channels, module.orders, module.feedback_gains, strict=True)
        ):
            c = OUTPUT_NAMES.index(channel)
            out[j] = outputs[c] if order == 0 else derivative[RATE_STATE[c]] + gain * outputs[c]
        return out

    def genisa(self, state, guess, target, module):
        """Damped Newton-Raphson with a forward-difference Jacobian at every iteration."""
        s = self.settings
        voltage = np.array(guess, float)
        for _ in range(s.max_iterations):
            next_state = self.integrate(state, voltage)
            mismatch = self.quantities(next_state, voltage, module) - target
            jac = np.empty((2, 2))
            for j in range(2):
                probe = voltage.copy()
                probe[j] += s.difference_step
                probed = self.quantities(self.integrate(state, probe), probe, module) - target
                jac[:, j] = (probed - mismatch) / s.difference_step
            delta = np.linalg.solve(jac, mismatch)
            size = np.abs(delta).max()
            if size > s.max_step:
                delta *= s.max_step / size
            voltage = np.clip(voltage - delta, -s.input_bound, s.input_bound)
            if size <= s.tolerance:
                break
        return voltage, self.integrate(state, voltage)

    def step(self, k: int) -> np.ndarray:
        t0 = time.perf_counter()
        command = np.empty(2)
        controller_step_row(
            self.measured,
            self.waypoints,
            len(self.waypoints),
            self.gains,
            self.p,
            KERNEL_STEP,
            self.controller,
            command,
        )
        applied = command.copy()
        if k * KERNEL_STEP >= self.onset:
            applied[0] += self.magnitude
        self.truth = self.integrate(self.truth, applied)
        self.measured = self.outputs(self.truth)
        derivative = self.derivative(self.truth, applied)
        rates = np.where(RATE_STATE >= 0, derivative[np.maximum(RATE_STATE, 0)], np.nan)
        t1 = time.perf_counter()
        # The residual suite's work: forward model and the InvSim modules.
        self.forward = self.integrate(self.forward, command)
        estimates = []
        for m, module in enumerate(self.modules):
            target = np.empty(2)
            for j, (channel, order, gain) in enumerate(
                zip(module.channels, module.orders, module.feedback_gains, strict=True)
            ):
                c = OUTPUT_NAMES.index(channel)
                target[j] = self.measured[c] if order == 0 else rates[c] + gain * self.measured[c]
            voltage, state = self.genisa(
                self.module_states[m], self.module_voltages[m], target, module
            )
            self.module_voltages[m], self.module_states[m] = voltage, state
            estimates.append(voltage - command)  # the input residuals
        t2 = time.perf_counter()
        self.truth_seconds += t1 - t0
        self.suite_seconds += t2 - t1
        return np.array(estimates)


class ScipyBaseline(Baseline):
    """The accuracy reference: the library's right-hand side (``model.state_derivative``, no
    second copy of the equations) integrated over every 10 ms by ``solve_ivp`` at tight
    tolerance."""

    name = "solve_ivp"

    def derivative(self, state, voltages):
        return state_derivative(state[None], np.asarray(voltages, float)[None], self.p)[0]

    def outputs(self, state):
        return sensor_outputs(state[None], self.p)[0]

    def integrate(self, state, voltages):
        self.integrations += 1
        v = np.asarray(voltages, float)[None, :]

        def rhs(t, x):
            return state_derivative(x[None, :], v, self.p)[0]

        return solve_ivp(rhs, (0.0, KERNEL_STEP), state, **IVP).y[:, -1]


class NumpyBaseline(Baseline):
    """What a careful user writes without this library: the model's equations (paper eqs 9-22,
    as ``rover_fdir_env.model`` states them) in plain numpy, one fixed RK4 step per 10 ms."""

    name = "numpy RK4"

    def body_force(self, state: np.ndarray) -> tuple[float, float, float, np.ndarray]:
        """Surge and sway force [N], yaw moment [N m] and the four wheel torques [N m]."""
        p = self.parameters
        u, v, w = state[6:9]
        current = state[12:16]
        torque = p.torque_constant * current * (p.efficiency_slope * current + p.efficiency_offset)
        speed = math.sqrt(u * u + v * v + w * w)
        sin_slip = float(np.clip(v / speed, -MAX_SIN_SLIP, MAX_SIN_SLIP)) if speed > 1e-6 else 0.0
        cos_slip = math.sqrt(1.0 - sin_slip * sin_slip)
        weight = p.mass * p.gravity
        drag = 0.5 * p.air_density * p.drag_coefficient * speed
        propulsion = torque.sum() / p.wheel_radius
        force_x = propulsion * cos_slip - drag * p.area_x * u - weight * p.friction_surge * u
        force_y = propulsion * sin_slip - drag * p.area_y * v - weight * p.friction_sway * v
        yaw_torque = torque[0] + torque[1] - torque[2] - torque[3]
        moment_z = (
            p.wheel_moment_arm * yaw_torque / p.wheel_radius
            - weight * p.wheel_moment_arm * p.friction_yaw * state[11]
        )
        return force_x, force_y, moment_z, torque

    def derivative(self, state, voltages):
        p = self.parameters
        roll, pitch, yaw = state[3:6]
        u, v, w = state[6:9]
        roll_rate, pitch_rate, yaw_rate = state[9:12]
        force_x, force_y, moment_z, _ = self.body_force(state)
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        body_to_world = np.array(
            [
                [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                [-sp, sr * cp, cr * cp],
            ]
        )
        derivative = np.zeros(N_STATES)
        derivative[0:3] = body_to_world @ state[6:9]
        derivative[5] = (sr * pitch_rate + cr * yaw_rate) / cp  # roll, pitch held by the ground
        derivative[6] = force_x / p.mass - (pitch_rate * w - yaw_rate * v)
        derivative[7] = force_y / p.mass - (yaw_rate * u - roll_rate * w)
        derivative[11] = (
            moment_z - (p.inertia_yy - p.inertia_xx) * roll_rate * pitch_rate
        ) / p.inertia_zz
        side = np.repeat(np.asarray(voltages, float), 2)  # left, left, right, right
        current, speed = state[12:16], state[16:20]
        derivative[12:16] = (
            side - p.resistance * current - p.back_emf_constant * speed
        ) / p.inductance
        damping = p.viscous_friction + p.base_friction
        derivative[16:20] = (p.torque_constant * current - damping * speed) / p.motor_inertia
        return derivative

    def outputs(self, state):
        p = self.parameters
        force_x, force_y, _, _ = self.body_force(state)
        roll, pitch = state[3], state[4]
        accel = (
            force_x / p.mass + p.gravity * math.sin(pitch),
            force_y / p.mass - p.gravity * math.sin(roll) * math.cos(pitch),
            -p.gravity * math.cos(roll) * math.cos(pitch),
        )
        return np.concatenate([state[0:6], accel, state[9:12], state[16:20]])

    def integrate(self, state, voltages):
        self.integrations += 1
        h = KERNEL_STEP
        k1 = self.derivative(state, voltages)
        k2 = self.derivative(state + 0.5 * h * k1, voltages)
        k3 = self.derivative(state + 0.5 * h * k2, voltages)
        k4 = self.derivative(state + h * k3, voltages)
        return state + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# ------------------------------------------------------------------------------------- timing


def best_of(repeats: int, function) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def batch_scenarios(n: int, duration: float) -> list[Scenario]:
    scenarios = []
    for i in range(n):
        faults = tuple(f for f in PAPER_FAULTS[i % len(PAPER_FAULTS)] if f.onset < duration)
        scenarios.append(Scenario(faults=faults, duration=duration, seed=i))
    return scenarios


def suite_step_time(
    n_envs: int, n_steps: int, repeats: int, config: SuiteConfig | None = None
) -> float:
    """Seconds per 10 ms suite step per env, on measurements recorded beforehand.

    ``config``: the paper's suite by default; the robust one's timing includes its first second
    of motor identification."""
    scenarios = batch_scenarios(n_envs, n_steps * KERNEL_STEP + 1.0)
    rovers = RoverBatch(scenarios)
    x0, y0 = rovers.states.copy(), rovers.measured_outputs.copy()
    measured = rovers.advance(n_steps)
    suite = ResidualSuite(config or SuiteConfig(), n_envs=n_envs)

    def run():
        suite.reset(x0, y0)
        suite.advance(measured.inputs, measured.outputs, measured.rates)

    run()  # compile / warm
    return best_of(repeats, run) / (n_envs * n_steps)


def training_scenarios(n: int) -> list[Scenario]:
    """What the env and the benchmark's training run on: the training sampler's 30 s scenarios
    (noise, +-5 % mismatch, loads on 20 %, random paths)."""
    sampler = ScenarioSampler(TRAIN_SAMPLER)
    return [sampler.sample(i) for i in range(n)]


def env_step_time(
    n_envs: int, n_steps: int, repeats: int, steps_per_call: int = 10, realistic: bool = False
) -> float:
    """Seconds per 10 ms env-step of the whole closed loop: controller, faulted true rover,
    sensors, forward model and both InvSim modules (``DiagnosedRover.advance``), called a
    0.1 s decision period at a time as the vector env does.  The paper's suite on exact
    scenarios, or with ``realistic`` the training sampler's scenarios and the robust suite."""
    calls = max(1, n_steps // steps_per_call)
    duration = (repeats + 1) * calls * steps_per_call * KERNEL_STEP
    if realistic:
        if duration > TRAIN_SAMPLER.duration:
            raise ValueError(
                f"the timing needs {duration:g} s of episode; the training scenarios last "
                f"{TRAIN_SAMPLER.duration:g} s"
            )
        rover = DiagnosedRover(training_scenarios(n_envs), ROBUST)
    else:
        rover = DiagnosedRover(batch_scenarios(n_envs, duration), SuiteConfig())
    rover.advance(steps_per_call)  # its buffers

    def run():
        for _ in range(calls):
            rover.advance(steps_per_call)

    return best_of(repeats, run) / (n_envs * calls * steps_per_call)


def batch_bytes(n_envs: int, decision_steps: int = 10) -> tuple[float, float]:
    """Bytes per env: the batch state that persists between calls (every array of the rovers
    and their robust suite, without the noise drawn ahead, which is capped for the whole batch),
    and the buffers one call of ``decision_steps`` steps returns."""
    rover = DiagnosedRover(batch_scenarios(n_envs, 1.0), ROBUST)
    persistent = sum(
        a.nbytes
        for part in (rover.rovers, rover.suite)
        for a in vars(part).values()
        if isinstance(a, np.ndarray)
    )
    measured, result = rover.advance(
        decision_steps, mean_block=decision_steps, every_state=False
    )  # as the env
    returned = sum(a.nbytes for a in vars(measured).values()) + sum(
        a.nbytes for a in vars(result).values() if isinstance(a, np.ndarray)
    )
    return persistent / n_envs, returned / n_envs


def run_baseline(baseline: Baseline, n_steps: int) -> tuple[np.ndarray, float]:
    """The baseline's input residuals over ``n_steps`` and its wall time per step."""
    start = time.perf_counter()
    residuals = np.array([baseline.step(k) for k in range(n_steps)])
    return residuals, (time.perf_counter() - start) / n_steps


BASELINES = ("numpy RK4", "solve_ivp")


def measure_round(batch: int, steps: int, repeats: int, onset: float, n_base: int) -> dict:
    """One round of every timing, the library's (seconds per episode or per env-step) and the
    baselines' (``"<name>/step"`` and ``"<name>/suite"`` per step, and how closely their input
    residuals agree with the library's, ``"<name>/agreement"`` [V])."""
    paper = [Fault("input", "voltage_left", 1.0, onset=15.0)]
    timings = {"single": best_of(repeats, lambda: simulate(paper, duration=EPISODE))}
    with num_threads(1):
        timings["single_serial"] = best_of(repeats, lambda: simulate(paper, duration=EPISODE))

    # A batch of whole episodes (simulate_batch: kernels and the Run records).
    start = time.perf_counter()
    runs = simulate_batch(batch_scenarios(batch, EPISODE))
    timings["batch"] = (time.perf_counter() - start) / (batch * EPISODE / KERNEL_STEP)
    assert all(np.isfinite(r.residuals).all() for r in runs)
    del runs

    # The closed loop and its suite per env-step, and the suite alone; the robust suite over
    # 10 s, so that its nominal fit (ready at 4.5 s) is most of the time.
    for suffix in ("many", "one"):
        with num_threads(1) if suffix == "one" else contextlib.nullcontext():
            suite_envs = batch if suffix == "many" else 1
            timings[f"env_{suffix}"] = env_step_time(batch, steps, repeats)
            timings[f"realistic_{suffix}"] = env_step_time(batch, steps, repeats, realistic=True)
            timings[f"suite_{suffix}"] = suite_step_time(suite_envs, steps, repeats)
            timings[f"robust_{suffix}"] = suite_step_time(suite_envs, 1000, repeats, ROBUST)
            timings[f"unfitted_{suffix}"] = suite_step_time(
                suite_envs, 1000, repeats, ROBUST_UNFITTED
            )

    # Baselines: a short stretch, with the input fault halfway, checked against the library.
    reference = simulate(
        [Fault("input", "voltage_left", 1.0, onset=onset)], duration=n_base * KERNEL_STEP
    )
    names = ("input.voltage_left:invsim_imu-measured", "input.voltage_left:invsim_encoder-measured")
    for baseline in (NumpyBaseline(fault_onset=onset), ScipyBaseline(fault_onset=onset)):
        residuals, timings[f"{baseline.name}/step"] = run_baseline(baseline, n_base)
        timings[f"{baseline.name}/suite"] = baseline.suite_seconds / n_base
        timings[f"{baseline.name}/integrations"] = baseline.integrations / n_base
        timings[f"{baseline.name}/agreement"] = max(
            np.abs(residuals[:, m, 0] - reference.residual(name)).max()
            for m, name in enumerate(names)
        )
    return timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--batch", type=int, default=1024, help="episodes in the batch (default 1024)"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smaller everything: batch 64, 0.5 s of baseline, one repeat",
    )
    parser.add_argument(
        "--baseline-seconds",
        type=float,
        default=None,
        help="simulated seconds of the baselines (default 2, quick 0.5)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="measure everything this many times, one round after another, and print each "
        "figure's median and range over the rounds (default 1)",
    )
    args = parser.parse_args()
    batch = 64 if args.quick and args.batch == 1024 else args.batch
    if batch < 1:
        parser.error("--batch must be >= 1")
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    baseline_seconds = args.baseline_seconds or (0.5 if args.quick else 2.0)
    repeats = 1 if args.quick else 3
    threads = get_num_threads()

    print("rover-fdir residual-suite benchmark")
    # Warm up every kernel the timings use.
    t = time.perf_counter()
    simulate([Fault("input", "voltage_left", 1.0, onset=0.5)], duration=1.0)
    simulate_batch(batch_scenarios(2, 1.0))
    suite_step_time(2, 10, 1)
    suite_step_time(2, 10, 1, ROBUST)
    NumpyBaseline(fault_onset=1.0).step(0)  # the compiled controller the baselines call
    print(f"  compile / warm-up: {time.perf_counter() - t:.1f} s (not counted)")
    print(
        f"  kernel threads: {threads} (NUMBA_NUM_THREADS="
        f"{os.environ.get('NUMBA_NUM_THREADS', 'unset')}), CPUs visible: {os.cpu_count()}, "
        f"load average {os.getloadavg()[0]:.2f}"
    )

    steps = 200 if args.quick else 500
    onset = round(baseline_seconds / 2, 2)
    n_base = int(round(baseline_seconds / KERNEL_STEP))
    rounds = [
        measure_round(batch, steps, repeats, onset, n_base)
        for _ in tqdm(range(args.rounds), desc="rounds", disable=args.rounds == 1)
    ]
    median = {key: statistics.median(r[key] for r in rounds) for key in rounds[0]}
    persistent_bytes, returned_bytes = batch_bytes(min(batch, 256))

    def figures(key: str, kind: str) -> tuple[float, ...]:
        """(library, range, numpy, ratio, solve_ivp, ratio) over the rounds: medians; the
        library's in us per step or ms per episode, its range over the rounds in the same unit."""
        scale, base_scale = (1e3, EPISODE / KERNEL_STEP * 1e3) if kind == "episode" else (1e6, 1e6)
        library = [r[key] for r in rounds]
        row = [median[key] * scale, min(library) * scale, max(library) * scale]
        for baseline in BASELINES:
            base = median[f"{baseline}/{'suite' if kind == 'suite' else 'step'}"]
            row += [base * base_scale, base * base_scale / (median[key] * scale)]
        return tuple(row)

    rows = [
        (f"one 30 s episode, simulate(), {threads} thr [ms]", *figures("single", "episode")),
        ("one 30 s episode, simulate(), 1 thread [ms]", *figures("single_serial", "episode")),
        (f"batch {batch} x 30 s, per env-step, {threads} thr [us]", *figures("batch", "env")),
        (f"env-step, {batch} envs, {threads} threads [us]", *figures("env_many", "env")),
        (f"env-step, {batch} envs, 1 thread [us]", *figures("env_one", "env")),
        (
            f"  training sampler, robust suite, {threads} thr [us]",
            *figures("realistic_many", "env"),
        ),
        ("  training sampler, robust suite, 1 thread [us]", *figures("realistic_one", "env")),
        ("suite step, 1 env, 1 thread [us]", *figures("suite_one", "suite")),
        (f"suite step, {batch} envs, {threads} threads [us]", *figures("suite_many", "suite")),
        ("robust suite step, 1 env, 1 thread [us]", *figures("robust_one", "suite")),
        (f"robust suite step, {batch} envs, {threads} thr [us]", *figures("robust_many", "suite")),
        ("  the same without its nominal fit, 1 env [us]", *figures("unfitted_one", "suite")),
        (f"  the same without the fit, {batch} envs [us]", *figures("unfitted_many", "suite")),
    ]
    several = args.rounds > 1
    print()
    print(
        f"  {'measure':<46} {'library':>9} {'range' if several else '':>15} {'numpy RK4':>11} "
        f"{'ratio':>8} {'solve_ivp':>11} {'ratio':>9}"
    )
    print(f"  {'-' * 46} {'-' * 9} {'-' * 15} {'-' * 11} {'-' * 8} {'-' * 11} {'-' * 9}")
    for label, library, low, high, numpy_base, numpy_ratio, ivp_base, ivp_ratio in rows:
        span = f"{low:.4g}-{high:.4g}" if several else ""
        print(
            f"  {label:<46} {library:>9.4g} {span:>15} {numpy_base:>11.4g} {numpy_ratio:>7.3g}x "
            f"{ivp_base:>11.4g} {ivp_ratio:>8.3g}x"
        )
    print()
    print(
        "  env-step: controller, faulted true rover, sensors, forward model and both InvSim "
        f"modules (DiagnosedRover.advance, {steps} steps"
    )
    print(f"            in 0.1 s calls, best of {repeats}), the paper's suite on exact scenarios;")
    print(
        "            training sampler: noise, mismatch, loads, random paths and the robust suite "
        "(the env's default)"
    )
    print("  suite step: forward model and both InvSim modules on recorded measurements")
    noise_ahead = 10 * N_OUTPUTS * 8  # a noisy env's normals for one 0.1 s call, at the least
    print(
        f"  memory: {persistent_bytes:,.0f} bytes per env of batch state, {returned_bytes:,.0f} "
        f"per env returned by a 0.1 s call, noise drawn ahead up to 32 MiB a batch (at least "
        f"{noise_ahead:,} per env); 100,000 envs: "
        f"{(persistent_bytes + returned_bytes + noise_ahead) * 1e5 / 2**30:.2f} GiB"
    )
    for name in BASELINES:
        print(
            f"  baseline {name}: {n_base} steps ({baseline_seconds:g} simulated s, input fault at "
            f"{onset:g} s), {median[name + '/step'] * 1e3:.2f} ms per step "
            f"({median[name + '/suite'] * 1e3:.2f} suite), "
            f"{median[name + '/integrations']:.1f} integrations per step; input residuals agree "
            f"with the library to {max(r[name + '/agreement'] for r in rounds):.1e} V"
        )
    print(
        "  ratio = baseline time / library time (higher is better for the library); baseline "
        "episodes are extrapolated from their per-step time"
    )
    print(
        f"  load average at the end: {os.getloadavg()[0]:.2f} (timings are wall clock: other work "
        "on the machine slows them, the threaded kernels most)"
    )


if __name__ == "__main__":
    main()
