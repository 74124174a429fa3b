#!/usr/bin/env python3
"""Set up a virtual environment in .venv (once) and run the main job or the tests in it.

    python3 bootstrap.py run  [run.py arguments...]   # default: --task lift --algo iris --preset cpu
    python3 bootstrap.py test [pytest arguments...]

Only the Python standard library is used here, so this works on a fresh machine that has
Python >= 3.11 and pip. The install is redone only when pyproject.toml changes.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
STAMP = VENV / ".gsrl_install_stamp"


def venv_python() -> Path:
    return VENV / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def ensure_venv() -> Path:
    if sys.version_info < (3, 11):
        sys.exit(f"gsrl_jax needs Python >= 3.11; this is {sys.version.split()[0]}")
    if not venv_python().exists():
        print(f"[bootstrap] creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    wanted = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if not STAMP.exists() or STAMP.read_text().strip() != wanted:
        print("[bootstrap] installing gsrl_jax[test] into .venv (first run only)", flush=True)
        py = str(venv_python())
        subprocess.check_call([py, "-m", "pip", "install", "-q", "--upgrade", "pip"])
        subprocess.check_call([py, "-m", "pip", "install", "-q", "-e", f"{ROOT}[test]"])
        STAMP.write_text(wanted)
    return venv_python()


def run_arguments(rest: list[str]) -> list[str]:
    """run.py's arguments: the README's first command (Lift, IRIS, cpu preset), where each of
    these three flags the user leaves out keeps its default, so `run --out DIR` still runs it."""
    args = list(rest)
    if "-h" in args or "--help" in args:
        return args
    for flag, value in (("--task", "lift"), ("--algo", "iris"), ("--preset", "cpu")):
        if not any(a == flag or a.startswith(flag + "=") for a in args):
            args += [flag, value]
    return args


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("run", "test"):
        print(__doc__)
        return 2
    command, rest = argv[0], argv[1:]
    py = str(ensure_venv())
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")  # robosuite's offscreen renderer; Mesa llvmpipe on CPU
    if command == "test":
        # Two workers, one test file each at a time: compiles are mostly single-threaded, and a
        # file's module-scoped fixtures (compiled envs, learners) stay in one worker.
        default = ["-q", "-n", "2", "--dist", "loadfile", "tests"]
        return subprocess.call([py, "-m", "pytest", *(rest or default)], cwd=ROOT, env=env)
    args = run_arguments(rest)
    return subprocess.call([py, str(ROOT / "experiments" / "run.py"), *args], cwd=ROOT, env=env)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
