"""IRIS's shared observation encoder: one encode per update, trained by the actor and the planner."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.nets import obs_encoder
from gsrl_jax.nets.obs_encoder import ObsEncoderConfig
from gsrl_jax.rl import bcq, iris
from gsrl_jax.rl.vae import VAEConfig
from gsrl_jax.types import Batch

SPEC = {
    "robot0_eef_pos": jax.ShapeDtypeStruct((3,), jnp.float32),
    "robot0_eef_quat": jax.ShapeDtypeStruct((4,), jnp.float32),
    "robot0_gripper_qpos": jax.ShapeDtypeStruct((2,), jnp.float32),
    "points": jax.ShapeDtypeStruct((8, 6), jnp.float32),
}
VAE = VAEConfig(latent_dim=2, encoder_dims=(8,), decoder_dims=(8,), gmm_modes=2)
B, T = 4, 3


def config(**changes):
    base = iris.Config(planner_vae=VAE, value=bcq.Config(critic_dims=(8,), vae=VAE, share_encoder=True),
                       rnn_hidden=8, actor_dims=(8,), subgoal_horizon=T, rnn_horizon=T,
                       encoder=ObsEncoderConfig().small())
    return dataclasses.replace(base, **changes)


def batch(key):
    keys = jax.random.split(key, 8)
    obs = lambda k: {name: jax.random.normal(jax.random.fold_in(k, i), (B, T) + s.shape)  # noqa: E731
                     for i, (name, s) in enumerate(SPEC.items())}
    return Batch(obs(keys[0]), jax.random.uniform(keys[1], (B, T, 3), minval=-1, maxval=1),
                 jnp.zeros((B, T)), obs(keys[2]), jnp.zeros((B, T)))


def test_an_update_encodes_every_observation_once(monkeypatch):
    """The actor's sequence, s_1 and s_H go through the encoder in one (B, T + 2) call."""
    calls = []
    real = obs_encoder.set_inputs

    def counting(x, obs, keys, *rest):
        calls.append(x.shape)
        return real(x, obs, keys, *rest)

    monkeypatch.setattr(obs_encoder, "set_inputs", counting)
    state = iris.init(jax.random.PRNGKey(0), SPEC, 3, config())
    calls.clear()
    jax.make_jaxpr(iris.update_step)(state, batch(jax.random.PRNGKey(1)))
    assert calls == [(B * (T + 2), 8, 6)], calls


@pytest.mark.parametrize("subgoal", iris.SUBGOALS)
@pytest.mark.parametrize("trains", [True, False])
def test_planner_gradient_reaches_the_encoder_only_when_asked(trains, subgoal):
    """With the actor's head zeroed the actor's loss sends the encoder no gradient, so the
    encoder moves iff the planner's loss trains it, whichever part of z(s) the subgoal is."""
    c = config(planner_trains_encoder=trains, subgoal=subgoal)
    state = iris.init(jax.random.PRNGKey(0), SPEC, 3, c)
    b = batch(jax.random.PRNGKey(2))
    head = jax.tree.map(jnp.zeros_like, state.actor.params["head"])
    state = state.replace(actor=state.actor.replace(params={**state.actor.params, "head": head}))
    new, _ = iris.update(state, b)
    moved = max(float(jnp.max(jnp.abs(a - b_))) for a, b_ in
                zip(jax.tree.leaves(state.actor.params["encoder"]), jax.tree.leaves(new.actor.params["encoder"])))
    if trains:
        assert moved > 1e-5
    else:
        assert moved == 0.0


def test_policy_step_replans_in_standardized_feature_space():
    """Subgoals are IRIS features: z_now plus the cVAE's offset, standardized by the moments."""
    state = iris.init(jax.random.PRNGKey(0), SPEC, 3, config())
    for i in range(3):
        state, _ = iris.update(state, batch(jax.random.PRNGKey(10 + i)))
    obs = jax.tree.map(lambda x: x[0, 0], batch(jax.random.PRNGKey(20)).obs)
    z = iris.features(state, jax.tree.map(lambda x: x[None], obs))
    raw = (z * (jnp.sqrt(state.moments.var) + 1e-3)) + state.moments.mean
    assert np.all(np.isfinite(np.asarray(raw)))
    # the proprio part of the raw features is the observation itself (the identity in front)
    np.testing.assert_allclose(raw[0, :3], obs["robot0_eef_pos"], rtol=1e-4, atol=1e-4)
    action, carry = iris.policy_step(state, obs, iris.initial_policy_state(state), jax.random.PRNGKey(3))
    assert action.shape == (3,) and carry.subgoal.shape == (state.feature_dim,)


def test_proprio_subgoal_is_the_hands_part_of_the_features():
    """subgoal="proprio": the planner, the value and the actor's goal live in the 9 proprio dims
    at the front of z(s); a planned subgoal is z_now's proprio plus the cVAE's offset."""
    state = iris.init(jax.random.PRNGKey(0), SPEC, 3, config(subgoal="proprio"))
    assert state.subgoal_dim == 9 and state.feature_dim > 9
    for i in range(2):
        state, _ = iris.update(state, batch(jax.random.PRNGKey(30 + i)))
    obs = batch(jax.random.PRNGKey(40)).obs
    o0 = jax.tree.map(lambda x: x[:, 0], obs)
    z = iris.features(state, o0)
    key = jax.random.PRNGKey(5)
    goals = iris.sample_subgoals(state, z, key)
    assert goals.shape == (B, state.config.num_subgoal_samples, 9)
    # the cVAE's offsets, taken from the same draw, put back on the proprio part of z_now
    _, planner, _ = iris._nets(state.config, state.obs_info, 3, 9)
    cond = jnp.broadcast_to(z[:, None], (B, state.config.num_subgoal_samples, z.shape[-1]))
    offsets = planner.apply({"params": state.planner.params}, cond, key, method=iris.ConditionalVAE.sample)
    np.testing.assert_allclose(goals, offsets + z[:, None, :9], rtol=1e-6, atol=1e-6)
    planned = iris.plan(state, o0, key)
    assert planned.shape == (B, 9)
    one = jax.tree.map(lambda x: x[0], o0)
    action, carry = iris.policy_step(state, one, iris.initial_policy_state(state), key)
    assert action.shape == (3,) and carry.subgoal.shape == (9,)


def test_unknown_subgoal_is_refused():
    with pytest.raises(ValueError, match="subgoal"):
        iris.init(jax.random.PRNGKey(0), SPEC, 3, config(subgoal="object"))
