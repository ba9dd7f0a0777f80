"""Helpers shared by test modules: the command line, folder contents, and the Ray tests'
process and cluster helpers (the Ray fixtures themselves live in ``conftest.py``)."""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time
import tomllib
from pathlib import Path

from rover_fdir_env.residuals import ResidualSuite, SuiteConfig

ROOT = Path(__file__).resolve().parents[1]
_SCRIPT = Path(sys.executable).with_name("rover-fdir")
ROVER_FDIR = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "training.cli"]


NOISY_NAMES = ResidualSuite(SuiteConfig.for_measurements(True)).names
"""Residual names of the suite noisy runs get (the robust one)."""
EXACT_NAMES = ResidualSuite().names
"""Residual names of the paper's suite (exact sensors)."""
N_NOISY = len(NOISY_NAMES)

EASY_FAULTS = {
    "channels": ("output.accel_x", "input.voltage_left", "process.torque_right"),
    "profiles": ("step",),
    "output_magnitude": (2.0, 2.0),
    "input_magnitude": (2.0, 2.0),
    "process_magnitude": (2.0, 2.0),
    "onset": (1.0, 2.0),
    "duration": 5.0,
    "noise_level": 0.0,
    "mismatch_level": 0.0,
    "disturbance_probability": 0.0,
    "no_fault_probability": 0.25,
}
"""``SamplerConfig`` fields of the RL tests' easy problem: large step faults of three classes in
5 s episodes, exact sensors, the nominal rover."""


def files(folder: Path) -> dict[str, bytes]:
    """Every file under a folder (hidden ones included), by relative path, with its bytes."""
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _parent(pid: int) -> int:
    # /proc/PID/stat: "pid (name) state ppid ..."; the name may hold spaces, not ")"
    return int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[1])


def _descends_from_this_process(pid: int) -> bool:
    while pid > 1:
        pid = _parent(pid)
        if pid == os.getpid():
            return True
    return False


def _busy_workers(title: bytes) -> list[int]:
    """Pids of this test's Ray workers running ``title`` now (Ray titles a busy worker after
    its task, ``ray::make_shard``; the workers descend from the raylet this process started)."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if (entry / "cmdline").read_bytes().split(b"\0")[0] == title and (
                _descends_from_this_process(int(entry.name))
            ):
                pids.append(int(entry.name))
        except (OSError, ValueError):
            continue  # gone meanwhile, or not a process
    return pids


def killing_one_worker(title: bytes, work, ready=lambda: True) -> list[int]:
    """Run ``work()`` while a thread SIGKILLs the first worker it catches running ``title``
    once ``ready()`` holds; returns the killed pid (none if it caught none)."""
    killed: list[int] = []
    stop = threading.Event()

    def kill_first() -> None:
        while not stop.is_set():
            busy = _busy_workers(title) if ready() else []
            if busy:
                os.kill(busy[0], signal.SIGKILL)
                killed.append(busy[0])
                return
            time.sleep(0.005)

    killer = threading.Thread(target=kill_first)
    killer.start()
    try:
        work()
    finally:
        stop.set()
        killer.join()
    return killed


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def answers(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
        return True
    except OSError:
        return False


TOML_OF_SUPERVISED_SWEEP = """\
method = "supervised"
samples = 3
metric = "classification_accuracy"
seed = 7
[data]
train_episodes = 24
validation_episodes = 12
[data.sampler]
duration = 10.0
onset = [2.0, 8.0]
[fixed]
epochs = 3
[search]
learning_rate = { loguniform = [1e-3, 1e-2] }
model = { choice = ["cnn", "gru"] }
"""

SUPERVISED_SWEEP = tomllib.loads(TOML_OF_SUPERVISED_SWEEP)
