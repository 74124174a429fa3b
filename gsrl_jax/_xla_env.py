"""The one place that sets XLA flags, before jax initialises a backend.

XLA's default CPU fusion emitters make MJX compile and run exponentially slower with
kinematic-chain depth (robosuite Lift: ~1.2 s per kinematics call on a 2-core CPU;
with the flag off it is ~2 ms per physics step). The flag touches only XLA's CPU
backend, so it is harmless on a GPU machine and we set it unconditionally.
Both figures were measured on the project's 2-core CPU development machine.
"""

from __future__ import annotations

import os
import sys
from importlib.metadata import PackageNotFoundError, version

CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"

# Whether any jax backend existed when we set the flag. XLA reads XLA_FLAGS once, when
# its first backend starts; a backend started earlier never sees the flag.
backend_started_before_flag: bool = False


def _jax_backend_already_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge  # private, but the only way to ask without starting one

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # pragma: no cover - jax internals moved
        return False


def jaxlib_knows_flag() -> bool:
    """jaxlib < 0.11 has the flag (read from package metadata: jax must not be imported yet)."""
    try:
        major, minor = (int(x) for x in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return False
    return (major, minor) < (0, 11)


def apply() -> None:
    """Add the CPU fusion flag to XLA_FLAGS unless the user already chose a value."""
    global backend_started_before_flag
    flags = os.environ.get("XLA_FLAGS", "")
    if jaxlib_knows_flag() and "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + CPU_FUSION_FLAG).strip()
    backend_started_before_flag = _jax_backend_already_started()


def cpu_fusion_flag_in_effect() -> bool:
    """True when the flag is set and no backend started before it was set."""
    return CPU_FUSION_FLAG in os.environ.get("XLA_FLAGS", "") and not backend_started_before_flag
