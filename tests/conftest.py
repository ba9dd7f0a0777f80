"""Shared fixtures: physics references, and Ray instances for the Ray extra's tests.

The physics helpers here are references, not the code under test: they wrap the library's
right-hand side for ``scipy.integrate.solve_ivp`` and compute the closed-form steady state of a
motor from the published equations (``shared/spec/model.md``).
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from rover_fdir_env import model
from rover_fdir_env.parameters import RoverParameters

from support import answers, free_port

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


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny models: torch's thread pool only costs time on a shared machine (and results then
    do not depend on the core count)."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# --- Ray (the optional extra): fixtures of test_ray_generation.py and test_ray_sweeps.py -------


@pytest.fixture(scope="module")
def ray_instance():
    """A local Ray instance of 2 CPUs for the module; rover-fdir's calls join it."""
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # as rover-fdir's own sessions
    ray.init(
        address="local",  # a new instance, whatever `ray start` left behind on this machine
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=200 * 2**20,
        log_to_driver=False,
        logging_level=logging.WARNING,
    )
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def head_node():
    """An existing cluster, as the README has users start one: ``ray start --head`` (blocking,
    so that SIGTERM stops it and no other Ray on the machine); yields its two addresses."""
    port, client_port = free_port(), free_port()
    head = subprocess.Popen(
        [
            str(Path(sys.executable).with_name("ray")),
            "start",
            "--head",
            f"--port={port}",
            f"--ray-client-server-port={client_port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
            "--block",
        ],  # fmt: skip
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120.0
        while not (answers(port) and answers(client_port)):
            assert head.poll() is None and time.monotonic() < deadline, "ray start failed"
            time.sleep(0.2)
        yield f"127.0.0.1:{port}", f"ray://127.0.0.1:{client_port}"
    finally:
        head.terminate()
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait()
        # what `ray stop` would also remove: the pointer a bare ray.init() follows
        pointer = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
        if pointer.exists() and pointer.read_text().strip().endswith(f":{port}"):
            pointer.unlink()
