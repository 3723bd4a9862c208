import os

import numpy as np
import pytest

from pcal.fileio import (
    atomic_write_array,
    atomic_write_bytes,
    atomic_write_text,
    remove_leftover_temps,
)


def test_atomic_write_replaces_whole_file(tmp_path):
    path = tmp_path / "sub" / "f.txt"
    atomic_write_text(path, "first")
    atomic_write_text(path, "second", fsync=True)
    assert path.read_text() == "second"
    assert sorted(p.name for p in path.parent.iterdir()) == ["f.txt"]


def test_atomic_write_array_round_trip(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    atomic_write_array(tmp_path / "a.bin", a)
    assert np.array_equal(np.fromfile(tmp_path / "a.bin", np.float32).reshape(3, 4), a)


def test_atomic_write_gives_normal_file_mode(tmp_path):
    atomic_write_bytes(tmp_path / "m", b"x")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "m").stat().st_mode & 0o777 == 0o666 & ~umask


def test_failed_write_keeps_old_file_and_leaves_no_temp(tmp_path):
    path = tmp_path / "a.bin"
    atomic_write_bytes(path, b"old")

    class Boom:
        def __array__(self, *args, **kwargs):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        atomic_write_array(path, Boom())
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_leftover_temps_are_swept_and_nothing_else(tmp_path):
    (tmp_path / "scans" / "00").mkdir(parents=True)
    left = [tmp_path / ".store.json.ab12cd34.tmp.json",
            tmp_path / "scans" / "00" / ".000001.npz.x_y9z0qq.tmp.npz",
            tmp_path / ".page-token.4242.tmp"]
    kept = [tmp_path / "store.json", tmp_path / "scans" / "00" / "000001.npz",
            tmp_path / "notes.tmp", tmp_path / ".hidden"]
    for path in left + kept:
        path.write_text("x")
    assert remove_leftover_temps(tmp_path) == len(left)
    assert not any(p.exists() for p in left) and all(p.exists() for p in kept)
