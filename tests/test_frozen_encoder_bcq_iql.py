"""BCQ and IQL started from a pretrained observation encoder and kept frozen: every network reads
the loaded encoder, no update moves it, and features computed once stand in for it exactly."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.nets.obs_encoder import ObsEncoderConfig
from gsrl_jax.rl import bcq, common, iql, object_pretraining
from gsrl_jax.rl.registry import learner_of
from gsrl_jax.rl.vae import VAEConfig
from gsrl_jax.types import Batch

from experiments import presets
from experiments.learner_configs import learner_config

ENCODER = ObsEncoderConfig().small()
N_POINTS, B = 12, 6
SPEC = {
    "robot0_eef_pos": jax.ShapeDtypeStruct((3,), jnp.float32),
    "robot0_eef_quat": jax.ShapeDtypeStruct((4,), jnp.float32),
    "robot0_gripper_qpos": jax.ShapeDtypeStruct((2,), jnp.float32),
    "points": jax.ShapeDtypeStruct((N_POINTS, 6), jnp.float32),
}


def _config(module, **changes):
    base = module.Config(encoder=ENCODER, critic_dims=(8,))
    if module is bcq:
        base = dataclasses.replace(base, vae=VAEConfig(latent_dim=2, encoder_dims=(8,), decoder_dims=(8,)),
                                   num_action_samples_rollout=5)
    else:
        base = dataclasses.replace(base, actor_dims=(8,))
    return dataclasses.replace(base, **changes)


def _obs(key, lead):
    k_pts, k_eef = jax.random.split(key)
    return {"robot0_eef_pos": jax.random.uniform(k_eef, lead + (3,), minval=-0.1, maxval=0.1),
            "robot0_eef_quat": jnp.broadcast_to(jnp.array([1.0, 0, 0, 0]), lead + (4,)),
            "robot0_gripper_qpos": jnp.zeros(lead + (2,)),
            "points": jax.random.uniform(k_pts, lead + (N_POINTS, 6), minval=-0.3, maxval=0.3)}


def _batch(key) -> Batch:
    k_obs, k_next, k_act, k_rew = jax.random.split(key, 4)
    return Batch(_obs(k_obs, (B,)), jax.random.uniform(k_act, (B, 3), minval=-1, maxval=1),
                 (jax.random.uniform(k_rew, (B,)) > 0.5).astype(jnp.float32), _obs(k_next, (B,)), jnp.zeros((B,)))


def _with_features(state, batch: Batch) -> Batch:
    algo = learner_of(state)
    swap = lambda obs: {common.FROZEN_FEATURES_KEY: algo.raw_features(state, obs)}  # noqa: E731
    return batch.replace(obs=swap(batch.obs), next_obs=swap(batch.next_obs))


@pytest.fixture(scope="module")
def pretrained_encoder():
    """An encoder of the learners' structure with parameters no learner's init draws."""
    state = object_pretraining.init(jax.random.PRNGKey(7), SPEC, ENCODER, 3, 1e-3)
    return object_pretraining.encoder_params(state)


def _encoders(state):
    """Every observation encoder's parameters a state holds, by network."""
    found = {"critic": state.critic.params["encoder"], "critic_target": state.critic_target["encoder"]}
    for name in ("vae", "vf", "actor"):
        network = getattr(state, name, None)
        if network is not None and "encoder" in network.params:
            found[name] = network.params["encoder"]
    return found


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("module", [bcq, iql], ids=["bcq", "iql"])
@pytest.mark.parametrize("share, standardize", [(False, False), (True, False), (True, True)],
                         ids=["own_encoders", "shared", "shared_standardized"])
def test_loaded_frozen_encoder_stays_and_precomputed_features_give_the_same_update(module, share, standardize,
                                                                                   pretrained_encoder):
    config = _config(module, share_encoder=share, freeze_encoder=True, standardize_features=standardize)
    state = module.load_encoder(module.init(jax.random.PRNGKey(0), SPEC, 3, config), pretrained_encoder)
    stacked = set() if share else {"critic", "critic_target"}  # an ensemble's n encoders
    for name, params in _encoders(state).items():  # every network starts from the loaded encoder
        members = range(config.num_critics) if name in stacked else [None]
        for m in members:
            _same(params if m is None else jax.tree.map(lambda p: p[m], params), pretrained_encoder)
    a = b = state
    for step in range(3):
        batch = _batch(jax.random.PRNGKey(10 + step))
        a, metrics_a = module.update(a, batch)
        b, metrics_b = module.update(b, _with_features(b, batch))
        for k in metrics_a:
            np.testing.assert_allclose(np.asarray(metrics_a[k]), np.asarray(metrics_b[k]), rtol=2e-5, atol=1e-6,
                                       err_msg=k)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-5, atol=1e-6)
    for name in _encoders(state):  # neither path moved any encoder
        _same(_encoders(a)[name], _encoders(state)[name])
    heads_moved = any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(
        jax.tree.leaves(a.critic.params["head"]), jax.tree.leaves(state.critic.params["head"])))
    assert heads_moved, "the critic's head must still learn"
    obs = jax.tree.map(lambda x: x[0], _obs(jax.random.PRNGKey(20), (1,)))
    action_a, _ = module.policy_step(a, obs, (), jax.random.PRNGKey(1))
    action_b, _ = module.policy_step(b, obs, (), jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.asarray(action_a), np.asarray(action_b), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("module", [bcq, iql], ids=["bcq", "iql"])
def test_a_trained_encoder_moves_and_refuses_precomputed_features(module, pretrained_encoder):
    state = module.load_encoder(module.init(jax.random.PRNGKey(0), SPEC, 3, _config(module, share_encoder=True)),
                                pretrained_encoder)
    moved, _ = module.update(state, _batch(jax.random.PRNGKey(3)))
    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(
        jax.tree.leaves(moved.critic.params["encoder"]), jax.tree.leaves(pretrained_encoder)))
    with pytest.raises(ValueError, match="frozen"):
        module.update(state, _with_features(state, _batch(jax.random.PRNGKey(1))))


@pytest.mark.parametrize("module", [bcq, iql], ids=["bcq", "iql"])
def test_load_encoder_refuses_another_encoders_parameters(module):
    state = module.init(jax.random.PRNGKey(0), SPEC, 3, _config(module))
    other = object_pretraining.init(jax.random.PRNGKey(7), SPEC, dataclasses.replace(ENCODER, set_dim=24), 3, 1e-3)
    with pytest.raises(ValueError, match="do not fit"):
        module.load_encoder(state, object_pretraining.encoder_params(other))


def test_the_cpu_preset_gives_bcq_and_iql_one_frozen_shared_encoder():
    for algo in ("bcq", "iql"):
        cpu = learner_config(algo, presets.CPU)
        assert cpu.freeze_encoder and cpu.share_encoder
        gpu = learner_config(algo, presets.GPU)  # the paper's learners: robomimic's own encoders
        assert not gpu.freeze_encoder and not gpu.share_encoder


@pytest.mark.parametrize("module", [bcq, iql], ids=["bcq", "iql"])
def test_standardized_features_follow_the_batches_statistics(module, pretrained_encoder):
    """The moments are the features' own: after 150 batches their mean and std match those of
    the features themselves (float64 statistics of the same draws), and the heads read features
    of unit scale; standardizing per-network encoders is refused."""
    config = _config(module, share_encoder=True, freeze_encoder=True, standardize_features=True)
    state = module.load_encoder(module.init(jax.random.PRNGKey(0), SPEC, 3, config), pretrained_encoder)
    update = jax.jit(module.update)
    seen = []
    for step in range(150):
        batch = _with_features(state, _batch(jax.random.PRNGKey(100 + step)))
        seen.append(np.asarray(batch.obs[common.FROZEN_FEATURES_KEY], np.float64))
        state, _ = update(state, batch)
    recent = np.concatenate(seen[-60:])  # the EMA weighs the last ~1 / 0.01 batches, all alike here
    np.testing.assert_allclose(np.asarray(state.moments.mean), recent.mean(0), atol=0.15 * recent.std(0).max())
    np.testing.assert_allclose(np.sqrt(np.asarray(state.moments.var)), recent.std(0), rtol=0.25)
    z = np.asarray(common.standardized(state.moments, jnp.asarray(recent, jnp.float32)))
    varying = recent.std(0) > 1e-6  # the fixed quaternion and gripper of these scenes stay 0
    assert varying.sum() >= 16
    np.testing.assert_allclose(z.std(0)[varying], 1.0, rtol=0.3)
    with pytest.raises(ValueError, match="share_encoder"):
        module.init(jax.random.PRNGKey(0), SPEC, 3, _config(module, standardize_features=True))
