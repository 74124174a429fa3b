"""The stage before the learner, where `Preset.object_pretrain_steps` > 0: the learner's
observation encoder learns to read the dataset's object state (gsrl_jax.rl.object_pretraining),
and the learner starts from it."""

from __future__ import annotations

import time

import jax
import numpy as np

from gsrl_jax.data.object_shift import ObjectLayout, shift_object
from gsrl_jax.data.sampler import OfflineSampler, SamplerConfig
from gsrl_jax.rl import object_pretraining, object_targets

# The pretraining draws from its own sampler, so the learner's batches after it are the batches
# a run without pretraining draws.
SAMPLER_SEED_OFFSET = 7919
# The re-placed views' sampler (gsrl_jax.data.object_replacement) draws from its own stream too.
REPLACED_SEED_OFFSET = 7920


def pretrain_encoder(dataset, keys: tuple[str, ...], sampler_config: SamplerConfig, batch_transform,
                     obs_spec, encoder_config, learning_rate: float, steps: int, key: jax.Array,
                     set_key: str | None = None, shift: tuple[ObjectLayout, float] | None = None,
                     replaced: tuple[object, float] | None = None, batch: int = 0, log_every: int = 50):
    """-> (the encoder's parameters, a record of the stage). Each step reads as many
    observations as a learner's batch of `sampler_config` holds (batch x sequence), but drawn
    one by one, so that a batch holds that many independent states rather than a few runs of
    consecutive ones; `batch` > 0 reads that many instead. `batch_transform` maps a raw batch
    of single steps to observations carrying object_targets.OBJECT_TARGET; `keys` must include
    the dataset's object key.
    `shift` = (layout, max_shift) moves each sample's object in its set `set_key` and in its
    label (gsrl_jax.data.object_shift), so that the encoder sees placements the demos lack.
    `replaced` = (dataset, share) draws that share of every batch from a dataset of re-placed
    views (gsrl_jax.data.object_replacement) with the same keys, the rest from `dataset`."""
    if batch < 0:
        raise ValueError(f"object pretraining batch must be >= 0 (0: the learner's batch x sequence), got {batch}")
    if object_targets.DATASET_KEY not in keys:
        raise ValueError(f"object pretraining reads obs/{object_targets.DATASET_KEY}; the sampler's keys are {keys}")
    sampler, draw, n_replaced = pretraining_batches(
        dataset, keys, batch or sampler_config.batch_size * sampler_config.seq_length, sampler_config.seed, replaced)
    if shift is not None and set_key is None:
        raise ValueError("object shifts need the observation's set key (points or gaussians)")

    @jax.jit
    def prepare(raw, key):
        k_transform, k_shift = jax.random.split(key)
        batch = batch_transform(raw, k_transform)
        if shift is None:
            return batch
        layout, max_shift = shift
        obs = batch.obs
        keys = jax.random.split(k_shift, obs[set_key].shape[0])
        moved, target = jax.vmap(lambda k, s, t: shift_object(k, s, t, layout, max_shift))(
            keys, obs[set_key], obs[object_targets.OBJECT_TARGET])
        return batch.replace(obs={**obs, set_key: moved, object_targets.OBJECT_TARGET: target})

    k_init, k_data = jax.random.split(key)
    target_dim = obs_spec_target_dim(obs_spec, sampler, prepare, k_data)
    state = object_pretraining.init(k_init, obs_spec, encoder_config, target_dim, learning_rate)
    curve, t0 = [], time.time()
    for step in range(1, steps + 1):
        k_batch, k_step = jax.random.split(jax.random.fold_in(k_data, step))
        obs, targets = object_targets.split(prepare(draw(), k_batch).obs)
        state, metrics = object_pretraining.update(state, obs, targets[object_targets.OBJECT_TARGET], k_step)
        if step % log_every == 0 or step == steps:
            curve.append({"step": step, "loss": float(metrics["loss"])})
            print(f"[run] object pretraining step {step}/{steps}: loss {curve[-1]['loss']:.4f}", flush=True)
    record = {"steps": steps, "curve": curve, "seconds": time.time() - t0, "target_dim": target_dim,
              "replaced_per_batch": n_replaced}
    return object_pretraining.encoder_params(state), record


def pretraining_batches(dataset, keys: tuple[str, ...], total: int, seed: int,
                        replaced: tuple[object, float] | None = None):
    """-> (the recorded views' sampler, draw() -> a raw batch of `total` single steps, how many
    of them are re-placed views). With `replaced` = (dataset, share), round(total * share) of
    them come from that dataset of re-placed views, after the recorded ones."""
    n_replaced = 0 if replaced is None else int(round(total * replaced[1]))
    if replaced is not None and not 0 < n_replaced < total:
        raise ValueError(f"a replaced share of {replaced[1]} leaves no draws from one source in a batch of {total}")
    sampler = OfflineSampler(dataset, keys, SamplerConfig(batch_size=total - n_replaced, seq_length=1,
                                                          seed=seed + SAMPLER_SEED_OFFSET))
    other = None if replaced is None else OfflineSampler(
        replaced[0], keys, SamplerConfig(batch_size=n_replaced, seq_length=1, seed=seed + REPLACED_SEED_OFFSET))

    def draw():
        batch = sampler.sample()
        if other is None:
            return batch
        return jax.tree.map(lambda a, b: np.concatenate([a, b]), batch, other.sample())

    return sampler, draw, n_replaced


def obs_spec_target_dim(obs_spec, sampler, prepare, key) -> int:
    """The object target's size: from the spec where it holds the target, else from one batch."""
    if object_targets.OBJECT_TARGET in obs_spec:
        return int(obs_spec[object_targets.OBJECT_TARGET].shape[-1])
    return int(prepare(sampler.sample(2), key).obs[object_targets.OBJECT_TARGET].shape[-1])
