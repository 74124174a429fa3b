"""File helpers shared by every stage: the cache folder and atomic writes.

Nothing good is ever overwritten by a partial file: writers produce a temporary file in the
destination folder and `os.replace` it into place only after it is complete.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator


def cache_dir(*parts: str) -> Path:
    """The per-machine cache ($GSRL_JAX_CACHE, default ~/.cache/gsrl_jax), created on demand."""
    root = Path(os.environ.get("GSRL_JAX_CACHE", Path.home() / ".cache" / "gsrl_jax"))
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to `final`; rename it onto `final` if the block succeeds.

    The temporary name starts with '.' and ends in '.partial', so an interrupted write never
    leaves a file under the final name, and an existing good file stays untouched.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, final)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_bytes(final: str | os.PathLike, data: bytes) -> None:
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(final: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(final, text.encode())
