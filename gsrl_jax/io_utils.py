"""File helpers shared by every stage: the cache folder and atomic writes.

Nothing good is ever overwritten by a partial file: writers produce a temporary file in the
destination folder and `os.replace` it into place only after it is complete and fsynced.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import os
import tempfile
from pathlib import Path
from typing import Iterator

# errno values that mean "the disk (or this process's file-size limit) is full"
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


class DiskFullError(OSError):
    """A write ran out of space; the message is one line naming the file and the free space."""


def disk_full(path: str | os.PathLike, detail: str) -> DiskFullError:
    """The one-line error for a write of `path` that ran out of space."""
    import shutil

    folder = Path(path).parent
    try:
        free = f", {shutil.disk_usage(folder).free / 2**20:.1f} MiB free in {folder}"
    except OSError:
        free = ""
    return DiskFullError(f"disk full writing {path} ({detail}{free}); free some space or use another "
                         "--out (the partial file is removed)")


def cache_dir(*parts: str) -> Path:
    """The per-machine cache ($GSRL_JAX_CACHE, default ~/.cache/gsrl_jax), created on demand."""
    root = Path(os.environ.get("GSRL_JAX_CACHE", Path.home() / ".cache" / "gsrl_jax"))
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


def current_umask() -> int:
    # os.umask is the only portable way to read it: set and restore at once
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's live process
    return True


def remove_stale_partials(final: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of `final` left by writers that died (kill -9, a segfault):
    their names carry the writer's pid, and only those of processes no longer alive go."""
    final = Path(final)
    removed = []
    if not final.parent.is_dir():
        return removed
    for tmp in final.parent.glob(f".{glob.escape(final.name)}.*.partial"):
        pid_text = tmp.name[len(final.name) + 2:].split(".", 1)[0]
        if pid_text.isdigit() and int(pid_text) != os.getpid() and not _pid_alive(int(pid_text)):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
                removed.append(tmp)
    return removed


def fsync_file(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a rename inside `path` durable (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a folder; the rename itself is still atomic
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to `final`; rename it onto `final` if the block succeeds.

    The temporary name is '.<name>.<pid>.<random>.partial', so an interrupted write never
    leaves a file under the final name, an existing good file stays untouched, and the next
    writer of `final` removes the partial files of writers that died. Before the rename the
    data is fsynced and the file gets the mode the umask gives new files (mkstemp's is 0600).
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(final)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.{os.getpid()}.", suffix=".partial", dir=final.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~current_umask())
        fsync_file(tmp_path)
        os.replace(tmp_path, final)
        fsync_dir(final.parent)
    except OSError as err:
        if err.errno in DISK_FULL_ERRNOS and not isinstance(err, DiskFullError):
            raise disk_full(final, err.strerror or str(err)) from err
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_bytes(final: str | os.PathLike, data: bytes) -> None:
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(final: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(final, text.encode())
