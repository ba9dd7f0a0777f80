"""A cold start compiles the suite and the rover in two helper processes: a fresh process with
an empty cache gets both from them, loads them, and simulates exactly what a warm one does; the
helpers start only on a cold start, once, and never themselves start helpers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from types import SimpleNamespace

import numba
import numpy as np
import pytest

from rover_fdir_env import cold_start, simulate
from rover_fdir_env.cold_start import compile_closed_loop, is_cold

COLD_RUN = """
import json, sys
import numpy as np
from rover_fdir_env import simulate
from rover_fdir_env.simulation import compile_kernels
from rover_fdir_env.residuals import advance_suite
from rover_fdir_env.rover import advance_rovers

cold = compile_kernels()
run = simulate(duration=2.0)
np.save(sys.argv[1], run.residuals)
print(json.dumps({
    "cold": cold,
    "suite_cache_hits": sum(advance_suite.stats.cache_hits.values()),
    "rover_cache_hits": sum(advance_rovers.stats.cache_hits.values()),
    "misses": sum(advance_suite.stats.cache_misses.values())
    + sum(advance_rovers.stats.cache_misses.values()),
    "warm_after": not compile_kernels(),
}))
"""


def test_a_cold_start_loads_what_two_helpers_compiled(tmp_path) -> None:
    """``compile_kernels`` (``rover-fdir compile``) in a fresh process with an empty cache: the
    suite's and the rovers' kernels are cache hits there (the helpers wrote them; a miss would
    mean it compiled them itself), a second call finds them compiled, and the residuals are a
    warm process's bit for bit."""
    environment = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    environment.pop("ROVER_FDIR_PARALLEL_COMPILE", None)
    out = tmp_path / "residuals.npy"
    result = subprocess.run(
        [sys.executable, "-c", COLD_RUN, str(out)],
        env=environment,
        capture_output=True,
        text=True,
        check=True,
    )
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report == {
        "cold": True,
        "suite_cache_hits": 1,
        "rover_cache_hits": 1,
        "misses": 0,
        "warm_after": True,
    }
    np.testing.assert_array_equal(np.load(out), simulate(duration=2.0).residuals)


class Helpers:
    """Stands in for ``subprocess.Popen``: records each helper; ``hang`` makes waits time out."""

    def __init__(self, hang: bool = False) -> None:
        self.started: list[SimpleNamespace] = []
        self.hang = hang

    def __call__(self, command, env, stdout, stderr):
        helper = SimpleNamespace(command=command, env=env, killed=False, waits=0)

        def wait(timeout=None):
            helper.waits += 1
            if self.hang and not helper.killed:
                raise subprocess.TimeoutExpired(command, timeout)

        def kill():
            helper.killed = True

        helper.wait, helper.kill = wait, kill
        self.started.append(helper)
        return helper


def _shell(tmp_path, cached: bool = False, compiled: bool = False) -> SimpleNamespace:
    """A dispatcher-like object whose cache index exists (``cached``) or not."""
    index = tmp_path / "shell.nbi"
    if cached:
        index.write_text("")
    cache = SimpleNamespace(_cache_file=SimpleNamespace(_index_path=str(index)))
    return SimpleNamespace(_cache=cache, signatures=["sig"] if compiled else [])


@pytest.fixture
def helpers(monkeypatch) -> Helpers:
    recorder = Helpers()
    monkeypatch.setattr(cold_start.subprocess, "Popen", recorder)
    monkeypatch.setattr(cold_start, "_checked", False)
    monkeypatch.delenv("ROVER_FDIR_PARALLEL_COMPILE", raising=False)
    return recorder


def test_a_cold_shell_starts_two_helpers_once(helpers, tmp_path) -> None:
    shell = _shell(tmp_path)
    assert is_cold(shell)
    compile_closed_loop(shell)
    compile_closed_loop(shell)  # once per process
    assert [h.command[-1].split(";")[0] for h in helpers.started] == [
        "from rover_fdir_env.cold_start import compile_suite_kernels",
        "from rover_fdir_env.cold_start import compile_rover_kernels",
    ]
    for helper in helpers.started:
        assert helper.command[0] == sys.executable
        assert helper.env["NUMBA_CACHE_DIR"] == numba.config.CACHE_DIR
        assert helper.env["ROVER_FDIR_PARALLEL_COMPILE"] == "0"  # they start no helpers
        assert helper.waits == 1


@pytest.mark.parametrize("case", ["cached", "compiled", "opted_out", "not_a_dispatcher"])
def test_no_helpers_without_a_cold_start(helpers, tmp_path, monkeypatch, case) -> None:
    shell = {
        "cached": _shell(tmp_path, cached=True),
        "compiled": _shell(tmp_path, compiled=True),
        "opted_out": _shell(tmp_path),
        "not_a_dispatcher": simulate,
    }[case]
    if case == "opted_out":
        monkeypatch.setenv("ROVER_FDIR_PARALLEL_COMPILE", "0")
    compile_closed_loop(shell)
    assert helpers.started == []


def test_one_cold_shell_of_two_starts_the_helpers(helpers, tmp_path) -> None:
    (tmp_path / "warm").mkdir()
    compile_closed_loop(_shell(tmp_path / "warm", cached=True), _shell(tmp_path))
    assert len(helpers.started) == 2


def test_a_hung_helper_is_stopped(helpers, tmp_path) -> None:
    helpers.hang = True
    compile_closed_loop(_shell(tmp_path))
    assert len(helpers.started) == 2 and all(h.killed for h in helpers.started)


def test_the_package_imports_without_the_heavy_libraries_it_does_not_need():
    """``import rover_fdir_env`` (each cold-start helper's first step, and every CLI call's)
    leaves scipy.stats (0.7 s of a 1.4 s import), torch and the training code unimported."""
    heavy = ("scipy.stats", "torch", "stable_baselines3", "training", "classifiers")
    code = f"import sys, rover_fdir_env; print([m for m in {heavy!r} if m in sys.modules])"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "[]"
