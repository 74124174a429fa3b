"""BCQ, IQL and IRIS on a small synthetic offline task: 2-D point-mass reach with sparse reward.

The agent at p in [-1, 1]^2 must reach a goal g (given in the observation) by steps
p' = clip(p + 0.15 a); reward 1 and done when |p' - g| < 0.15. The offline data mixes noisy expert
episodes with uniformly random ones. Each learner must beat a random policy and the data's
mean action by a wide margin, and BCQ's/IQL's Q must rank transitions like their Monte-Carlo returns.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.rl import bcq, iql, iris
from gsrl_jax.rl.registry import LEARNERS
from gsrl_jax.rl.vae import VAEConfig
from gsrl_jax.types import Batch

STEP, RADIUS, HORIZON = 0.15, 0.15, 30
# gamma 0.9, not robomimic's 0.99: one step changes Q by 10 %, so a small net learns to rank actions
# within a few thousand updates (the learners get it through their config).
GAMMA = 0.9
ACTION_DIM = 2
N_EXPERT, N_RANDOM = 150, 150
OBS_SPEC = {
    "robot0_eef_pos": jax.ShapeDtypeStruct((3,), jnp.float32),
    "robot0_eef_quat": jax.ShapeDtypeStruct((4,), jnp.float32),
    "robot0_gripper_qpos": jax.ShapeDtypeStruct((2,), jnp.float32),
    "object": jax.ShapeDtypeStruct((3,), jnp.float32),
}


def make_obs(pos, goal):
    lead = pos.shape[:-1]
    zero = jnp.zeros(lead + (1,))
    return {
        "robot0_eef_pos": jnp.concatenate([pos, zero], -1),
        "robot0_eef_quat": jnp.broadcast_to(jnp.array([1.0, 0, 0, 0]), lead + (4,)),
        "robot0_gripper_qpos": jnp.zeros(lead + (2,)),
        "object": jnp.concatenate([goal, zero], -1),
    }


def env_step(pos, goal, action):
    new = jnp.clip(pos + STEP * jnp.clip(action, -1, 1), -1, 1)
    hit = jnp.linalg.norm(new - goal, axis=-1) < RADIUS
    return new, hit.astype(jnp.float32)


def sample_starts(key, n):
    """Start/goal pairs at least 0.6 apart."""
    k1, k2 = jax.random.split(key)
    pos = jax.random.uniform(k1, (4 * n, 2), minval=-1, maxval=1)
    goal = jax.random.uniform(k2, (4 * n, 2), minval=-1, maxval=1)
    far = np.asarray(jnp.linalg.norm(pos - goal, axis=-1) > 0.6)
    return pos[far][:n], goal[far][:n]


def expert_action(pos, goal, key, noise):
    d = goal - pos
    a = d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-6)
    return jnp.clip(a + noise * jax.random.normal(key, a.shape), -1, 1)


def collect(key, n, expert: bool):
    """Episodes as arrays (n, HORIZON, ...) plus a validity mask (steps up to and incl. done)."""
    k_start, k_act = jax.random.split(key)
    pos, goal = sample_starts(k_start, n)

    def step(carry, k):
        p, alive = carry
        a = expert_action(p, goal, k, 0.3) if expert else jax.random.uniform(k, p.shape, minval=-1, maxval=1)
        new, r = env_step(p, goal, a)
        out = (p, a, r * alive, new, alive)
        return (new, alive * (1 - r)), out

    _, (p, a, r, p2, valid) = jax.lax.scan(step, (pos, jnp.ones(n)), jax.random.split(k_act, HORIZON))
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    return dict(pos=swap(p), actions=swap(a), rewards=swap(r), next_pos=swap(p2), valid=swap(valid),
                goal=jnp.broadcast_to(goal[:, None], (n, HORIZON, 2)))


def returns_to_go(rewards):
    def back(g, r):
        g = r + GAMMA * g
        return g, g

    _, g = jax.lax.scan(back, jnp.zeros(rewards.shape[0]), rewards.T[::-1])
    return g[::-1].T


@pytest.fixture(scope="module")
def data():
    ke, kr = jax.random.split(jax.random.PRNGKey(0))
    eps = [collect(ke, N_EXPERT, True), collect(kr, N_RANDOM, False)]
    ep = {k: jnp.concatenate([e[k] for e in eps]) for k in eps[0]}
    ep["returns"] = returns_to_go(ep["rewards"])
    ep["dones"] = ep["rewards"]  # the episode ends at the first success
    ep["expert"] = jnp.broadcast_to((jnp.arange(N_EXPERT + N_RANDOM) < N_EXPERT)[:, None], ep["valid"].shape)
    flat_mask = np.asarray(ep["valid"]).reshape(-1) > 0
    flat = {k: np.asarray(v).reshape((-1,) + v.shape[2:])[flat_mask] for k, v in ep.items()}
    return ep, flat


def transition_batch(flat, idx):
    return Batch(make_obs(flat["pos"][idx], flat["goal"][idx]), flat["actions"][idx],
                 flat["rewards"][idx], make_obs(flat["next_pos"][idx], flat["goal"][idx]),
                 flat["dones"][idx])


def sequence_batch(ep, ep_idx, t0, length):
    """Sequences of `length` steps; past an episode's end the last valid step repeats (robomimic pads)."""
    last = jnp.sum(ep["valid"], axis=1).astype(jnp.int32) - 1  # index of the last valid step
    t = jnp.minimum(t0[:, None] + jnp.arange(length)[None], last[ep_idx][:, None])
    take = lambda x: x[ep_idx[:, None], t]  # noqa: E731
    return Batch(make_obs(take(ep["pos"]), take(ep["goal"])), take(ep["actions"]), take(ep["rewards"]),
                 make_obs(take(ep["next_pos"]), take(ep["goal"])), take(ep["dones"]))


def train(module, state, sample, steps):
    """`steps` updates in one jitted scan; `sample(key) -> Batch`."""

    @jax.jit
    def run(state, key):
        def body(s, k):
            s, m = module.update_step(s, sample(k))
            return s, m

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    state, metrics = run(state, jax.random.PRNGKey(1))
    return state, jax.tree.map(lambda x: x[-100:].mean(), metrics)


def evaluate(initial_carry, policy_step, n=200, seed=7):
    """Success rate of a recurrent-style policy over n episodes (one jit(vmap(scan)))."""
    pos, goal = sample_starts(jax.random.PRNGKey(seed), n)

    @jax.jit
    def run(pos, goal, key):
        def one(p, g, k):
            def step(carry, k):
                p, pc, done = carry
                a, pc = policy_step(make_obs(p, g), pc, k)
                new, r = env_step(p, g, a)
                new = jnp.where(done, p, new)
                return (new, pc, jnp.maximum(done, r)), None

            (_, _, done), _ = jax.lax.scan(step, (p, initial_carry(), 0.0), jax.random.split(k, HORIZON))
            return done

        return jax.vmap(one)(pos, goal, jax.random.split(key, pos.shape[0])).mean()

    return float(run(pos, goal, jax.random.PRNGKey(seed + 1)))


@pytest.fixture(scope="module")
def baselines(data):
    _, flat = data
    mean_action = jnp.asarray(flat["actions"].mean(0))
    random_rate = evaluate(lambda: (), lambda o, c, k: (jax.random.uniform(k, (ACTION_DIM,), minval=-1, maxval=1), c))
    mean_rate = evaluate(lambda: (), lambda o, c, k: (mean_action, c))
    return {"random": random_rate, "mean_action": mean_rate}


def spearman(x, y):
    rank = lambda v: np.argsort(np.argsort(v, kind="stable"), kind="stable").astype(float)  # noqa: E731
    # average ranks over ties so tied returns (e.g. the many zeros) don't count as order
    def avg_rank(v):
        r = rank(v)
        vals, inv = np.unique(v, return_inverse=True)
        sums = np.bincount(inv, r)
        return (sums / np.bincount(inv))[inv]

    return float(np.corrcoef(avg_rank(np.asarray(x)), avg_rank(np.asarray(y)))[0, 1])


SMALL_VAE = VAEConfig(latent_dim=4, kl_weight=0.05, encoder_dims=(64, 64), decoder_dims=(64, 64))
BATCH = 100


def uniform_transitions(flat):
    n = flat["pos"].shape[0]
    arrays = {k: jnp.asarray(v) for k, v in flat.items()}
    return lambda key: transition_batch(arrays, jax.random.randint(key, (BATCH,), 0, n))


@pytest.fixture(scope="module")
def trained_bcq(data):
    _, flat = data
    # Test-size overrides: small nets, faster target/VAE rates for a few thousand steps.
    config = bcq.Config(critic_dims=(64, 64), vae=SMALL_VAE, vae_lr=1e-3, target_tau=5e-3,
                        num_action_samples_rollout=32, discount=GAMMA)
    state = bcq.init(jax.random.PRNGKey(0), OBS_SPEC, ACTION_DIM, config)
    return train(bcq, state, uniform_transitions(flat), 3000)


@pytest.fixture(scope="module")
def trained_iql(data):
    _, flat = data
    config = iql.Config(critic_dims=(64, 64), actor_dims=(64, 64), critic_lr=1e-3, vf_lr=1e-3,
                        actor_lr=1e-3, target_tau=5e-3, discount=GAMMA,
                        beta=0.1)  # sharper than robomimic's 1: advantages here are ~0.05
    state = iql.init(jax.random.PRNGKey(0), OBS_SPEC, ACTION_DIM, config)
    return train(iql, state, uniform_transitions(flat), 3000)


@pytest.fixture(scope="module")
def trained_iris(data):
    ep, _ = data
    value = bcq.Config(critic_dims=(64, 64), vae=SMALL_VAE, vae_lr=1e-3, target_tau=5e-3,
                       num_action_samples_rollout=16, share_encoder=True, discount=GAMMA)
    config = iris.Config(planner_vae=dataclasses.replace(SMALL_VAE, kl_weight=5e-4, gmm_modes=10),
                         value=value, rnn_hidden=64, actor_dims=(64,), actor_lr=1e-3,
                         num_subgoal_samples=32)
    state = iris.init(jax.random.PRNGKey(0), OBS_SPEC, ACTION_DIM, config)
    length = jnp.sum(ep["valid"], axis=1).astype(jnp.int32)
    n_ep = length.shape[0]

    def sample(key):
        k1, k2 = jax.random.split(key)
        e = jax.random.randint(k1, (BATCH,), 0, n_ep)
        t0 = jax.random.randint(k2, (BATCH,), 0, length[e])
        return sequence_batch(ep, e, t0, config.subgoal_horizon)

    return train(iris, state, sample, 3000)


def test_baselines_are_weak(baselines):
    assert baselines["random"] < 0.25 and baselines["mean_action"] < 0.25, baselines


@pytest.mark.parametrize("name", ["bcq", "iql", "iris"])
def test_learner_beats_baselines(name, request, baselines):
    module = LEARNERS[name]
    state, metrics = request.getfixturevalue(f"trained_{name}")
    assert all(np.isfinite(float(v)) for v in metrics.values()), metrics
    rate = evaluate(lambda: module.initial_policy_state(state),
                    lambda o, c, k: module.policy_step(state, o, c, k), n=100)
    best_baseline = max(baselines.values())
    assert rate > 0.6 and rate > best_baseline + 0.4, (name, rate, baselines)


@pytest.mark.parametrize("name", ["bcq", "iql"])
def test_q_ranks_like_monte_carlo_returns(name, request, data):
    """On the expert episodes, whose behaviour is near-optimal, the learned Q must order
    transitions like their Monte-Carlo returns (random episodes' returns say little about Q)."""
    _, flat = data
    flat = {k: v[flat["expert"]] for k, v in flat.items()}
    module = {"bcq": bcq, "iql": iql}[name]
    state, _ = request.getfixturevalue(f"trained_{name}")
    q = module.q_value(state, make_obs(jnp.asarray(flat["pos"]), jnp.asarray(flat["goal"])),
                       jnp.asarray(flat["actions"]))
    rho = spearman(q, flat["returns"])
    assert rho > 0.6, (name, rho)
