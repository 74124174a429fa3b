"""Loss pieces of the learners against plain float64 references, and orbax resume."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.rl import bcq, checkpoint, iql, iris
from gsrl_jax.rl.vae import ConditionalVAE, VAEConfig
from gsrl_jax.types import Batch


def test_expectile_loss_at_half_is_half_the_mse():
    """robomimic's (and the IQL paper's) weight |tau - 1(u < 0)| is 0.5 at tau = 0.5, so the
    expectile loss there is exactly MSE / 2: the same minimiser and, under Adam, the same steps."""
    u = np.random.default_rng(0).normal(size=1000)
    np.testing.assert_allclose(float(iql.expectile_loss(jnp.asarray(u), 0.5)), 0.5 * np.mean(u**2), rtol=1e-6)


def test_expectile_loss_matches_reference_and_its_minimiser_is_the_expectile():
    u = np.random.default_rng(1).normal(size=500)
    ref = np.mean(np.where(u > 0, 0.9, 0.1) * u**2)
    np.testing.assert_allclose(float(iql.expectile_loss(jnp.asarray(u), 0.9)), ref, rtol=1e-6)
    # the 0.9-expectile m of samples x solves 0.9 E[(x-m)+] = 0.1 E[(m-x)+]; it beats the mean
    x = np.random.default_rng(2).normal(size=2000)
    grid = np.linspace(-1, 2, 3001)
    m = grid[np.argmin([float(iql.expectile_loss(jnp.asarray(x - g), 0.9)) for g in grid[::10]]) * 10]
    assert m > x.mean() + 0.5
    np.testing.assert_allclose(0.9 * np.mean(np.maximum(x - m, 0)), 0.1 * np.mean(np.maximum(m - x, 0)), rtol=0.05)


def test_gaussian_log_prob_matches_reference():
    rng = np.random.default_rng(3)
    mean, std, x = rng.normal(size=(4, 3)), rng.uniform(0.1, 2, size=(4, 3)), rng.normal(size=(4, 3))
    ref = np.sum(-0.5 * ((x - mean) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi)), -1)
    np.testing.assert_allclose(iql.gaussian_log_prob(*map(jnp.asarray, (mean, std, x))), ref, rtol=1e-5)


@pytest.mark.parametrize("modes", [0, 3])
def test_vae_kl_matches_float64_reference(modes):
    vae = ConditionalVAE(2, VAEConfig(latent_dim=3, encoder_dims=(8,), decoder_dims=(8,), gmm_modes=modes), squash=True)
    x, cond = jnp.ones((5, 2)), jnp.ones((5, 4))
    params = vae.init(jax.random.PRNGKey(0), x, cond, jax.random.PRNGKey(1))
    rng = np.random.default_rng(4)
    mu, logvar, z = rng.normal(size=(5, 3)), rng.normal(size=(5, 3)) * 0.5, rng.normal(size=(5, 3))
    kl = float(vae.apply(params, *map(jnp.asarray, (mu, logvar, z)), method=ConditionalVAE.kl))
    if modes == 0:
        ref = np.mean(-0.5 * np.sum(1 + logvar - mu**2 - np.exp(logvar), -1))
    else:
        pm = np.asarray(params["params"]["prior_means"], np.float64)
        pv = np.exp(np.asarray(params["params"]["prior_logvars"], np.float64))

        def log_n(x, m, v):
            return -0.5 * np.sum(np.log(2 * np.pi * v) + (x - m) ** 2 / v, -1)

        log_q = log_n(z, mu, np.exp(logvar))
        comp = np.stack([log_n(z, pm[k], pv[k]) for k in range(modes)], -1) - np.log(modes)
        log_p = np.log(np.sum(np.exp(comp), -1))
        ref = np.mean(log_q - log_p)
    np.testing.assert_allclose(kl, ref, rtol=1e-4)


# --- orbax resume -----------------------------------------------------------------------------

SPEC = {
    "robot0_eef_pos": jax.ShapeDtypeStruct((3,), jnp.float32),
    "robot0_eef_quat": jax.ShapeDtypeStruct((4,), jnp.float32),
    "robot0_gripper_qpos": jax.ShapeDtypeStruct((2,), jnp.float32),
    "object": jax.ShapeDtypeStruct((5,), jnp.float32),
}
TINY_VAE = VAEConfig(latent_dim=2, encoder_dims=(8,), decoder_dims=(8,))
CONFIGS = {
    "bcq": (bcq, bcq.Config(critic_dims=(8,), vae=TINY_VAE)),
    "iql": (iql, iql.Config(critic_dims=(8,), actor_dims=(8,))),
    "iris": (iris, iris.Config(planner_vae=dataclasses.replace(TINY_VAE, gmm_modes=2),
                               value=bcq.Config(critic_dims=(8,), vae=TINY_VAE, share_encoder=True),
                               rnn_hidden=8, actor_dims=(8,), subgoal_horizon=3)),
}


def make_batch(key, seq: int | None):
    lead = (16,) if seq is None else (16, seq)
    keys = jax.random.split(key, 6)
    obs = {k: jax.random.normal(jax.random.fold_in(keys[0], i), lead + s.shape) for i, (k, s) in enumerate(SPEC.items())}
    nxt = {k: jax.random.normal(jax.random.fold_in(keys[1], i), lead + s.shape) for i, (k, s) in enumerate(SPEC.items())}
    return Batch(obs, jax.random.uniform(keys[2], lead + (3,), minval=-1, maxval=1),
                 jax.random.bernoulli(keys[3], 0.3, lead).astype(jnp.float32), nxt,
                 jax.random.bernoulli(keys[4], 0.1, lead).astype(jnp.float32))


@pytest.mark.parametrize("name", ["bcq", "iris"])  # IQL's State has the same kinds of leaves as BCQ's
def test_orbax_resume_equals_uninterrupted_run(name, tmp_path):
    module, config = CONFIGS[name]
    seq = 3 if name == "iris" else None
    batches = [make_batch(jax.random.PRNGKey(100 + i), seq) for i in range(4)]
    state = module.init(jax.random.PRNGKey(0), SPEC, 3, config)
    for b in batches:
        state, _ = module.update(state, b)

    resumed = module.init(jax.random.PRNGKey(0), SPEC, 3, config)
    for b in batches[:2]:
        resumed, _ = module.update(resumed, b)
    checkpoint.save(tmp_path / "ckpt", 2, resumed)
    assert checkpoint.latest_step(tmp_path / "ckpt") == 2
    template = module.init(jax.random.PRNGKey(42), SPEC, 3, config)  # different values, same structure
    resumed = checkpoint.restore(tmp_path / "ckpt", template)
    for b in batches[2:]:
        resumed, _ = module.update(resumed, b)

    flat_a, tree_a = jax.tree.flatten(state)
    flat_b, tree_b = jax.tree.flatten(resumed)
    assert tree_a == tree_b  # same static parts too, so the jitted update is reused
    for a, b in zip(flat_a, flat_b):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # and the run did move: the template's params differ from the result
    assert not np.allclose(np.asarray(jax.tree.leaves(template)[-3]), np.asarray(jax.tree.leaves(resumed)[-3]))


def test_restore_without_checkpoint_fails_clearly(tmp_path):
    module, config = CONFIGS["iql"]
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        checkpoint.restore(tmp_path / "none", module.init(jax.random.PRNGKey(0), SPEC, 3, config))


def test_iris_batched_replanning_matches_one_env_at_a_time():
    """IRIS's custom vmap rule (plan only on steps where some env is due) must give what each
    environment would get alone, for a mix of due and not-due environments."""
    _, config = CONFIGS["iris"]
    state = iris.init(jax.random.PRNGKey(0), SPEC, 3, config)
    n = 4
    obs = {k: jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(3), i), (n,) + s.shape)
           for i, (k, s) in enumerate(SPEC.items())}
    keys = jax.random.split(jax.random.PRNGKey(9), n)
    carry = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), iris.initial_policy_state(state))
    carry = carry.replace(step=jnp.array([0, 3, 10, 7]), subgoal=jnp.ones((n, carry.subgoal.shape[-1])))
    step = jax.jit(iris.policy_step)
    actions, new = jax.jit(jax.vmap(iris.policy_step, in_axes=(None, 0, 0, 0)))(state, obs, carry, keys)
    for i in range(n):
        a, c = step(state, {k: v[i] for k, v in obs.items()}, jax.tree.map(lambda x: x[i], carry), keys[i])
        np.testing.assert_allclose(a, actions[i], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(c.subgoal, new.subgoal[i], rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(new.subgoal)[[1, 3]] == 1.0)  # not due: kept
    assert not np.allclose(np.asarray(new.subgoal)[[0, 2]], 1.0)  # due: replanned
    np.testing.assert_array_equal(new.step, carry.step + 1)


def test_every_learner_offers_the_learner_interface():
    from gsrl_jax.rl.registry import LEARNERS, Learner, learner

    assert set(LEARNERS) == {"bcq", "iql", "iris"}
    members = [m for m in vars(Learner) if not m.startswith("_")] + ["Config"]
    for name, module in LEARNERS.items():
        assert learner(name) is module
        for member in members:
            assert callable(getattr(module, member)), (name, member)
    with pytest.raises(ValueError, match="unknown learner 'sac'"):
        learner("sac")
