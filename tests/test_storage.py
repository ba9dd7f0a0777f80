"""Atomic writes (rover_fdir_env.storage): whole files under their names, or nothing."""

from __future__ import annotations

import numpy as np
import pytest

from rover_fdir_env.storage import atomic_path, save_npz, write_text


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
