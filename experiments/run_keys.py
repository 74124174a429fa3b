"""What a run folder's learner and caches were made from: fingerprints, the run key, and the
check that a rerun may resume a folder."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import jax
import numpy as np

from gsrl_jax.data.robomimic_io import dataset_fingerprint

from experiments.presets import RECORD_DEFAULTS, Preset

__all__ = ["StaleRunError", "SCHEDULE_FIELDS", "ENCODER_FIELDS", "fingerprint", "dataset_fingerprint",
           "params_fingerprint", "run_key", "check_resumable"]


class StaleRunError(RuntimeError):
    """A run folder holds a learner trained with other settings than the ones asked for."""


# Preset fields that only schedule training and evaluation, or say when the evaluation compiles
# and the re-placed views are built:
# a rerun that changes them continues the same learner (e.g. more learner_steps resume from the
# last checkpoint).
SCHEDULE_FIELDS = ("learner_steps", "eval_every", "checkpoint_every", "video_envs", "compile_eval_ahead",
                   "replacements_ahead")
# Preset fields the Gaussian encoder (and its multi-view data) depends on.
ENCODER_FIELDS = ("multiview_states", "multiview_arc_views", "encoder_image_size", "encoder_depth_steps",
                  "encoder_render_steps", "encoder_raster_capacity", "encoder_gaussians", "real_depth")


def fingerprint(value) -> str:
    return hashlib.sha1(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:10]


def run_key(args, preset: Preset) -> dict:
    """What a run folder's learner was trained with: the preset bar its schedule, the dataset."""
    fields = {k: v for k, v in dataclasses.asdict(preset).items() if k not in SCHEDULE_FIELDS}
    return {"preset": fields, "dataset": None if args.dataset is None else dataset_fingerprint(args.dataset)}


def check_resumable(old: dict, new: dict, workdir: Path) -> None:
    """Raise StaleRunError naming what differs when a run folder's learner was trained otherwise."""
    # a field the old record predates meant what preset_from_record says it meant
    old_preset = {**RECORD_DEFAULTS, **old["preset"]}
    diff = {k: (old_preset.get(k), v) for k, v in new["preset"].items() if old_preset.get(k) != v}
    diff.update({k: (old.get(k), v) for k, v in new.items() if k != "preset" and old.get(k) != v})
    if diff:
        raise StaleRunError(f"{workdir} holds a learner trained with other settings {diff} (old, new); "
                            "use another --out or delete that folder")


def params_fingerprint(params) -> str:
    """A short hash of every parameter array (which encoder made a pre-encoded dataset)."""
    digest = hashlib.sha1()
    for leaf in jax.tree.leaves(params):
        digest.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return digest.hexdigest()[:16]
