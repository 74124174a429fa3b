import errno
import os
import stat
import subprocess
import sys

import pytest

from gsrl_jax.io_utils import DiskFullError, atomic_path, atomic_write_text, cache_dir


def test_atomic_write_replaces_only_on_success(tmp_path):
    target = tmp_path / "result.json"
    atomic_write_text(target, "good")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half written")
            raise RuntimeError("interrupted")
    assert target.read_text() == "good"
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]  # no partial left behind


def test_cache_dir_honours_env(tmp_path, monkeypatch):
    monkeypatch.setenv("GSRL_JAX_CACHE", str(tmp_path / "c"))
    assert cache_dir("models") == tmp_path / "c" / "models"
    assert (tmp_path / "c" / "models").is_dir()


def test_atomic_write_gets_the_umask_mode(tmp_path):
    # mkstemp makes 0600 files; an artifact must be readable as the umask allows
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.json", "x")
        os.umask(0o077)
        atomic_write_text(tmp_path / "b.json", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "b.json").stat().st_mode) == 0o600


def test_atomic_write_fsyncs_before_the_rename(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append("replace"), real_replace(a, b))[1])
    atomic_write_text(tmp_path / "r.json", "data")
    assert events[:2] == ["fsync", "replace"]  # the file's data, then the rename
    assert (tmp_path / "r.json").read_text() == "data"


def test_partials_of_dead_writers_are_removed(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".data.hdf5.{dead_pid}.abc123.partial"
    stale.write_bytes(b"\0" * 1000)
    live = tmp_path / f".data.hdf5.{os.getppid()}.def456.partial"  # the parent is alive
    live.write_bytes(b"\0")
    other = tmp_path / f".other.hdf5.{dead_pid}.x.partial"  # another file's partial is not touched
    other.write_bytes(b"\0")
    atomic_write_text(tmp_path / "data.hdf5", "new")
    assert not stale.exists() and live.exists() and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == ["data.hdf5"]


def test_disk_full_inside_a_write_is_one_line(tmp_path):
    target = tmp_path / "part.npz"
    with pytest.raises(DiskFullError) as info:
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert str(info.value).startswith(f"disk full writing {target} (No space left on device, ")
    assert "\n" not in str(info.value) and list(tmp_path.iterdir()) == []
