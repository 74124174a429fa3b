"""A learner's config at a preset's sizes: robomimic's crop ratio, the set encoder's fields,
the learning-rate floor and decay, the policy's parameter average, the auxiliary object loss, the
frozen pretrained encoder (shared by BCQ's and IQL's networks) and IRIS's planner KL and subgoal,
over each learner's own (or small) config."""

from __future__ import annotations

import dataclasses

from gsrl_jax.nets.obs_encoder import ObsEncoderConfig
from gsrl_jax.rl.registry import learner

from experiments.presets import Preset


def _rewrite_fields(config, rewrite):
    """`config` with `rewrite(name, value)` applied to each of its fields, descending into nested
    config dataclasses wherever `rewrite` leaves a field as it was."""
    changes = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        new = rewrite(field.name, value)
        if new is value and dataclasses.is_dataclass(value) and not isinstance(value, type):
            new = _rewrite_fields(value, rewrite)
        if new is not value:
            changes[field.name] = new
    return dataclasses.replace(config, **changes) if changes else config


def _raise_learning_rates(config, floor: float):
    """Every `*_lr` field of a learner config (nested configs included) raised to >= floor."""
    return _rewrite_fields(config, lambda name, value: floor
                           if name.endswith("_lr") and isinstance(value, float) and value < floor else value)


# robomimic's image crop: 76x76 random crops of 84x84 images (CropRandomizer), a 76/84 ratio.
ROBOMIMIC_CROP_RATIO = 76 / 84


def _crop_for(config, image_size: int):
    """`config` with every observation encoder's crop scaled to `image_size` by robomimic's
    ratio (84 -> 76, the cpu preset's 32 -> 29); a fixed 76 cannot crop smaller images."""
    crop = round(image_size * ROBOMIMIC_CROP_RATIO)
    return _rewrite_fields(config, lambda name, value: dataclasses.replace(value, crop_size=crop)
                           if isinstance(value, ObsEncoderConfig) else value)


def _set_encoder_for(config, preset: Preset):
    """`config` with every observation encoder's set keypoints, precision, frame and (unless 0)
    width the preset's."""
    sizes = {"set_keypoints": preset.set_keypoints, "set_keypoint_scores": preset.set_keypoint_scores,
             "set_compute_dtype": preset.set_compute_dtype,
             "set_frame": preset.set_frame,
             **({"set_dim": preset.set_width} if preset.set_width else {})}
    return _rewrite_fields(config, lambda name, value: dataclasses.replace(value, **sizes)
                           if isinstance(value, ObsEncoderConfig) else value)


def learner_config(algo: str, preset: Preset):
    config = _crop_for(_network_config(algo, preset), preset.image_size)
    config = _set_encoder_for(config, preset)
    if preset.learner_lr_floor > 0:
        config = _raise_learning_rates(config, preset.learner_lr_floor)
    from_preset = {"policy_average_decay": preset.policy_average_decay,
                   "aux_object_weight": preset.aux_object_weight,
                   "freeze_encoder": preset.freeze_pretrained_encoder,
                   "lr_decay_steps": preset.learner_steps if preset.learner_lr_decay else 0}
    config = _rewrite_fields(config, lambda name, value: from_preset.get(name, value))
    if algo in ("bcq", "iql") and preset.object_pretrain_steps > 0 and preset.freeze_pretrained_encoder:
        # one frozen pretrained encoder serves every network: the per-network copies robomimic
        # keeps would compute the same function, once per network at every rollout step
        config = dataclasses.replace(config, share_encoder=True)
    if algo in ("bcq", "iql"):
        config = dataclasses.replace(config, standardize_features=preset.bcq_iql_standardize_features)
    if algo == "iris":
        config = dataclasses.replace(config, planner_vae=dataclasses.replace(
            config.planner_vae, kl_weight=preset.planner_kl_weight), subgoal=preset.iris_subgoal)
    return config


def _network_config(algo: str, preset: Preset):
    config = learner(algo).Config()
    return config.small() if preset.small_networks else config


def sequence_length(algo: str, config) -> int:
    if algo == "iris":
        return max(config.subgoal_horizon, config.rnn_horizon)
    return 1
