"""Seconds JAX spends compiling, per function name, from jax.monitoring's compile events.

A run's wall time mixes compiling and computing, and on a fresh machine the compiles of a few
large programs (the batched rollout with the encoder inside, the learner's update) can be
minutes of it. `CompileClock` listens to JAX's three compile phases (tracing to a jaxpr,
lowering to MLIR, the backend's compile) while it is active and sums their seconds by the
jitted function's name and by the caller's current label (a pipeline stage). A compile on a
thread named in `thread_labels` (a compile started ahead, in the background) is booked to that
thread's label instead, so it counts for the stage it serves. A program loaded from the
persistent compilation cache reports only its tracing and lowering.
"""

from __future__ import annotations

import collections
import threading

from jax import monitoring

COMPILE_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "backend",
}


class CompileClock:
    """Use as a context manager; `label` names where the compiles that follow belong."""

    def __init__(self):
        self.label = "other"
        self.thread_labels: dict[str, str] = {}  # thread name -> label of the compiles it runs
        self.by_label: dict[str, float] = collections.defaultdict(float)
        self.by_function: dict[str, dict[str, float]] = collections.defaultdict(
            lambda: collections.defaultdict(float))
        self._lock = threading.Lock()

    def _listen(self, event: str, duration: float, **kwargs) -> None:
        phase = COMPILE_EVENTS.get(event)
        if phase is None:
            return
        name = str(kwargs.get("fun_name", "?"))
        label = self.thread_labels.get(threading.current_thread().name, self.label)
        with self._lock:
            self.by_label[label] += duration
            self.by_function[name][phase] += duration

    def __enter__(self) -> "CompileClock":
        monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc) -> None:
        monitoring.unregister_event_duration_listener(self._listen)

    def top_functions(self, n: int = 12) -> dict[str, dict[str, float]]:
        """The n functions that took longest to compile, each with its seconds per phase."""
        with self._lock:
            ranked = sorted(self.by_function.items(), key=lambda kv: -sum(kv[1].values()))[:n]
            return {name: {**{p: round(s, 3) for p, s in phases.items()}, "total": round(sum(phases.values()), 3)}
                    for name, phases in ranked}

    def per_label(self) -> dict[str, float]:
        with self._lock:
            return {k: round(v, 3) for k, v in self.by_label.items()}
