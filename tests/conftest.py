"""Test-session set-up, before anything starts a jax backend.

- `import gsrl_jax` sets the CPU XLA flags.
- XLA's persistent compilation cache: MJX steps, renderers and learners compile for minutes on
  a 2-core CPU; test modules and the subprocesses they start (run.py) reuse each other's
  executables instead of compiling the same program again.
"""

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax_cc"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import gsrl_jax  # noqa: E402,F401
