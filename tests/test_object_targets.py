"""The auxiliary object-state loss: kept out of the policy's inputs, exact, and it teaches the
observation encoder where an object is."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.nets.obs_encoder import ObsEncoderConfig
from gsrl_jax.rl import bcq, common, iris, moments, object_targets
from gsrl_jax.rl.vae import VAEConfig
from gsrl_jax.types import Batch

N_POINTS, B, T, OBJECT_DIM = 6, 8, 3, 3
SPEC = {
    "robot0_eef_pos": jax.ShapeDtypeStruct((3,), jnp.float32),
    "robot0_eef_quat": jax.ShapeDtypeStruct((4,), jnp.float32),
    "robot0_gripper_qpos": jax.ShapeDtypeStruct((2,), jnp.float32),
    "points": jax.ShapeDtypeStruct((N_POINTS, 6), jnp.float32),
    object_targets.OBJECT_TARGET: jax.ShapeDtypeStruct((OBJECT_DIM,), jnp.float32),
}
VAE = VAEConfig(latent_dim=2, encoder_dims=(16,), decoder_dims=(16,), gmm_modes=2)


def config(**changes):
    base = iris.Config(planner_vae=VAE, value=bcq.Config(critic_dims=(8,), vae=VAE, share_encoder=True),
                       rnn_hidden=8, actor_dims=(8,), subgoal_horizon=T, rnn_horizon=T,
                       encoder=ObsEncoderConfig().small(), planner_lr=1e-3, actor_lr=3e-3)
    return dataclasses.replace(base, **changes)


def scene_batch(key) -> Batch:
    """Sets of grey points around one red point; the object's state is the red point's position
    relative to the hand (eef_pos), which only the set tells."""
    k_pts, k_red, k_eef, k_act = jax.random.split(key, 4)
    lead = (B, T)
    pts = jax.random.uniform(k_pts, lead + (N_POINTS, 3), minval=-0.3, maxval=0.3)
    red_slot = jax.random.randint(k_red, lead, 0, N_POINTS)
    is_red = jax.nn.one_hot(red_slot, N_POINTS)[..., None]
    rgb = is_red * jnp.array([1.0, 0.0, 0.0]) + (1 - is_red) * 0.5
    eef = jax.random.uniform(k_eef, lead + (3,), minval=-0.1, maxval=0.1)
    red_pos = jnp.sum(is_red * pts, axis=-2)
    obs = {"robot0_eef_pos": eef, "robot0_eef_quat": jnp.broadcast_to(jnp.array([1.0, 0, 0, 0]), lead + (4,)),
           "robot0_gripper_qpos": jnp.zeros(lead + (2,)), "points": jnp.concatenate([pts, rgb], -1),
           object_targets.OBJECT_TARGET: red_pos - eef}
    return Batch(obs, jax.random.uniform(k_act, lead + (3,), minval=-1, maxval=1), jnp.zeros(lead), obs,
                 jnp.zeros(lead))


def test_targets_stay_out_of_the_policy_spec():
    info = common.ObsInfo.from_spec(SPEC)
    assert info.modality == "points"
    assert object_targets.OBJECT_TARGET not in {k for k, _, _ in info.shapes}
    assert object_targets.OBJECT_TARGET not in info.example()
    assert info.target_dim(object_targets.OBJECT_TARGET) == OBJECT_DIM
    with pytest.raises(ValueError, match="no training target 'target/other'"):
        info.target_dim("target/other")
    spec = {k: v for k, v in SPEC.items() if not object_targets.is_target(k)}
    with pytest.raises(ValueError, match="target/object"):
        iris.init(jax.random.PRNGKey(0), spec, 3, config(aux_object_weight=1.0))


def test_object_loss_matches_a_float64_reference():
    rng = np.random.default_rng(0)
    feats, target = rng.normal(size=(5, 7)), rng.normal(size=(5, OBJECT_DIM)) * 0.05 + 0.3
    head = object_targets.ObjectHead(OBJECT_DIM)
    params = head.init(jax.random.PRNGKey(0), jnp.zeros((1, 7)))["params"]
    m = moments.update(moments.init(OBJECT_DIM), jnp.asarray(target, jnp.float32), 0.01)
    got = float(object_targets.loss(head, params, jnp.asarray(feats, jnp.float32), jnp.asarray(target, jnp.float32), m))
    kernel, bias = (np.asarray(params["Dense_0"][k], np.float64) for k in ("kernel", "bias"))
    mean, std = target.mean(0), target.std(0) + moments.EPS
    want = np.mean((feats @ kernel + bias - (target - mean) / std) ** 2)
    assert got == pytest.approx(want, rel=1e-5)


def test_the_auxiliary_gradient_reaches_the_encoder():
    """With the actor's head zeroed and the planner kept off the encoder, only the auxiliary
    loss can move the encoder: it moves with the weight and stays put without it."""
    moved = {}
    for weight in (0.0, 1.0):
        state = iris.init(jax.random.PRNGKey(0), SPEC, 3, config(aux_object_weight=weight,
                                                                 planner_trains_encoder=False))
        assert ("object_head" in state.actor.params) == (weight > 0)
        head = jax.tree.map(jnp.zeros_like, state.actor.params["head"])
        state = state.replace(actor=state.actor.replace(params={**state.actor.params, "head": head}))
        new, metrics = iris.update(state, scene_batch(jax.random.PRNGKey(1)))
        assert ("actor/object_loss" in metrics) == (weight > 0)
        moved[weight] = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
            jax.tree.leaves(state.actor.params["encoder"]), jax.tree.leaves(new.actor.params["encoder"])))
    assert moved[0.0] == 0.0
    assert moved[1.0] > 1e-5


@pytest.fixture(scope="module")
def trained():
    state = iris.init(jax.random.PRNGKey(0), SPEC, 3, config(aux_object_weight=1.0))
    losses = []
    for step in range(300):
        state, metrics = iris.update(state, scene_batch(jax.random.PRNGKey(100 + step)))
        losses.append(float(metrics["actor/object_loss"]))
    return state, losses


def test_the_auxiliary_loss_teaches_the_encoder_where_the_object_is(trained):
    """Predicting the targets' mean scores 1 on standardized targets; the head on the trained
    features reads the red point's offset from the hand back far better, on fresh scenes."""
    state, losses = trained
    assert np.mean(losses[:10]) > 0.6
    held_out = scene_batch(jax.random.PRNGKey(9999))
    feats = iris.features(state, held_out.obs)
    head = object_targets.ObjectHead(OBJECT_DIM)
    error = float(object_targets.loss(head, state.actor.params["object_head"], feats,
                                      held_out.obs[object_targets.OBJECT_TARGET], state.object_moments))
    assert error < 0.35, (error, losses[::50])
