"""Atomic writes (rover_fdir_env.plumbing): whole files under their names, or nothing."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from rover_fdir_env.plumbing import atomic_path, save_npz, write_text

from support import ROOT, ROVER_FDIR


class Boom(Exception):
    pass


def test_atomic_path_success_renames_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "file.bin"
    with atomic_path(target) as temporary:
        assert temporary.parent == target.parent
        assert temporary != target
        assert not target.exists()  # nothing under the final name while writing
        temporary.write_bytes(b"payload")
    assert target.read_bytes() == b"payload"
    assert sorted(p.name for p in target.parent.iterdir()) == ["file.bin"]


def test_atomic_path_exception_leaves_no_partial_file(tmp_path):
    target = tmp_path / "file.bin"
    with pytest.raises(Boom), atomic_path(target) as temporary:
        temporary.write_bytes(b"half of it")
        raise Boom
    assert list(tmp_path.iterdir()) == []


def test_atomic_path_exception_keeps_the_previous_file(tmp_path):
    target = tmp_path / "file.txt"
    write_text(target, "old\n")
    with pytest.raises(Boom), atomic_path(target) as temporary:
        temporary.write_text("new but unfinished")
        raise Boom
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["file.txt"]


def test_save_npz_round_trips_without_pickle(tmp_path):
    path = tmp_path / "run.npz"
    names = np.array(["a:b-c", "déjà"], dtype=np.str_)
    values = np.arange(6.0).reshape(3, 2)
    save_npz(path, names=names, values=values)
    with np.load(path, allow_pickle=False) as data:
        assert sorted(data.files) == ["names", "values"]
        np.testing.assert_array_equal(data["names"], names)
        np.testing.assert_array_equal(data["values"], values)
    assert [p.name for p in tmp_path.iterdir()] == ["run.npz"]


@pytest.mark.parametrize(
    "bad",
    [np.array(["x", 1], dtype=object), np.array([None, None]), [{"a": 1}]],
    ids=["mixed", "none", "dicts"],
)
def test_save_npz_refuses_object_arrays_and_writes_nothing(tmp_path, bad):
    path = tmp_path / "run.npz"
    with pytest.raises(ValueError, match="'names' has dtype object"):
        save_npz(path, values=np.zeros(3), names=bad)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_files_get_the_umask_mode_not_a_private_one(tmp_path, umask, mode):
    previous = os.umask(umask)
    try:
        write_text(tmp_path / "a.txt", "x")
        save_npz(tmp_path / "b.npz", x=np.zeros(2))
    finally:
        os.umask(previous)
    for name in ("a.txt", "b.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name


def test_every_file_the_cli_writes_is_readable_by_others(tmp_path):
    """umask 022: simulate, paper and generate leave 0644 files (mkstemp alone gave 0600)."""
    commands = [
        ["simulate", "--duration", "1", "--out", str(tmp_path / "run.npz")],
        ["paper", "--out", str(tmp_path / "paper")],
        ["generate", "--episodes", "2", "--shard-size", "2", "--out", str(tmp_path / "data")],
    ]
    for command in commands:
        subprocess.run(
            ROVER_FDIR + command,
            check=True,
            capture_output=True,
            preexec_fn=lambda: os.umask(0o022),
        )
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert len(written) >= 6
    modes = {str(p.relative_to(tmp_path)): oct(stat.S_IMODE(p.stat().st_mode)) for p in written}
    assert set(modes.values()) == {"0o644"}, modes


def test_importing_the_plotting_modules_leaves_the_matplotlib_backend_alone():
    """A notebook's backend survives: nothing switches it to Agg on import."""
    code = (
        "import matplotlib; before = matplotlib.get_backend(); "
        "import rover_fdir_env.plots, rover_fdir_env.envs.rendering, training.report, "
        "training.sweep, classifiers.signatures; "
        "assert matplotlib.get_backend() == before, (before, matplotlib.get_backend())"
    )
    env = {**os.environ, "MPLBACKEND": "svg"}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=ROOT)
