"""Named points where `GSRL_JAX_CRASH_AT` makes a run crash, so the tests can kill a run at
every boundary of its stages and check that the same command resumes it."""

from __future__ import annotations

import os


class InjectedCrash(BaseException):
    """Raised by `crash_point`; a BaseException, so no `except Exception` of a stage absorbs it."""


# The points `GSRL_JAX_CRASH_AT` may name: after each stage's product, in the learner's
# checkpoint sequence, inside an evaluation and before the run's record.
CRASH_POINTS = ("dataset", "encoder", "encode_dataset", "evaluate", "progress", "checkpoint", "report")


def crash_point(name: str, step: int | None = None) -> None:
    """Crash here when $GSRL_JAX_CRASH_AT names this point ("name" or "name@step", comma
    separated): with InjectedCrash, or with SIGKILL when $GSRL_JAX_CRASH_MODE is "kill"."""
    spec = os.environ.get("GSRL_JAX_CRASH_AT", "")
    if not spec:
        return
    for item in spec.split(","):
        point, _, at = item.strip().partition("@")
        if point not in CRASH_POINTS:
            raise ValueError(f"GSRL_JAX_CRASH_AT: unknown point {point!r}; one of {CRASH_POINTS}")
        if point == name and (not at or (step is not None and int(at) == step)):
            print(f"[run] injected crash at {name}" + (f" (step {step})" if step is not None else ""), flush=True)
            if os.environ.get("GSRL_JAX_CRASH_MODE") == "kill":
                import signal

                os.kill(os.getpid(), signal.SIGKILL)
            raise InjectedCrash(f"{name}@{step}")
