"""What every benchmark script shares: timing jitted calls and writing its results as JSON.

The scripts run as `python benchmarks/NAME.py`, so this module is their sibling on sys.path.
"""

from __future__ import annotations

import json
import time

import jax

from gsrl_jax.io_utils import atomic_write_text


def timed_call(fn, *args):
    """(output, seconds) of one call, waiting for its device work."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def mean_call_seconds(fn, *args, repeats: int) -> float:
    """Seconds per call over `repeats` calls after one untimed call (compile + warm-up)."""
    out = fn(*args)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / repeats


def first_call_and_rate(fn, *args, steps: int) -> tuple[float, float]:
    """(seconds of the first call, compile included; calls per second over the next `steps`)."""
    t0 = time.perf_counter()
    out = fn(*args)
    jax.block_until_ready(out)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        out = fn(*args)
    jax.block_until_ready(out)
    return first, steps / (time.perf_counter() - t0)


def write_results(path, results: dict, indent: int = 2, default=None) -> None:
    """`results` as JSON at `path`, atomically (a reader never sees half a file); no path: nothing."""
    if path:
        atomic_write_text(path, json.dumps(results, indent=indent, default=default))
