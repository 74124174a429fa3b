"""Pretraining an observation encoder on the object state, and IRIS starting from it, frozen."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.nets.obs_encoder import ObsEncoderConfig
from gsrl_jax.rl import iris, object_pretraining, object_targets

from experiments import presets
from experiments.learner_configs import learner_config
from test_object_targets import OBJECT_DIM, SPEC, config, scene_batch

ENCODER = ObsEncoderConfig().small()


def _split(batch):
    obs, targets = object_targets.split(batch.obs)
    return obs, targets[object_targets.OBJECT_TARGET]


@pytest.fixture(scope="module")
def pretrained():
    state = object_pretraining.init(jax.random.PRNGKey(0), SPEC, ENCODER, OBJECT_DIM, 3e-3)
    losses = []
    for step in range(300):
        obs, target = _split(scene_batch(jax.random.PRNGKey(100 + step)))
        state, metrics = object_pretraining.update(state, obs, target, jax.random.PRNGKey(step))
        losses.append(float(metrics["loss"]))
    return state, losses


def test_pretraining_reads_the_object_on_fresh_scenes(pretrained):
    """Against the baseline of predicting the targets' mean (its error is the targets' spread),
    the head on the pretrained encoder places the red point's offset from the hand far closer,
    in metres, on scenes it never saw."""
    state, losses = pretrained
    obs, target = _split(scene_batch(jax.random.PRNGKey(9999)))
    error = float(jnp.mean(jnp.linalg.norm(object_pretraining.read_objects(state, obs) - target, axis=-1)))
    baseline = float(jnp.mean(jnp.linalg.norm(target - state.moments.mean, axis=-1)))
    assert np.mean(losses[:10]) > 0.6
    assert error < 0.5 * baseline, (error, baseline, losses[::50])


def test_pretraining_needs_a_target():
    with pytest.raises(ValueError, match=">= 1 dimension"):
        object_pretraining.init(jax.random.PRNGKey(0), SPEC, ENCODER, 0, 1e-3)


def test_iris_starts_from_the_pretrained_encoder_and_keeps_it_frozen(pretrained):
    state_pre, _ = pretrained
    spec = {k: v for k, v in SPEC.items() if not object_targets.is_target(k)}
    learner = iris.init(jax.random.PRNGKey(1), spec, 3, config(encoder=ENCODER, freeze_encoder=True))
    learner = iris.load_encoder(learner, object_pretraining.encoder_params(state_pre))
    batch = scene_batch(jax.random.PRNGKey(5))
    batch = batch.replace(obs=_split(batch)[0], next_obs=_split(batch)[0])
    new, _ = iris.update(learner, batch)
    for before, after in zip(jax.tree.leaves(object_pretraining.encoder_params(state_pre)),
                             jax.tree.leaves(new.actor.params["encoder"])):
        np.testing.assert_array_equal(np.asarray(before), np.asarray(after))
    moved = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
        jax.tree.leaves(learner.actor.params["head"]), jax.tree.leaves(new.actor.params["head"])))
    assert moved > 1e-5  # the actor still learns
    # unfrozen, the same update moves the encoder
    free = iris.load_encoder(iris.init(jax.random.PRNGKey(1), spec, 3, config(encoder=ENCODER)),
                             object_pretraining.encoder_params(state_pre))
    free_new, _ = iris.update(free, batch)
    assert max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
        jax.tree.leaves(free.actor.params["encoder"]), jax.tree.leaves(free_new.actor.params["encoder"]))) > 1e-6


def test_load_encoder_refuses_parameters_of_another_encoder(pretrained):
    state_pre, _ = pretrained
    spec = {k: v for k, v in SPEC.items() if not object_targets.is_target(k)}
    wider = dataclasses.replace(ENCODER, set_dim=32)
    learner = iris.init(jax.random.PRNGKey(1), spec, 3, config(encoder=wider))
    with pytest.raises(ValueError, match="do not fit"):
        iris.load_encoder(learner, object_pretraining.encoder_params(state_pre))


def test_preset_switches_reach_iris_and_a_frozen_untrained_encoder_is_refused():
    preset = presets.apply_overrides(presets.CPU, ["object_pretrain_steps=10", "freeze_pretrained_encoder=true"])
    assert learner_config("iris", preset).freeze_encoder
    assert not learner_config("iris", presets.CPU).freeze_encoder
    with pytest.raises(ValueError, match="needs object_pretrain_steps >= 1"):
        presets.apply_overrides(presets.CPU, ["freeze_pretrained_encoder=true"])
    old = {k: v for k, v in dataclasses.asdict(presets.CPU).items()
           if k not in ("object_pretrain_steps", "freeze_pretrained_encoder")}
    restored = presets.preset_from_record(old)
    assert restored.object_pretrain_steps == 0 and not restored.freeze_pretrained_encoder


def test_object_shift_moves_the_object_and_its_label_alike():
    from gsrl_jax.data.object_shift import layout_for, shift_object

    layout = layout_for("lift")
    cube = np.array([0.02, -0.01, 0.83])
    hand = np.array([0.0, 0.0, 1.0])
    target = jnp.asarray(np.concatenate([cube, [0, 0, 0, 1], cube - hand]), jnp.float32)
    xyz = np.array([cube + [0.01, 0.0, 0.01],  # on the cube
                    cube + [0.0, 0.02, -0.005],  # on the cube, below its centre
                    cube + [0.03, 0.0, -0.025],  # the table beside it
                    cube + [0.0, 0.0, 0.2],  # the hand, above it
                    cube + [0.005, 0.0, 0.0]])  # an empty slot at the cube
    gaussians = np.zeros((5, 14), np.float32)
    gaussians[:, :3] = xyz
    gaussians[:4, -1] = 0.9
    moved, shifted = shift_object(jax.random.PRNGKey(3), jnp.asarray(gaussians), target, layout, 0.03)
    offset = np.asarray(shifted[0:3] - target[0:3])
    assert 1e-4 < np.abs(offset[:2]).max() <= 0.03 and offset[2] == 0.0
    np.testing.assert_allclose(np.asarray(shifted[7:10] - target[7:10]), offset, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(shifted[3:7]), np.asarray(target[3:7]))
    np.testing.assert_allclose(np.asarray(moved[:2, :3]) - xyz[:2], np.stack([offset] * 2), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(moved[2:]), gaussians[2:])
    np.testing.assert_array_equal(np.asarray(moved[:, 3:]), gaussians[:, 3:])
    with pytest.raises(ValueError, match="not 'can'"):
        layout_for("can")
