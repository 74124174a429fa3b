"""Seconds per stage of a run, across the processes that resumed it, with compiles booked to
the stage that ran them."""

from __future__ import annotations

import time

from gsrl_jax.compile_clock import CompileClock


class Timer:
    """Seconds per stage, this process's and (after a resume) those of the earlier processes."""

    def __init__(self, clock: CompileClock | None = None):
        self.seconds: dict[str, float] = {}
        self.t0 = time.time()
        self.previous: dict[str, float] = {}  # progress.json's record of the processes before
        self.clock = clock  # when given, compile seconds are booked to the running stage
        self.processes: int | None = None  # processes.json's count, this process included

    def totals(self, running: dict[str, float] | None = None) -> dict[str, float]:
        """Every process's seconds summed per stage, `total` and the number of `processes`.
        `running` adds stages still in progress (the learner's loop at a checkpoint)."""
        now = {**self.seconds, **(running or {}), "total": time.time() - self.t0}
        out = {k: v for k, v in self.previous.items() if k != "processes"}
        for k, v in now.items():
            out[k] = out.get(k, 0.0) + v
        # every process that worked on the folder, also those killed before their first checkpoint
        out["processes"] = self.processes or int(self.previous.get("processes", 0)) + 1
        return out

    def stage(self, name: str):
        timer = self

        class _Stage:
            def __enter__(self):
                self.t0 = time.time()
                if timer.clock is not None:
                    self.outer, timer.clock.label = timer.clock.label, name
                # the log alone says where a run's time went, also for a run killed mid-stage
                print(f"[run] stage {name} ... (at {self.t0 - timer.t0:.0f} s)", flush=True)

            def __exit__(self, *exc):
                seconds = time.time() - self.t0
                timer.seconds[name] = timer.seconds.get(name, 0.0) + seconds
                print(f"[run] stage {name} took {seconds:.1f} s", flush=True)
                if timer.clock is not None:
                    timer.clock.label = self.outer

        return _Stage()
