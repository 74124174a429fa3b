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
