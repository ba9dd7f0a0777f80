"""Benchmark: the compiled closed loop + residual suite against a scipy solve_ivp baseline.

Prints, each beside a baseline on the same model in the same process, with the ratio:

* simulated seconds per wall second for one 30 s episode (``simulate``);
* simulated env-seconds per wall second for a batch of episodes (``simulate_batch``, 1024 by
  default);
* the time of one 10 ms residual-suite step per env, in microseconds (``ResidualSuite.advance``
  on recorded measurements: forward model + both Genisa InvSim modules + the residual table).

Baseline: the same right-hand side (``model.state_derivative`` for one env, no second copy of
the equations) stepped by ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-10, atol 1e-12, the test
suite's reference settings) over every 10 ms step: once for the true rover, once for the forward
model, and, for each InvSim module, inside a damped Newton-Raphson on the held voltages with a
forward-difference Jacobian (each evaluation one solve_ivp integration).  The controller is the
library's compiled one.  The baseline runs only a short stretch (``--baseline-seconds``) and is
extrapolated linearly: to 30 s for the episode, and to the batch by running its envs one after
another (solve_ivp has no batch axis).  All library timings are warm (compiled first).

    NUMBA_NUM_THREADS=2 .venv/bin/python benchmarks/residual_suite.py [--batch N] [--quick]
"""

from __future__ import annotations

import argparse
import os
import time

import numba
import numpy as np
from scipy.integrate import solve_ivp

from rover_fdir_env import Fault, Scenario, simulate, simulate_batch
from rover_fdir_env.guidance import N_CONTROLLER_STATES, controller_step_row, reset_controller_row
from rover_fdir_env.invsim import ENCODER_MODULE, IMU_MODULE, NewtonSettings
from rover_fdir_env.model import N_STATES, OUTPUT_NAMES, sensor_outputs, state_derivative
from rover_fdir_env.parameters import RoverParameters
from rover_fdir_env.residuals import ResidualSuite, SuiteConfig
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.timing import KERNEL_STEP

ROBUST = SuiteConfig.for_measurements(True)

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


class ScipyBaseline:
    """One env: truth, forward model and Genisa InvSim, every integration by solve_ivp."""

    def __init__(self, fault_onset: float, fault_magnitude: float = 1.0) -> None:
        self.p = RoverParameters().to_vector()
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
        self.measured = sensor_outputs(self.truth[None], self.p)[0]
        self.ivp_calls = 0
        self.truth_seconds = 0.0
        self.suite_seconds = 0.0

    def integrate(self, state: np.ndarray, voltages: np.ndarray) -> np.ndarray:
        """One 10 ms step under held voltages, by solve_ivp on the library's right-hand side."""
        self.ivp_calls += 1
        v = np.asarray(voltages, float)[None, :]

        def rhs(t, x):
            return state_derivative(x[None, :], v, self.p)[0]

        return solve_ivp(rhs, (0.0, KERNEL_STEP), state, **IVP).y[:, -1]

    def quantities(self, state: np.ndarray, voltages: np.ndarray, module) -> np.ndarray:
        """The module's driving quantities (its definition, from the library's outputs/RHS)."""
        outputs = sensor_outputs(state[None], self.p)[0]
        derivative = state_derivative(state[None], np.asarray(voltages, float)[None], self.p)[0]
        out = np.empty(2)
        for j, (channel, order, gain) in enumerate(
            zip(module.channels, module.orders, module.feedback_gains, strict=True)
        ):
            c = OUTPUT_NAMES.index(channel)
            out[j] = outputs[c] if order == 0 else derivative[RATE_STATE[c]] + gain * outputs[c]
        return out

    def genisa(self, state, guess, target, module):
        """Damped Newton-Raphson with a forward-difference Jacobian; integrations by solve_ivp."""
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
        self.measured = sensor_outputs(self.truth[None], self.p)[0]
        derivative = state_derivative(self.truth[None], applied[None], self.p)[0]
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
        help="simulated seconds of the solve_ivp baseline (default 2, quick 0.5)",
    )
    args = parser.parse_args()
    batch = 64 if args.quick and args.batch == 1024 else args.batch
    if batch < 1:
        parser.error("--batch must be >= 1")
    baseline_seconds = args.baseline_seconds or (0.5 if args.quick else 2.0)
    repeats = 1 if args.quick else 3

    print("rover-fdir residual-suite benchmark")
    # Warm up every kernel the timings use.
    t = time.perf_counter()
    simulate([Fault("input", "voltage_left", 1.0, onset=0.5)], duration=1.0)
    simulate_batch(batch_scenarios(2, 1.0))
    suite_step_time(2, 10, 1)
    suite_step_time(2, 10, 1, ROBUST)
    print(f"  compile / warm-up: {time.perf_counter() - t:.1f} s (not counted)")
    print(
        f"  numba threads: {numba.get_num_threads()} (NUMBA_NUM_THREADS="
        f"{os.environ.get('NUMBA_NUM_THREADS', 'unset')}, layer {numba.threading_layer()}), "
        f"CPUs visible: {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}"
    )

    # Library: one episode.
    paper = [Fault("input", "voltage_left", 1.0, onset=15.0)]
    single = best_of(repeats, lambda: simulate(paper, duration=EPISODE))
    single_rate = EPISODE / single
    threads = numba.get_num_threads()
    numba.set_num_threads(1)  # one env cannot use more: time it without the parallel overhead
    single_serial = best_of(repeats, lambda: simulate(paper, duration=EPISODE))
    numba.set_num_threads(threads)

    # Library: a batch.
    start = time.perf_counter()
    runs = simulate_batch(batch_scenarios(batch, EPISODE))
    batch_wall = time.perf_counter() - start
    assert all(np.isfinite(r.residuals).all() for r in runs)
    del runs
    batch_rate = batch * EPISODE / batch_wall

    # Library: suite step per env.
    steps = 200 if args.quick else 500
    numba.set_num_threads(1)
    suite_one = suite_step_time(1, steps, repeats)
    numba.set_num_threads(threads)
    suite_many = suite_step_time(batch, steps, repeats)
    numba.set_num_threads(1)
    robust_one = suite_step_time(1, steps, repeats, ROBUST)
    numba.set_num_threads(threads)
    robust_many = suite_step_time(batch, steps, repeats, ROBUST)

    # Baseline: a short stretch, with the input fault halfway, checked against the library.
    onset = round(baseline_seconds / 2, 2)
    baseline = ScipyBaseline(fault_onset=onset)
    n_base = int(round(baseline_seconds / KERNEL_STEP))
    start = time.perf_counter()
    residuals = np.array([baseline.step(k) for k in range(n_base)])
    base_wall = time.perf_counter() - start
    base_step = base_wall / n_base
    base_suite_step = baseline.suite_seconds / n_base
    reference = simulate(
        [Fault("input", "voltage_left", 1.0, onset=onset)], duration=n_base * KERNEL_STEP
    )
    agreement = max(
        np.abs(
            residuals[:, 0, 0] - reference.residual("input.voltage_left:invsim_imu-measured")
        ).max(),
        np.abs(
            residuals[:, 1, 0] - reference.residual("input.voltage_left:invsim_encoder-measured")
        ).max(),
    )
    base_rate = KERNEL_STEP / base_step

    rows = [
        (f"one 30 s episode, {threads} threads [sim s / wall s]", single_rate, base_rate),
        ("one 30 s episode, 1 thread [sim s / wall s]", EPISODE / single_serial, base_rate),
        (f"batch of {batch} x 30 s, {threads} thr [env sim s / wall s]", batch_rate, base_rate),
        ("suite step per env, 1 env, 1 thread [us]", suite_one * 1e6, base_suite_step * 1e6),
        (
            f"suite step per env, {batch} envs, {threads} threads [us]",
            suite_many * 1e6,
            base_suite_step * 1e6,
        ),
        ("robust suite step per env, 1 env, 1 thread [us]", robust_one * 1e6, suite_one * 1e6),
        (
            f"robust suite step per env, {batch} envs, {threads} thr [us]",
            robust_many * 1e6,
            suite_many * 1e6,
        ),
    ]
    print()
    print(f"  {'measure':<48} {'library':>12} {'baseline':>14} {'ratio':>10}")
    print(f"  {'-' * 48} {'-' * 12} {'-' * 14} {'-' * 10}")
    for label, library, base in rows:
        ratio = library / base if "wall s" in label else base / library
        print(f"  {label:<48} {library:>12.4g} {base:>14.4g} {ratio:>9.3g}x")
    print()
    print(
        f"  library: one episode {single * 1e3:.1f} ms wall "
        f"({single_serial * 1e3:.1f} ms on 1 thread, "
        f"best of {repeats}); batch {batch_wall:.2f} s "
        f"wall; suite steps timed over {steps} recorded steps (best of {repeats})"
    )
    print(
        f"  baseline: solve_ivp RK45 rtol 1e-10 atol 1e-12 on model.state_derivative; "
        f"{n_base} steps "
        f"({baseline_seconds:g} simulated s, input fault at {onset:g} s) took {base_wall:.1f} s, "
        f"{baseline.ivp_calls / n_base:.1f} solve_ivp calls per step"
    )
    print(
        f"            truth {baseline.truth_seconds / n_base * 1e3:.2f} ms + suite "
        f"{base_suite_step * 1e3:.2f} ms per step; EXTRAPOLATED linearly to 30 s and, "
        "env after env, "
        "to the batch"
    )
    print("  ratio = library speed / baseline speed (higher is better for the library)")
    print(
        "  robust suite rows: the baseline is the paper's suite in this run (ratio < 1: slower); "
        "its suite runs the noisy episodes (SuiteConfig.for_measurements)"
    )
    print(
        f"  check: baseline vs library input residuals agree to {agreement:.1e} V over the stretch"
    )
    print(
        f"  load average at the end: {os.getloadavg()[0]:.2f} (timings are wall clock: other work "
        "on the machine slows them, the parallel kernels most)"
    )


if __name__ == "__main__":
    main()
