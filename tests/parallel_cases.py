"""Run in a subprocess with 4 fake CPU devices (XLA reads the device count at backend start).

Each case compares the sharded computation with the single-device one on the same inputs and
prints one JSON line of max abs differences.
"""

import json
import os
import sys

os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"

import gsrl_jax  # noqa: E402,F401  (adds the CPU fusion flag too)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from flax import linen as nn  # noqa: E402
from flax.training.train_state import TrainState  # noqa: E402

from gsrl_jax import parallel  # noqa: E402


class MLP(nn.Module):
    @nn.compact
    def __call__(self, x):
        return nn.Dense(1)(nn.relu(nn.Dense(32)(x)))


def _max_diff(a, b):
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def regression_update():
    """A TrainState update with per-example noise from the key: sharded == single device."""
    model = MLP()
    key = jax.random.PRNGKey(0)
    x = jax.random.normal(key, (64, 5))
    y = jnp.sin(x.sum(-1, keepdims=True))
    state = TrainState.create(apply_fn=model.apply, params=model.init(key, x[:1]), tx=optax.adam(1e-2))

    def update(state, batch):
        noise = 0.01 * jax.random.normal(jax.random.fold_in(key, state.step), batch["y"].shape)

        def loss_fn(params):
            return jnp.mean((state.apply_fn(params, batch["x"]) - batch["y"] - noise) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(state.params)
        return state.apply_gradients(grads=grads), {"loss": loss}

    mesh = parallel.make_mesh(4)
    single = parallel.data_parallel_update(update, None)
    sharded = parallel.data_parallel_update(update, mesh)
    s1, s4 = state, parallel.replicate(state, mesh)
    losses = []
    for _ in range(5):
        s1, m1 = single(s1, {"x": x, "y": y})
        s4, m4 = sharded(s4, parallel.shard_leading_axis({"x": x, "y": y}, mesh))
        losses.append((float(m1["loss"]), float(m4["loss"])))
    shardings = {str(leaf.sharding.spec) for leaf in jax.tree.leaves(s4.params)}
    return {"param_diff": _max_diff(s1.params, s4.params), "losses": losses,
            "devices": len(jax.devices()), "param_specs": sorted(shardings)}


def rollout_equality():
    """A vmapped random-walk 'rollout' sharded over env keys equals the unsharded one."""
    def rollout(params, env_keys):
        def one(k):
            def body(carry, _):
                pos, k = carry
                k, sub = jax.random.split(k)
                pos = pos + params * jax.random.normal(sub, (2,))
                return (pos, k), jnp.linalg.norm(pos)
            _, dist = jax.lax.scan(body, (jnp.zeros(2), k), None, length=20)
            return dist.max()
        return jax.vmap(one)(env_keys)

    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    mesh = parallel.make_mesh(4)
    a = parallel.sharded_over_envs(rollout, None)(jnp.float32(0.5), keys)
    b = parallel.sharded_over_envs(rollout, mesh)(jnp.float32(0.5), keys)
    return {"diff": float(jnp.max(jnp.abs(a - b))), "num_shards": len(b.sharding.device_set)}


def _point_set_spec():
    return {"robot0_eef_pos": jax.ShapeDtypeStruct((3,), jnp.float32),
            "points": jax.ShapeDtypeStruct((32, 6), jnp.float32)}


def _random_batch(key, batch, spec, action_dim=7):
    ko, kn, ka, kr = jax.random.split(key, 4)
    obs = {k: jax.random.normal(jax.random.fold_in(ko, i), (batch,) + s.shape) for i, (k, s) in enumerate(spec.items())}
    nxt = {k: jax.random.normal(jax.random.fold_in(kn, i), (batch,) + s.shape) for i, (k, s) in enumerate(spec.items())}
    from gsrl_jax.types import Batch

    return Batch(obs=obs, actions=jnp.tanh(jax.random.normal(ka, (batch, action_dim))),
                 rewards=(jax.random.uniform(kr, (batch,)) < 0.2).astype(jnp.float32),
                 next_obs=nxt, dones=jnp.zeros((batch,), jnp.float32))


def learner_updates():
    """BCQ and IQL (SetTransformer on points): 3 sharded updates == 3 single-device updates."""
    import dataclasses

    from gsrl_jax.rl import bcq, iql

    spec = _point_set_spec()
    out = {}
    for name, module, config in (
        ("bcq", bcq, dataclasses.replace(bcq.Config(), encoder=bcq.Config().encoder.small(), critic_dims=(32, 32),
                                         vae=dataclasses.replace(bcq.Config().vae, encoder_dims=(32,), decoder_dims=(32,)))),
        ("iql", iql, dataclasses.replace(iql.Config(), encoder=iql.Config().encoder.small(), critic_dims=(32, 32),
                                         actor_dims=(32, 32))),
    ):
        state = module.init(jax.random.PRNGKey(1), spec, 7, config)
        mesh = parallel.make_mesh(4)
        single = parallel.data_parallel_update(module.update_step, None)
        sharded = parallel.data_parallel_update(module.update_step, mesh)
        s1, s4 = state, parallel.replicate(state, mesh)
        for step in range(3):
            batch = _random_batch(jax.random.PRNGKey(10 + step), 16, spec)
            s1, m1 = single(s1, batch)
            s4, m4 = sharded(s4, parallel.shard_leading_axis(batch, mesh))
        scale = max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(s1.critic.params))
        diffs = jnp.concatenate([jnp.abs(x - y).ravel() for x, y in
                                 zip(jax.tree.leaves(s1.critic.params), jax.tree.leaves(s4.critic.params))])
        out[name] = {"param_diff": _max_diff(s1.critic.params, s4.critic.params), "scale": scale,
                     "fraction_over_half_lr": float(jnp.mean(diffs > 0.5 * config.critic_lr)),
                     "lr": config.critic_lr, "steps": 3,
                     # relative above 1: with set keypoints, BCQ's VAE KL on these random sets is ~1e5
                     "metric_diff": max(abs(float(m1[k]) - float(m4[k])) / max(1.0, abs(float(m1[k]))) for k in m1)}
    return out


def evaluator_rollouts():
    """gsrl_jax.evaluate.make_rollout on a small pure-JAX env: sharded == unsharded, same keys."""
    from gsrl_jax import evaluate
    from reach_env import Reach, observe

    def policy_step(gain, obs, carry, key):
        return jnp.concatenate([-gain * obs["pos"], jnp.zeros(5)]), carry

    config = evaluate.EvalConfig(num_rollouts=8)
    mesh = parallel.make_mesh(4)
    a = evaluate.make_rollout(Reach(), observe, policy_step, lambda p: (), config)(jnp.float32(2.0), jax.random.PRNGKey(5))
    b = evaluate.make_rollout(Reach(), observe, policy_step, lambda p: (), config, mesh=mesh)(jnp.float32(2.0), jax.random.PRNGKey(5))
    return {"same_success": bool((np.asarray(a.success) == np.asarray(b.success)).all()),
            "same_length": bool((np.asarray(a.episode_length) == np.asarray(b.episode_length)).all()),
            "success_rate": a.success_rate, "num_shards": len(b.success.sharding.device_set)}


def indivisible_batch_message():
    mesh = parallel.make_mesh(4)
    try:
        parallel.shard_leading_axis({"x": np.zeros((6, 2))}, mesh)
    except ValueError as err:
        return {"message": str(err)}
    return {"message": None}


if __name__ == "__main__":
    names = sys.argv[1:]
    print(json.dumps({name: globals()[name]() for name in names}))
