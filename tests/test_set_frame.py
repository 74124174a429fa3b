"""ObsEncoderConfig.set_frame: a set modality seen from the hands alone is unchanged when the scene
and the robot move together, and its features leave the hands' world positions out."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from experiments import learner_configs
from experiments.presets import CPU
from gsrl_jax.nets.obs_encoder import ObsEncoder, ObsEncoderConfig, feature_proprio_keys
from gsrl_jax.rl import common, iris
from config_fields import nested_values

KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def _obs(key, n=24):
    k1, k2, k3 = jax.random.split(key, 3)
    gaussians = jax.random.uniform(k1, (3, n, 14), minval=0.05, maxval=1.0)
    return {"robot0_eef_pos": jax.random.normal(k2, (3, 3)) * 0.1 + jnp.array([0.0, 0.0, 1.0]),
            "robot0_eef_quat": jax.random.normal(k3, (3, 4)),
            "robot0_gripper_qpos": jnp.full((3, 2), 0.02), "gaussians": gaussians}


def _translated(obs, offset):
    out = dict(obs)
    out["robot0_eef_pos"] = obs["robot0_eef_pos"] + offset
    out["gaussians"] = obs["gaussians"].at[..., :3].add(offset)
    return out


@pytest.fixture(scope="module")
def encoders():
    obs = _obs(jax.random.PRNGKey(0))
    out = {}
    for frame in ("world_and_hands", "hands"):
        encoder = ObsEncoder("gaussians", KEYS, dataclasses.replace(ObsEncoderConfig().small(), set_frame=frame))
        out[frame] = (encoder, encoder.init(jax.random.PRNGKey(1), obs))
    return obs, out


@pytest.mark.parametrize("frame", ["world_and_hands", "hands"])
def test_features_move_with_the_scene_only_in_the_world_frame(encoders, frame):
    obs, nets = encoders
    encoder, params = nets[frame]
    moved = _translated(obs, jnp.array([0.07, -0.05, 0.03]))
    change = float(jnp.max(jnp.abs(encoder.apply(params, obs) - encoder.apply(params, moved))))
    if frame == "hands":
        assert change < 1e-4, change
    else:
        assert change > 1e-2, change


def test_hands_frame_features_leave_the_hands_world_position_out(encoders):
    obs, nets = encoders
    world = nets["world_and_hands"][0].apply(nets["world_and_hands"][1], obs)
    hands = nets["hands"][0].apply(nets["hands"][1], obs)
    assert hands.shape[-1] == world.shape[-1] - 3
    proprio = jnp.concatenate([obs["robot0_eef_quat"], obs["robot0_gripper_qpos"]], axis=-1)
    assert jnp.array_equal(hands[:, :6], proprio)
    assert jnp.array_equal(world[:, :3], obs["robot0_eef_pos"])


def test_the_frame_applies_to_set_modalities_only():
    hands = dataclasses.replace(ObsEncoderConfig(), set_frame="hands")
    assert feature_proprio_keys("image", KEYS, hands) == KEYS
    assert feature_proprio_keys("points", KEYS, hands) == KEYS[1:]
    with pytest.raises(ValueError, match="set_frame"):
        feature_proprio_keys("gaussians", KEYS, dataclasses.replace(hands, set_frame="hand"))


def test_iris_proprio_subgoal_is_what_the_hands_frame_keeps():
    spec = {k: jax.ShapeDtypeStruct(v.shape[1:], v.dtype) for k, v in _obs(jax.random.PRNGKey(2)).items()}
    config = iris.Config().small()
    config = dataclasses.replace(config, subgoal="proprio",
                                 encoder=dataclasses.replace(config.encoder, set_frame="hands"))
    info = common.ObsInfo.from_spec(spec)
    assert iris.subgoal_dim(config, info, 22) == 6  # quaternion and gripper, no position


@pytest.mark.parametrize("algo", ["bcq", "iql", "iris"])
def test_the_preset_frame_reaches_every_encoder(algo):
    preset = dataclasses.replace(CPU, set_frame="hands")
    config = learner_configs.learner_config(algo, preset)
    frames = nested_values(config, lambda name, value: isinstance(value, ObsEncoderConfig))
    assert frames and all(e.set_frame == "hands" for e in frames)
