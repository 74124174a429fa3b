"""Preset values are checked before any work starts, each bad one named."""

import dataclasses

import pytest

from experiments.presets import PRESETS, apply_overrides, check


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_passes_its_own_check(name):
    check(PRESETS[name])


@pytest.mark.parametrize("item, message", [
    ("learner_steps=0", "learner_steps=0: must be >= 1"),
    ("eval_every=0", "eval_every=0: must be >= 1"),
    ("checkpoint_every=0", "checkpoint_every=0: must be >= 1"),
    ("learner_lr_floor=nan", "learner_lr_floor=nan: must be a finite number >= 0"),
    ("learner_lr_floor=-1", "learner_lr_floor=-1.0: must be a finite number >= 0"),
    ("multiview_arc_views=1", "stage 2 needs >= 2 arc views"),
    ("encoder_image_size=40", "multiple of 16"),
    ("horizon=0", "horizon=0: must be >= 1 or None"),
    ("video_envs=99", "video_envs=99: must be <= num_rollouts"),
    ("set_compute_dtype=float16", "set_compute_dtype='float16': must be 'float32' or 'bfloat16'"),
    ("gaussian_crop_fill=pad", "gaussian_crop_fill='pad': must be one of"),
    ("set_keypoint_scores=colour", "set_keypoint_scores='colour': must be one of"),
    ("num_gaussians=256", "encoder_gaussians=512 must equal num_gaussians=256"),
])
def test_bad_values_are_named_before_work_starts(item, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        apply_overrides(PRESETS["cpu"], [item])


def test_good_overrides_apply():
    new = apply_overrides(PRESETS["cpu"], ["learner_steps=7", "horizon=none", "real_depth=true"])
    assert new == dataclasses.replace(PRESETS["cpu"], learner_steps=7, horizon=None, real_depth=True)


def test_compact_fill_reads_at_most_what_the_encoder_makes():
    compact = apply_overrides(PRESETS["cpu"], ["gaussian_crop_fill=compact", "encoder_gaussians=0"])
    assert compact.encoder_gaussians == 0  # every pixel: any policy count up to it
    with pytest.raises(ValueError, match="encoder_gaussians=256 < num_gaussians=512"):
        apply_overrides(PRESETS["cpu"], ["gaussian_crop_fill=compact", "encoder_gaussians=256"])
