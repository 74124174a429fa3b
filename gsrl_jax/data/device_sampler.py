"""Offline-RL batches drawn and gathered on the accelerator, from a dataset held in its memory.

`OfflineSampler` forms each batch in numpy and copies it to the device. For large observations
that copy is the learner's limit: an IRIS batch of 100 windows of 10 steps over 4096 Gaussians
is 229 MB of observations and as much of next observations, and on an H100 the host formed
fewer than 4 such batches a second. Here the selected demos are moved to the device once, as
flat arrays, and a batch is a gather inside the learner's jit: only a key goes in.

Draws follow `OfflineSampler`: every step of every demo starts a window with equal probability,
windows that run past a demo's end repeat its last step, and next_obs[t] is the frame after
obs[t] (the demo's final next_obs after its last step). The draw is a pure function of the key,
so a resumed run that derives its keys from the step draws what the uninterrupted one did.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gsrl_jax.data.sampler import OfflineSampler
from gsrl_jax.types import Batch


@struct.dataclass
class DeviceDataset:
    """Every selected demo, concatenated. Demo i's frames (its L_i observations, then its final
    next observation) are rows frame_start[i] .. frame_start[i] + L_i of `frames`; its per-step
    arrays are rows step_start[i] .. step_start[i] + L_i - 1."""

    frames: dict  # key -> (sum(L_i + 1), ...)
    actions: jax.Array  # (sum(L_i), action_dim)
    rewards: jax.Array  # (sum(L_i),)
    dones: jax.Array  # (sum(L_i),)
    lengths: jax.Array  # (D,) int32
    frame_start: jax.Array  # (D,) int32
    step_start: jax.Array  # (D,) int32
    window_demo: jax.Array  # (sum(L_i),) int32: the demo of each window start
    window_step: jax.Array  # (sum(L_i),) int32: the step it starts at

    @property
    def num_windows(self) -> int:
        return self.window_demo.shape[0]

    @property
    def nbytes(self) -> int:
        return sum(int(x.size) * x.dtype.itemsize for x in jax.tree.leaves(self))


def to_device(sampler: OfflineSampler) -> DeviceDataset:
    """The demos an in-memory `OfflineSampler` holds, as one `DeviceDataset` on the default device."""
    demos = sampler.resident_demos()
    lengths = np.asarray(sampler.lengths, np.int32)
    frame_start = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]]).astype(np.int32)
    step_start = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int32)
    return DeviceDataset(
        frames={k: jnp.asarray(np.concatenate([d["frames"][k] for d in demos])) for k in sampler.obs_keys},
        actions=jnp.asarray(np.concatenate([d["actions"] for d in demos])),
        rewards=jnp.asarray(np.concatenate([d["rewards"] for d in demos])),
        dones=jnp.asarray(np.concatenate([d["dones"] for d in demos])),
        lengths=jnp.asarray(lengths), frame_start=jnp.asarray(frame_start), step_start=jnp.asarray(step_start),
        window_demo=jnp.asarray(np.repeat(np.arange(len(lengths), dtype=np.int32), lengths)),
        window_step=jnp.asarray(np.concatenate([np.arange(n, dtype=np.int32) for n in lengths])),
    )


def gather_windows(data: DeviceDataset, picks: jax.Array, seq_length: int) -> Batch:
    """The windows that start at window indices `picks` (B,): leaves (B, T, ...), or (B, ...)
    when seq_length is 1."""
    demo = data.window_demo[picks]
    steps = jnp.minimum(data.window_step[picks][:, None] + jnp.arange(seq_length), data.lengths[demo][:, None] - 1)
    frame = data.frame_start[demo][:, None] + steps
    step = data.step_start[demo][:, None] + steps

    def squeeze(x):
        return x[:, 0] if seq_length == 1 else x

    return Batch(
        obs={k: squeeze(v[frame]) for k, v in data.frames.items()},
        actions=squeeze(data.actions[step]),
        rewards=squeeze(data.rewards[step]),
        next_obs={k: squeeze(v[frame + 1]) for k, v in data.frames.items()},
        dones=squeeze(data.dones[step]),
    )


def sample(data: DeviceDataset, key: jax.Array, batch_size: int, seq_length: int) -> Batch:
    """`batch_size` windows drawn uniformly over every start step (jit with the sizes static)."""
    picks = jax.random.randint(key, (batch_size,), 0, data.num_windows)
    return gather_windows(data, picks, seq_length)
