"""The object pretraining's re-placed views (gsrl_jax.data.object_replacement) built on a
background thread while the Gaussian encoder trains.

The views depend on the dataset alone, never on the encoder, and the encoder stage leaves a core
idle for most of its compiles (XLA compiles a program on one thread). Started after the dataset,
the build fills that core, and the learner later waits for its file instead of building it. The
file is the one the learner would have built (the same function, inputs and config), so the run's
results do not change.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

# The build's thread name: CompileClock books its compiles to the "object_replacements" stage.
THREAD = "gsrl-replacements-ahead"


class ReplacementsAhead:
    """build_replacements(dataset, out, config, env) running on its own thread from construction;
    `result()` waits for it and returns its record, or raises what the build raised."""

    def __init__(self, dataset: Path, out: Path, config, env=None):
        self.out = Path(out)
        self.seconds: float | None = None
        self._record: dict | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._build, args=(dataset, config, env), name=THREAD, daemon=True)
        self._thread.start()

    def _build(self, dataset, config, env) -> None:
        from gsrl_jax.data.object_replacement import build_replacements

        t0 = time.time()
        try:
            self._record = build_replacements(dataset, self.out, config, env=env, progress=False)
        except BaseException as err:  # handed to the caller of result()
            self._error = err
        finally:
            self.seconds = time.time() - t0

    def result(self) -> dict:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return {**self._record, "built_ahead_s": self.seconds}
