"""Data parallelism with jax.sharding: one `data` mesh axis, parameters replicated.

A learner update `(state, batch) -> (state, metrics)` is compiled with the batch sharded over
the mesh's `data` axis and the state replicated; XLA inserts the gradient all-reduce itself
(no hand-written pmean). Batched evaluation shards its env axis the same way. For several
hosts call `jax.distributed.initialize()` first; the mesh then spans every process's devices.
On one device these helpers return plain `jax.jit` functions, so nothing changes.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh over the first `num_devices` devices (all of them when None)."""
    devices = jax.devices()
    if num_devices is None:
        num_devices = len(devices)
    if not 1 <= num_devices <= len(devices):
        raise ValueError(f"asked for {num_devices} devices, but jax sees {len(devices)}: {devices}")
    return Mesh(np.asarray(devices[:num_devices]), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def sharded_on_leading_axis(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def _check_divisible(tree: Any, mesh: Mesh, what: str) -> None:
    n = mesh.devices.size
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        if np.ndim(leaf) == 0 or np.shape(leaf)[0] % n:
            raise ValueError(
                f"{what}{jax.tree_util.keystr(path)} has shape {np.shape(leaf)}; its leading axis "
                f"must be divisible by the {n} devices of the mesh"
            )


def shard_leading_axis(tree: Any, mesh: Mesh, what: str = "batch") -> Any:
    """Place every leaf split along its leading axis over the mesh."""
    _check_divisible(tree, mesh, what)
    return jax.device_put(tree, sharded_on_leading_axis(mesh))


def replicate(tree: Any, mesh: Mesh) -> Any:
    return jax.device_put(tree, replicated(mesh))


def data_parallel_update(update: Callable, mesh: Mesh | None, donate_state: bool = False) -> Callable:
    """jit `update(state, batch) -> (state, metrics)` with the batch sharded over `data`."""
    donate = (0,) if donate_state else ()
    if mesh is None or mesh.devices.size == 1:
        return jax.jit(update, donate_argnums=donate)
    rep, shard = replicated(mesh), sharded_on_leading_axis(mesh)
    jitted = jax.jit(update, in_shardings=(rep, shard), out_shardings=(rep, rep), donate_argnums=donate)

    def run(state, batch):
        _check_divisible(batch, mesh, "batch")
        return jitted(state, batch)

    return run


def sharded_over_envs(rollout: Callable, mesh: Mesh | None) -> Callable:
    """jit `rollout(params, env_keys, *rest)` with env_keys (N, ...) split over devices.

    Outputs keep the env axis sharded; per-env results are gathered by the caller (np.asarray).
    """
    if mesh is None or mesh.devices.size == 1:
        return jax.jit(rollout)
    rep, shard = replicated(mesh), sharded_on_leading_axis(mesh)
    jitted = jax.jit(rollout, in_shardings=(rep, shard), out_shardings=shard)

    def run(params, env_keys):
        _check_divisible(env_keys, mesh, "env_keys")
        return jitted(params, env_keys)

    return run
