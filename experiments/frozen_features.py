"""A dataset's observations replaced by a learner's frozen encoder's features, computed once.

With `Preset.freeze_pretrained_encoder`, no loss trains the learner's observation encoder, so the
features of every dataset step are fixed from the first update on, and an update spent most of
its time recomputing them (a set encoder over 320 sets per batch). Here each step's features are
computed once, in evaluation mode, which for sets and voxels is the training mode too (only
image crops differ); batches then carry them as common.FROZEN_FEATURES_KEY. Rollouts still run
the encoder live on the policy's own observations.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from gsrl_jax.data.encoded_dataset import apply_packed, demo_steps
from gsrl_jax.data.robomimic_io import DatasetWriter, RobomimicDataset, dataset_fingerprint, derived_record
from gsrl_jax.rl.common import FROZEN_FEATURES_KEY
from gsrl_jax.rl.registry import LearnerState, learner_of

from experiments.run_keys import params_fingerprint

# Modalities whose encoder is the same function in training and evaluation mode.
EXACT_MODALITIES = ("points", "gaussians", "voxels", "low_dim")


def write_frozen_features(dataset: Path, out: Path, state: LearnerState, obs_keys: tuple[str, ...],
                          kept_keys: tuple[str, ...] = (), obs_transform=None, chunk: int = 64) -> Path:
    """A copy of `dataset` whose observations are `state`'s raw encoder features under
    FROZEN_FEATURES_KEY, plus `kept_keys` copied as they are (e.g. the object target).
    `obs_transform(obs dict of arrays) -> the encoder's inputs` maps the `obs_keys` read from
    the file, one step at a time (default: as float32). An existing `out` made from the same
    dataset and encoder parameters is reused."""
    if not state.config.freeze_encoder:
        raise ValueError("precomputed features stand in for a frozen encoder only (Config.freeze_encoder)")
    if state.obs_info.modality not in EXACT_MODALITIES:
        raise ValueError(f"the {state.obs_info.modality!r} encoder differs between training and evaluation "
                         "(random crops): its features cannot be computed once")
    algo = learner_of(state)
    made_from = {"source": dataset_fingerprint(dataset), "encoder": params_fingerprint(algo.encoder_params(state)),
                 "obs_keys": list(obs_keys), "kept_keys": list(kept_keys)}
    if derived_record(out, "frozen_features") == made_from:
        return out
    transform = obs_transform or (lambda obs: jax.tree.map(lambda x: x.astype(np.float32), obs))
    features = jax.jit(lambda obs: algo.raw_features(state, jax.vmap(transform)(obs)))
    with RobomimicDataset(dataset) as src, DatasetWriter(out, src.env_args, attrs={
            "source": str(dataset), "frozen_features": json.dumps(made_from)}) as dst:
        names = src.demo_names()
        demos = ((name, src.read_demo(name)) for name in names)
        steps = (((name, demo), demo_steps(demo, obs_keys)) for name, demo in demos)
        for (name, demo), feats in apply_packed(features, steps, chunk):
            feats = feats.astype(np.float32)
            kept = {k: demo["obs"][k] for k in kept_keys}
            next_kept = {k: demo["next_obs"][k] for k in kept_keys}
            dst.add_demo({**{k: demo[k] for k in ("states", "actions", "rewards", "dones") if k in demo},
                          "obs": {**kept, FROZEN_FEATURES_KEY: feats[:-1]},
                          "next_obs": {**next_kept, FROZEN_FEATURES_KEY: feats[1:]}}, name=name)
    return out
