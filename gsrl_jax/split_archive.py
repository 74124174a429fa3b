"""A set of files as a few files of bounded size: one tar archive cut into parts, plus a manifest.

The device machines take and give back only a few files of limited size (their README: at most
8 files of 16 MiB back from a call, 64 MiB carried in), while an orbax checkpoint is a folder
of many files of any size. `pack` writes `<name>.000`, `<name>.001`, ... of at most `part_bytes`
each and then `<name>.json`, which lists every part with its size and SHA-256; `unpack` checks
them all before it extracts anything, so a missing, cut-short or mixed-up part fails with an
error that names it instead of restoring a broken checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tarfile
import tempfile
from pathlib import Path
from typing import Iterable

from gsrl_jax.io_utils import atomic_write_bytes, atomic_write_text

FORMAT = 1
CHUNK = 1 << 20  # bytes read at a time while hashing and copying


class ArchiveError(ValueError):
    """A packed set of files is incomplete or does not match its manifest."""


def manifest_path(folder: str | os.PathLike, name: str) -> Path:
    return Path(folder) / f"{name}.json"


def _part_name(name: str, index: int) -> str:
    return f"{name}.{index:03d}"


def _check_name(name: str) -> None:
    # The device tool returns only names of letters, digits, '.', '_' and '-'.
    if not re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9._-]*", name):
        raise ValueError(f"archive name {name!r}: use letters, digits, '.', '_' and '-' only")


def pack(files: Iterable[str | os.PathLike], root: str | os.PathLike, out_dir: str | os.PathLike, name: str,
         part_bytes: int) -> dict:
    """Archive `files` (paths under `root`, stored relative to it) into parts of at most
    `part_bytes` bytes in `out_dir`; returns the manifest, written last."""
    _check_name(name)
    if part_bytes < 1:
        raise ValueError(f"part_bytes must be >= 1, got {part_bytes}")
    root, out_dir = Path(root).absolute(), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rel = []
    for f in files:
        p = Path(f).absolute()
        if not p.is_file():
            raise FileNotFoundError(f"cannot pack {p}: not a file")
        try:
            rel.append(p.relative_to(root).as_posix())
        except ValueError:
            raise ValueError(f"cannot pack {p}: it is not under {root}") from None
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tar.partial", dir=out_dir)
    os.close(fd)
    try:
        with tarfile.open(tmp, "w", format=tarfile.PAX_FORMAT) as tar:
            for r in sorted(rel):
                tar.add(root / r, arcname=r, recursive=False)
        whole = hashlib.sha256()
        parts = []
        with open(tmp, "rb") as src:
            while True:
                data = src.read(part_bytes)
                if not data:
                    break
                whole.update(data)
                part = _part_name(name, len(parts))
                atomic_write_bytes(out_dir / part, data)
                parts.append({"file": part, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()})
        total = os.path.getsize(tmp)
    finally:
        os.unlink(tmp)
    for stale in out_dir.glob(f"{name}.[0-9][0-9][0-9]"):  # parts of an earlier, longer pack
        if int(stale.suffix[1:]) >= len(parts):
            stale.unlink()
    manifest = {"format": FORMAT, "name": name, "part_bytes": part_bytes, "bytes": total,
                "sha256": whole.hexdigest(), "parts": parts, "files": sorted(rel)}
    atomic_write_text(manifest_path(out_dir, name), json.dumps(manifest, indent=1))
    return manifest


def read_manifest(folder: str | os.PathLike, name: str) -> dict:
    path = manifest_path(folder, name)
    if not path.exists():
        raise ArchiveError(f"{path} does not exist: {folder} holds no packed '{name}'")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ArchiveError(f"{path} is not valid JSON ({err}); was it cut short?") from None
    if manifest.get("format") != FORMAT or not isinstance(manifest.get("parts"), list):
        raise ArchiveError(f"{path}: not a manifest of format {FORMAT}")
    return manifest


def verify(folder: str | os.PathLike, name: str) -> dict:
    """The manifest of `name` in `folder`, after checking every part's size and SHA-256."""
    folder = Path(folder)
    manifest = read_manifest(folder, name)
    whole = hashlib.sha256()
    for part in manifest["parts"]:
        path = folder / part["file"]
        if not path.exists():
            raise ArchiveError(f"part {path} is missing ({len(manifest['parts'])} parts expected); "
                               "carry every file the manifest names")
        size = path.stat().st_size
        if size != part["bytes"]:
            raise ArchiveError(f"part {path} has {size} bytes, the manifest says {part['bytes']}")
        h = hashlib.sha256()
        with open(path, "rb") as f:
            while data := f.read(CHUNK):
                h.update(data)
                whole.update(data)
        if h.hexdigest() != part["sha256"]:
            raise ArchiveError(f"part {path}: SHA-256 differs from the manifest (a part of another pack?)")
    if whole.hexdigest() != manifest["sha256"]:
        raise ArchiveError(f"{folder}/{name}: the parts together differ from the archive packed")
    return manifest


def unpack(folder: str | os.PathLike, name: str, dest: str | os.PathLike) -> dict:
    """Check the parts of `name` in `folder`, then extract the files into `dest`; the manifest."""
    folder, dest = Path(folder), Path(dest)
    manifest = verify(folder, name)
    dest.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tar.partial", dir=dest)
    os.close(fd)
    try:
        with open(tmp, "wb") as out:
            for part in manifest["parts"]:
                with open(folder / part["file"], "rb") as f:
                    shutil.copyfileobj(f, out, CHUNK)
        with tarfile.open(tmp, "r") as tar:
            # "data": no absolute paths, no paths leaving dest, no links out, no device files.
            tar.extractall(dest, filter="data")
    finally:
        os.unlink(tmp)
    return manifest
