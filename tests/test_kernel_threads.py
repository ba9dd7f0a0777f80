"""How the batch kernels run: threads, forks, scratch buffers and the motor-only Genisa step.

Every env is computed by one thread from its own arrays, so results must not depend on the
thread count; the threads are Python's, so a process that has stepped a batch may fork.
"""

from __future__ import annotations

import dataclasses
import pickle
import subprocess
import sys

import numpy as np
import pytest

from rover_fdir_env import (
    Disturbance,
    Fault,
    SamplerConfig,
    ScenarioSampler,
    SensorNoise,
    get_num_threads,
    num_threads,
    set_num_threads,
    simulate_batch,
    simulate_means,
    simulation,
)
from rover_fdir_env.integrators import RK4_SCRATCH_ROWS, motor_rk4_step_row, rk4_step_row
from rover_fdir_env.model import CURRENT, N_STATES
from rover_fdir_env.noise import NormalStreams
from rover_fdir_env.observations import block_means
from rover_fdir_env.parameters import RoverParameters
from rover_fdir_env.residuals import SuiteConfig
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.simulation import DiagnosedRover


def sampled(n: int, duration: float = 2.0) -> list:
    sampler = ScenarioSampler(SamplerConfig(duration=duration, onset=(1.0, duration / 2)))
    return [sampler.sample(100 + i) for i in range(n)]


def test_results_do_not_depend_on_the_thread_count() -> None:
    """Three noisy, mismatched episodes (uneven blocks on two threads) give bit-identical runs
    on one thread and on two."""
    scenarios = sampled(3)
    with num_threads(1):
        serial = simulate_batch(scenarios)
    previous = get_num_threads()
    set_num_threads(2)
    try:
        threaded = simulate_batch(scenarios)
    finally:
        set_num_threads(previous)
    for one, two in zip(serial, threaded, strict=True):
        assert np.array_equal(one.residuals, two.residuals, equal_nan=True)
        assert np.array_equal(one.true_states, two.true_states)
    assert np.abs(serial[0].residuals).max() > 0.0  # the comparison is live


@pytest.mark.parametrize("bad", [0, -2, 1.5, "2"])
def test_set_num_threads_rejects_bad_counts(bad) -> None:
    with pytest.raises(ValueError, match="number of threads must be a positive integer"):
        set_num_threads(bad)
    assert get_num_threads() >= 1


def test_a_process_that_stepped_a_batch_can_fork() -> None:
    """The parent runs the kernels on two threads, then forks a worker that simulates too and
    returns the same residuals (numba's OpenMP layer aborted such children).  A fresh interpreter,
    so the parent's threads are known to have started."""
    script = (
        "import multiprocessing as mp, numpy as np\n"
        "from rover_fdir_env import Scenario, set_num_threads, simulate_batch\n"
        "def run(_):\n"
        "    scenarios = [Scenario(duration=1.0, seed=s) for s in range(3)]\n"
        "    return simulate_batch(scenarios)[2].residuals\n"
        "if __name__ == '__main__':\n"
        "    set_num_threads(2)\n"
        "    parent = run(0)\n"
        "    with mp.get_context('fork').Pool(1) as pool:\n"
        "        child = pool.map(run, [0])[0]\n"
        "    print(np.array_equal(parent, child, equal_nan=True))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "True"


def test_motor_step_equals_the_whole_state_step_on_the_motors() -> None:
    """The motor-only RK4 step Genisa's encoder module iterates with gives the motor states of
    the whole-state step bit for bit, and leaves the other entries alone."""
    rng = np.random.default_rng(4)
    parameters = RoverParameters().to_vector()
    zeros4, zeros6 = np.zeros(4), np.zeros(6)
    scratch = np.empty((RK4_SCRATCH_ROWS, N_STATES))
    for _ in range(20):
        state = rng.normal(size=N_STATES)
        state[2:5] = 0.0
        voltage = rng.uniform(-12.0, 12.0, size=2)
        whole = np.empty(N_STATES)
        rk4_step_row(state, voltage, zeros4, zeros4, zeros6, parameters, 0.01, scratch, whole, 0.0)
        motors = np.full(N_STATES, 7.0)
        motor_rk4_step_row(state, voltage, parameters, 0.01, scratch, motors)
        assert np.array_equal(motors[CURRENT:], whole[CURRENT:])
        assert (motors[:CURRENT] == 7.0).all()
        assert not np.array_equal(whole[CURRENT:], state[CURRENT:])


def test_diagnosed_rover_reuses_its_step_buffers() -> None:
    """``DiagnosedRover.advance`` writes the next call of the same length into the arrays it
    returned (documented), a call of another length into new ones; the standalone parts
    refuse an ``out`` of the wrong size."""
    rover = DiagnosedRover(sampled(2), SuiteConfig.for_measurements(True))
    measured, result = rover.advance(10)
    first = result.residuals.copy()
    again, again_result = rover.advance(10)
    assert again is measured and again_result is result
    assert not np.array_equal(first, result.residuals)  # overwritten by the later steps
    other, _ = rover.advance(5)
    assert other is not measured and other.inputs.shape[1] == 5
    with pytest.raises(ValueError, match="out must hold 3 steps of 2 rovers"):
        rover.rovers.advance(3, out=measured)
    ring = rover.rovers.measurement_buffers(10, every_state=False)  # one row: the last step's
    rover.rovers.advance(10, out=ring)
    ring.true_states = np.empty((2, 4, 20))  # neither every step nor the last one
    with pytest.raises(ValueError, match="out.true_states must hold 1 or 10 steps of 2 rovers"):
        rover.rovers.advance(10, out=ring)
    batch = RoverBatch(sampled(2))
    with pytest.raises(ValueError, match="out must hold 4 steps of 2 envs"):
        rover.suite.advance(
            measured.inputs[:, :4], measured.outputs[:, :4], measured.rates[:, :4], out=result
        )
    assert batch.advance(3).inputs.shape == (2, 3, 2)


@pytest.mark.parametrize(
    "limits",
    [{"max_bytes": 3 * 4 * 16 * 8}, {"max_rows": 4}],  # 4 rows a block, by either bound
)
def test_noise_streams_give_what_each_generator_gives_directly(limits) -> None:
    """Blocks drawn ahead (small here, so calls top them up, outgrow them and restart envs)
    hand out each env's standard normals in the order its own generator gives them, copied
    (``draw``) or in place for every env (``reserve``, what the rover kernel reads), and so does
    a pickled copy, which keeps only each env's unread rows."""
    streams = NormalStreams(3, 16, **limits)
    assert streams.nbytes == 3 * 4 * 16 * 8
    direct = {}
    for env in range(3):
        streams.restart(env, np.random.default_rng(env))
        direct[env] = np.random.default_rng(env)
    calls = [(1, [0, 1, 2]), (3, [0, 2]), (2, "reserve"), (7, [1]), (4, [0, 1, 2]), (5, "reserve")]
    for n_steps, envs in calls:
        if envs == "reserve":
            blocks, first = streams.reserve(n_steps)
            envs = np.arange(3)
            got = np.stack([blocks[e, first[e] : first[e] + n_steps] for e in envs])
        else:
            envs = np.array(envs)
            got = streams.draw(n_steps, envs)
        assert got.shape == (len(envs), n_steps, 16)
        for row, env in enumerate(envs):
            assert np.array_equal(got[row], direct[env].standard_normal((n_steps, 16)))
        if n_steps == 7:  # a restarted env reads its new generator from its first number
            streams.restart(2, np.random.default_rng(99))
            direct[2] = np.random.default_rng(99)
        if n_steps == 3:  # a pickled copy (an RL training state) goes on with the same numbers
            unread = int((streams._end - streams._next).sum())
            streams = pickle.loads(pickle.dumps(streams))
            assert streams._blocks.shape == (3, 4, 16)
            assert int(streams._end.sum()) == unread and not streams._next.any()


def test_a_few_envs_draw_small_noise_blocks() -> None:
    """One env's block is 1,024 rows (128 kB), not the batch budget of 32 MB: 1,024 single
    envs (a ``SyncVectorEnv``) would otherwise draw 32 GB."""
    assert NormalStreams(1, 16).nbytes == 1024 * 16 * 8
    assert NormalStreams(4096, 16).nbytes <= 32 * 2**20


def test_simulate_means_equals_every_step_runs_averaged() -> None:
    """``simulate_means`` (what datasets store) gives bit for bit ``block_means`` of
    ``simulate_batch``'s every-step residuals, across the kernel's chunks (10 and 7 steps a
    block: 605 steps are 60 blocks and 5 left over, or 86 and 3), a trailing part block left
    out; bad blocks are refused."""
    scenarios = sampled(3, duration=6.05)
    runs = simulate_batch(scenarios)
    for block in (10, np.int64(7)):
        means, diverged = simulate_means(scenarios, block)
        assert means.shape == (3, 605 // block, len(runs[0].names))
        for run, mean in zip(runs, means, strict=True):
            assert np.array_equal(block_means(run.residuals, int(block)), mean, equal_nan=True)
        assert not diverged.any() and all(run.divergence_time is None for run in runs)
    for block in (0, 2.5, True, 700):
        with pytest.raises(ValueError, match="block"):
            simulate_means(scenarios, block)


def test_simulate_means_flags_the_runs_that_diverge_even_in_the_trailing_steps() -> None:
    """At a 0.1 s step RK4 cannot hold the motors' electrical dynamics: these runs diverge at
    0.4 s (the first) and 0.5 s (the other two).  Over 0.5 s in blocks of 4 steps, two of them
    diverge only in the fifth step, which no block covers; all three are flagged, as
    ``Run.divergence_time`` sees them."""
    scenarios = [dataclasses.replace(s, duration=0.5, faults=()) for s in sampled(3)]
    runs = simulate_batch(scenarios, dt=0.1)
    assert [run.divergence_time for run in runs] == pytest.approx([0.4, 0.5, 0.5])
    _, diverged = simulate_means(scenarios, 4, dt=0.1)
    assert diverged.tolist() == [True, True, True]


def test_kernel_block_means_equal_the_means_of_every_step() -> None:
    """``mean_block`` (what the env observes) gives bit for bit the means of the 10 ms rows,
    as ``block_means`` computes them offline; a block that does not divide the steps is
    refused."""
    scenarios = sampled(3)
    config = SuiteConfig.for_measurements(True)
    every_step, averaged = DiagnosedRover(scenarios, config), DiagnosedRover(scenarios, config)
    for _ in range(15):
        _, rows = every_step.advance(10)
        _, means = averaged.advance(10, mean_block=5)
        assert means.residuals.shape == (3, 2, rows.residuals.shape[2])
        assert np.array_equal(block_means(rows.residuals, 5), means.residuals, equal_nan=True)
    assert np.abs(means.residuals).max() > 0.0
    with pytest.raises(ValueError, match="mean_block must divide n_steps"):
        averaged.advance(10, mean_block=3)


def test_a_rover_stepped_in_one_call_or_step_by_step_reads_alike() -> None:
    """Within one call each step starts from the rate its readings were computed with (the
    body's first RK4 slope); a call of one step computes it afresh.  The two give the same
    states, readings and rates bit for bit, under sensor noise, a ramped sensor fault, an
    intermittent torque fault and a varying world-frame load."""
    faults = (
        Fault("process", "torque_left", 0.03, onset=0.3, profile="intermittent", period=0.4),
        Fault("output", "gyro_z", 0.02, onset=0.5, profile="ramp", ramp_time=0.6),
    )
    scenario = dataclasses.replace(
        sampled(1)[0],
        faults=faults,
        disturbance=Disturbance(world_force=(0.3, -0.2), variation=0.5, variation_period=0.7),
    )
    whole, stepwise = RoverBatch([scenario]), RoverBatch([scenario])
    at_once = whole.advance(150)
    steps = [stepwise.advance(1) for _ in range(150)]
    for name in ("inputs", "outputs", "rates", "true_states"):
        one_by_one = np.concatenate([getattr(step, name) for step in steps], axis=1)
        assert np.array_equal(getattr(at_once, name), one_by_one, equal_nan=True), name
    assert np.ptp(at_once.true_states[0, :, 5]) > 0.01  # the rover turned: the check is live


def test_public_steps_refuse_buffers_without_signals() -> None:
    """Buffers whose inputs and outputs hold no env are for ``advance_diagnosed`` alone: the rover's
    and the suite's own steps refuse them instead of writing past them."""
    rover = DiagnosedRover(sampled(2), SuiteConfig.for_measurements(True))
    empty = rover.rovers.measurement_buffers(10, keep_signals=False)
    with pytest.raises(ValueError, match="out must hold 10 steps of 2 rovers"):
        rover.rovers.advance(10, out=empty)
    with pytest.raises(ValueError, match=r"inputs must be \(2, K, 2\)"):
        rover.suite.advance(empty.inputs, empty.outputs, empty.rates)


@pytest.mark.parametrize(
    ("noisy", "threads", "block_envs"),
    [(True, 1, 64), (False, 1, 64), (True, 2, 64), (False, 2, 64), (True, 1, 2), (False, 2, 2)],
)
def test_keeping_the_last_state_only_changes_no_result(
    noisy: bool, threads: int, block_envs: int, monkeypatch
) -> None:
    """``every_state=False`` (the vector env's buffers) gives the same residuals, the same last
    true state and the same last Newton diagnostics as every step's arrays, with the derivative
    filter and with exact rates, while the measured signals pass through each thread's scratch
    (none kept), also where a thread's envs step in several blocks that share it
    (``block_envs`` 2 for 3 envs)."""
    monkeypatch.setattr(simulation, "BLOCK_ENVS", block_envs)
    scenarios = (
        sampled(3) if noisy else [dataclasses.replace(s, noise=SensorNoise()) for s in sampled(3)]
    )
    config = SuiteConfig.for_measurements(noisy)
    full, trimmed = DiagnosedRover(scenarios, config), DiagnosedRover(scenarios, config)
    previous = get_num_threads()
    set_num_threads(threads)  # two: uneven blocks, each with its own scratch
    try:
        for _ in range(15):
            every, rows = full.advance(10, mean_block=10)
            last, means = trimmed.advance(10, mean_block=10, every_state=False)
            assert np.array_equal(rows.residuals, means.residuals, equal_nan=True)
            assert last.true_states.shape == (3, 1, N_STATES)
            assert np.array_equal(every.true_states[:, -1:], last.true_states)
            assert np.array_equal(
                every.rates[:, -last.rates.shape[1] :], last.rates, equal_nan=True
            )
            assert last.rates.shape[1] == (1 if noisy else 10)
            assert last.inputs.shape == (0, 10, 2) and last.outputs.shape == (0, 10, 16)
            assert means.diagnostics.shape[:2] == (3, 1)
            assert np.array_equal(rows.diagnostics[:, -1:], means.diagnostics)
    finally:
        set_num_threads(previous)
    assert np.abs(means.residuals).max() > 0.0
    assert np.array_equal(full.suite.last_diagnostics, trimmed.suite.last_diagnostics)
