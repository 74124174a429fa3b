"""Observation dict -> one feature vector: modality features concatenated with proprioception.

The observation contract (shared with gsrl_jax.data and gsrl_jax.evaluate): a dict of arrays with
the proprio keys below (robot1_* too for Transport) and exactly one modality key:
  "image"     (H, W, 3V) uint8, V camera views stacked along channels (84x84 by default)
  "points"    (N, 6)  float32 xyz + rgb
  "voxels"    (D, D, D, C) float32, channels last (D = 64, C = 4: occupancy + rgb)
  "gaussians" (N, 14) float32, `gsrl_jax.types.Gaussians.features()` order
  "low_dim" / "object" (K,) float32, a state-based run (passed through, as robomimic does)
As in robomimic's ObservationEncoder, low-dimensional keys are concatenated unencoded, and each
camera view gets its own VisualCore. Sets see their positions in each hand's frame too (set_inputs);
a Gaussian of zero opacity is an empty slot, which the set encoder does not attend to.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from gsrl_jax.nets.resnet import VisualCore
from gsrl_jax.nets.set_inputs import num_position_columns, set_inputs
from gsrl_jax.nets.set_transformer import SetTransformer
from gsrl_jax.nets.voxel_resnet import VoxelResNet

PROPRIO_SUFFIXES = ("eef_pos", "eef_quat", "gripper_qpos")  # robomimic's proprio for the paper
PROPRIO_SHAPES = {"eef_pos": (3,), "eef_quat": (4,), "gripper_qpos": (2,)}
MODALITY_RANKS = {"image": 3, "points": 2, "voxels": 4, "gaussians": 2, "low_dim": 1, "object": 1}
SET_FEATURES = {"points": 6, "gaussians": 14}


@dataclasses.dataclass(frozen=True)
class ObsEncoderConfig:
    feature_dim: int = 64  # robomimic obs encoder feature_dimension
    # image (robomimic VisualCore / CropRandomizer)
    crop_size: int = 76
    num_kp: int = 32
    resnet_widths: Sequence[int] = (64, 128, 256, 512)  # torchvision resnet18
    resnet_blocks: Sequence[int] = (2, 2, 2, 2)
    # points / gaussians
    set_dim: int = 128
    set_heads: int = 4
    set_inducing: int = 32
    set_blocks: int = 2
    # Keypoints over the set's positions (SetTransformer.num_keypoints): robomimic's image encoder
    # pools its feature maps into num_kp=32 keypoints; sets get the same number. 0 turns them off
    # (the paper's SetTransformer).
    set_keypoints: int = 32
    # What scores a set keypoint (SetTransformer.keypoint_scores): "features", the attention
    # blocks' output; "content", each element's own colour, opacity, scale and rotation, so
    # that a keypoint follows an object wherever it is placed.
    set_keypoint_scores: str = "features"
    # "bfloat16": the set encoder's activations in bfloat16 (SetTransformer.compute_dtype)
    set_compute_dtype: str = "float32"
    # Where a set modality's observation places things. "world_and_hands" (ours, see set_inputs):
    # each element's world position and its offset from each hand, beside the hands' world
    # positions. "hands": offsets from the hands only, and the features leave out the hands'
    # world positions, so the policy is unchanged when the whole scene and the robot move
    # together, and a behaviour seen at one cube placement applies wherever the same offset from
    # the hand recurs.
    set_frame: str = "world_and_hands"
    # voxels
    voxel_widths: Sequence[int] = (32, 64, 128, 256)
    voxel_blocks: Sequence[int] = (1, 1, 1, 1)

    def small(self) -> "ObsEncoderConfig":
        """A tiny variant for CPU tests and quick runs (same structure, fewer channels)."""
        return dataclasses.replace(
            self, feature_dim=16, num_kp=8, resnet_widths=(8, 8, 16, 16), resnet_blocks=(1, 1, 1, 1),
            set_dim=16, set_heads=2, set_inducing=4, set_blocks=1, set_keypoints=8, voxel_widths=(4, 8, 8, 16),
        )


SET_FRAMES = ("world_and_hands", "hands")


def feature_proprio_keys(modality: str, proprio_keys: Sequence[str], config: ObsEncoderConfig) -> tuple[str, ...]:
    """The proprio keys an ObsEncoder puts, in this order, before its modality features."""
    if config.set_frame not in SET_FRAMES:
        raise ValueError(f"ObsEncoderConfig.set_frame must be one of {SET_FRAMES}, got {config.set_frame!r}")
    if modality in SET_FEATURES and config.set_frame == "hands":
        return tuple(k for k in proprio_keys if not k.endswith("eef_pos"))
    return tuple(proprio_keys)


def parse_obs_spec(obs_spec: Mapping[str, jax.ShapeDtypeStruct]) -> tuple[str, tuple[str, ...]]:
    """Validate an observation spec; return (modality key, proprio keys in concatenation order)."""
    modality = [k for k in obs_spec if k in MODALITY_RANKS]
    if len(modality) != 1:
        raise ValueError(
            f"an observation needs exactly one modality key out of {sorted(MODALITY_RANKS)}, "
            f"got {sorted(obs_spec)}"
        )
    key = modality[0]
    shape = tuple(obs_spec[key].shape)
    if len(shape) != MODALITY_RANKS[key]:
        raise ValueError(f"obs '{key}' must have rank {MODALITY_RANKS[key]} (no batch dim), got {shape}")
    if key == "image" and shape[-1] % 3:
        raise ValueError(f"obs 'image' channels must be 3 per view, got shape {shape}")
    if key in SET_FEATURES and shape[-1] != SET_FEATURES[key]:
        raise ValueError(f"obs '{key}' must have {SET_FEATURES[key]} features, got shape {shape}")
    proprio = []
    for robot in ("robot0", "robot1"):
        for suffix in PROPRIO_SUFFIXES:
            name = f"{robot}_{suffix}"
            if name in obs_spec:
                if tuple(obs_spec[name].shape) != PROPRIO_SHAPES[suffix]:
                    raise ValueError(
                        f"obs '{name}' must have shape {PROPRIO_SHAPES[suffix]}, "
                        f"got {tuple(obs_spec[name].shape)}"
                    )
                proprio.append(name)
    unknown = sorted(set(obs_spec) - set(proprio) - {key})
    if unknown:
        raise ValueError(f"unknown observation keys {unknown}; expected proprio keys and one of "
                         f"{sorted(MODALITY_RANKS)}")
    return key, tuple(proprio)


def example_obs(obs_spec: Mapping[str, jax.ShapeDtypeStruct], batch_shape=(1,)) -> dict:
    """Zeros with the spec's shapes and dtypes (for `init`)."""
    return {k: jnp.zeros(tuple(batch_shape) + tuple(s.shape), s.dtype) for k, s in obs_spec.items()}


class ObsEncoder(nn.Module):
    """obs dict with leading batch dims (...) -> (..., features). `train` turns on image crops
    (needs the 'crop' rng)."""

    modality: str
    proprio_keys: tuple[str, ...]
    config: ObsEncoderConfig = ObsEncoderConfig()

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array], train: bool = False) -> jax.Array:
        c = self.config
        x = obs[self.modality]
        batch_shape = x.shape[: x.ndim - MODALITY_RANKS[self.modality]]
        x = x.reshape((-1,) + x.shape[len(batch_shape):])
        if self.modality == "image":
            views = x.shape[-1] // 3
            feats = [
                VisualCore(c.feature_dim, c.crop_size, c.num_kp, c.resnet_widths, c.resnet_blocks,
                           name=f"view_{v}")(x[..., 3 * v : 3 * v + 3], train)
                for v in range(views)
            ]
            x = jnp.concatenate(feats, axis=-1)
        elif self.modality in SET_FEATURES:
            # Gaussians with zero opacity are empty slots (a set padded to its static size)
            mask = x[..., -1] > 0.0 if self.modality == "gaussians" else None
            world = c.set_frame == "world_and_hands"
            x = SetTransformer(c.feature_dim, c.set_dim, c.set_heads, c.set_inducing, c.set_blocks,
                               num_keypoints=c.set_keypoints, keypoint_scores=c.set_keypoint_scores,
                               compute_dtype=c.set_compute_dtype,
                               position_features=num_position_columns(self.proprio_keys, world),
                               name=self.modality)(set_inputs(x, obs, self.proprio_keys, world), mask)
        elif self.modality == "voxels":
            x = VoxelResNet(c.feature_dim, c.voxel_widths, c.voxel_blocks, name="voxels")(x)
        else:
            x = x.astype(jnp.float32)
        x = x.reshape(batch_shape + x.shape[1:])
        keys = feature_proprio_keys(self.modality, self.proprio_keys, c)
        parts = [obs[k].astype(jnp.float32) for k in keys] + [x]
        return jnp.concatenate(parts, axis=-1)
