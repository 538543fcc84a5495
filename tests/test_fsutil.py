import os
import stat

import pytest

from transfusionodom.fsutil import atomic_dir, atomic_path, write_text


def test_atomic_file_has_umask_permissions_and_no_leftovers(tmp_path):
    p = write_text(tmp_path / "a.txt", "hello")
    assert p.read_text() == "hello"
    mode = stat.S_IMODE(os.stat(p).st_mode)
    umask = os.umask(0); os.umask(umask)
    assert mode == 0o666 & ~umask
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.txt"]


def test_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "b.npy") as tmp:
            tmp.write_text("partial")
            raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_replaces_only_when_complete(tmp_path):
    target = tmp_path / "out"
    with atomic_dir(target) as d:
        (d / "x").write_text("1")
    assert (target / "x").read_text() == "1"
    with pytest.raises(FileExistsError):
        with atomic_dir(target) as d:
            (d / "y").write_text("2")
    with pytest.raises(RuntimeError):
        with atomic_dir(target, overwrite=True) as d:
            (d / "y").write_text("2")
            raise RuntimeError
    assert sorted(p.name for p in target.iterdir()) == ["x"]
    with atomic_dir(target, overwrite=True) as d:
        (d / "y").write_text("2")
    assert sorted(p.name for p in target.iterdir()) == ["y"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
