"""Learner checkpoints with orbax: the whole State pytree (params, target params, optimizer states,
step counters and the RNG key), one numbered folder per step.

The static part of a State (config, observation spec, optimizer definition) is not saved: restoring
takes a `template` State built by the same `init(key, obs_spec, action_dim, config)`, and checks
that the saved arrays match it. orbax writes each step to a temporary folder and renames it when
complete, so a crash never leaves a partial checkpoint in place of a good one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import jax
import orbax.checkpoint as ocp

S = TypeVar("S")


def _manager(directory: Path | str, max_to_keep: int | None = None, cleanup: bool = False) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, cleanup_tmp_directories=cleanup)
    return ocp.CheckpointManager(Path(directory).absolute(), options=options)


def _is_typed_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_saveable(state):
    # New-style typed PRNG keys are stored as their raw uint32 data.
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_typed_key(x) else x, state)


def save(directory: Path | str, step: int, state: Any, max_to_keep: int | None = 3) -> None:
    """Write `state` as checkpoint `step` under `directory` (blocks until it is on disk).

    A checkpoint already at `step` is replaced: the caller has the state of that step now,
    and the older one is from work it is redoing (orbax would raise StepAlreadyExistsError).
    The temporary folders of saves that were killed are removed: the caller is the folder's only
    writer (experiments/pipeline.py holds the run folder's lock).
    """
    if step < 0:
        raise ValueError(f"checkpoint step must be >= 0, got {step}")
    with _manager(directory, max_to_keep, cleanup=True) as manager:
        if step in manager.all_steps():
            manager.delete(step)
        manager.save(step, args=ocp.args.StandardSave(_to_saveable(state)), force=True)
        manager.wait_until_finished()


def latest_step(directory: Path | str) -> int | None:
    if not Path(directory).is_dir():
        return None
    with _manager(directory) as manager:
        return manager.latest_step()


def all_steps(directory: Path | str) -> list[int]:
    """The steps of the complete checkpoints under `directory`, ascending."""
    if not Path(directory).is_dir():
        return []
    with _manager(directory) as manager:
        return sorted(manager.all_steps())


def delete(directory: Path | str, step: int) -> None:
    with _manager(directory) as manager:
        manager.delete(step)


def restore(directory: Path | str, template: S, step: int | None = None) -> S:
    """Restore checkpoint `step` (default: the latest) into the structure of `template`."""
    step = latest_step(directory) if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint under {directory}")
    saveable = _to_saveable(template)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, saveable)
    with _manager(directory) as manager:
        restored = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    return jax.tree.map(
        lambda t, r: jax.random.wrap_key_data(r, impl=jax.random.key_impl(t)) if _is_typed_key(t) else _weak_like(t, r),
        template, restored,
    )


def _weak_like(template: Any, restored: Any) -> Any:
    """`restored` weakly typed where `template` is: orbax restores every array strongly typed,
    which changes the traced programs (a resumed process would compile its update and rollout
    again, and type promotion against a weak scalar could differ from the uninterrupted run's)."""
    if not getattr(template, "weak_type", False) or getattr(restored, "weak_type", True):
        return restored
    try:
        from jax._src.lax.lax import _convert_element_type
    except ImportError:  # a jax without it: the strong array is still the same values
        return restored
    return _convert_element_type(restored, restored.dtype, weak_type=True)
