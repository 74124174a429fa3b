"""The policy's parameter average: its recursion against a float64 reference, the networks a
rollout acts with, and a checkpoint round trip."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsrl_jax.rl import checkpoint, policy_average
from gsrl_jax.rl.common import make_train_state
# pytest puts this folder (no __init__.py) on sys.path, so the sibling module imports as is
from test_rl_parts import CONFIGS, SPEC, make_batch

DECAY = 0.9


def _reference_average(history: list[np.ndarray], decay: float) -> np.ndarray:
    """TensorFlow's ExponentialMovingAverage with num_updates, in float64: the average starts at
    the initial value and update t (0-based) uses min(decay, (1 + t) / (10 + t))."""
    avg = history[0].astype(np.float64)
    for t, value in enumerate(history[1:]):
        d = min(decay, (1.0 + t) / (10.0 + t))
        avg = d * avg + (1.0 - d) * value.astype(np.float64)
    return avg


def test_average_follows_the_float64_recursion():
    rng = np.random.default_rng(0)
    state = make_train_state({"w": jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)}, 0.05, DECAY)
    history = [np.asarray(state.params["w"])]
    for _ in range(30):
        grads = {"w": jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)}
        state = jax.jit(lambda s, g: s.apply_gradients(grads=g))(state, grads)
        history.append(np.asarray(state.params["w"]))
    np.testing.assert_allclose(np.asarray(state.averaged_params["w"]), _reference_average(history, DECAY),
                               rtol=1e-5, atol=1e-6)
    # the average lags the parameters: it is not the last value
    assert np.abs(np.asarray(state.averaged_params["w"]) - history[-1]).max() > 1e-3


def test_no_decay_keeps_no_average_and_the_view_is_the_state():
    state = make_train_state({"w": jnp.ones(3)}, 0.1)
    assert state.averaged_params is None
    state = state.apply_gradients(grads={"w": jnp.ones(3)})
    assert state.averaged_params is None
    np.testing.assert_array_equal(policy_average.policy_view(state).params["w"], state.params["w"])
    with pytest.raises(ValueError, match="average_decay must be in"):
        make_train_state({"w": jnp.ones(3)}, 0.1, 1.0)


def _averaged_config(name):
    module, config = CONFIGS[name]
    config = dataclasses.replace(config, policy_average_decay=DECAY)
    if name == "iris":
        config = dataclasses.replace(config, value=dataclasses.replace(config.value, policy_average_decay=DECAY))
    return module, config


def _train_states(state):
    return [x for x in jax.tree.leaves(state, is_leaf=lambda x: isinstance(x, policy_average.AveragedTrainState))
            if isinstance(x, policy_average.AveragedTrainState)]


@pytest.mark.parametrize("name", ["bcq", "iql", "iris"])
def test_rollouts_act_with_every_averaged_network(name):
    """policy_step on a trained state equals policy_step on a state whose parameters were set by
    hand to the float64 averages of the recorded parameter history (and no average kept): the
    view swaps in every network a rollout reads (for IRIS: actor, planner and the value BCQ)."""
    module, config = _averaged_config(name)
    seq = 3 if name == "iris" else None
    state = module.init(jax.random.PRNGKey(0), SPEC, 3, config)
    history = [[np.asarray(x) for x in jax.tree.leaves([s.params for s in _train_states(state)])]]
    for i in range(12):
        state, _ = module.update(state, make_batch(jax.random.PRNGKey(200 + i), seq))
        history.append([np.asarray(x) for x in jax.tree.leaves([s.params for s in _train_states(state)])])
    reference = [_reference_average([h[j] for h in history], DECAY) for j in range(len(history[0]))]

    # the same state with the references as its parameters, through a config without averages
    plain_config = dataclasses.replace(config, policy_average_decay=0.0)
    if name == "iris":
        plain_config = dataclasses.replace(plain_config, value=dataclasses.replace(config.value, policy_average_decay=0.0))
    plain = module.init(jax.random.PRNGKey(0), SPEC, 3, plain_config)
    plain_params = jax.tree.unflatten(jax.tree.structure([s.params for s in _train_states(plain)]),
                                      [jnp.asarray(r, jnp.float32) for r in reference])
    it = iter(plain_params)

    def set_params(x):
        if isinstance(x, policy_average.AveragedTrainState):
            return x.replace(params=next(it))
        return x

    plain = jax.tree.map(set_params, plain, is_leaf=lambda x: isinstance(x, policy_average.AveragedTrainState))
    if name == "iris":
        plain = plain.replace(moments=state.moments)

    obs = {k: jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(5), i), s.shape)
           for i, (k, s) in enumerate(SPEC.items())}
    key = jax.random.PRNGKey(11)
    a_avg, _ = jax.jit(module.policy_step)(state, obs, module.initial_policy_state(state), key)
    a_ref, _ = jax.jit(module.policy_step)(plain, obs, module.initial_policy_state(plain), key)
    np.testing.assert_allclose(np.asarray(a_avg), np.asarray(a_ref), rtol=1e-4, atol=1e-5)
    # and acting with the last parameters gives another action
    last = jax.tree.map(lambda x: x.replace(averaged_params=None, average_decay=0.0)
                        if isinstance(x, policy_average.AveragedTrainState) else x, state,
                        is_leaf=lambda x: isinstance(x, policy_average.AveragedTrainState))
    a_last, _ = jax.jit(module.policy_step)(last, obs, module.initial_policy_state(last), key)
    assert np.abs(np.asarray(a_last) - np.asarray(a_avg)).max() > 1e-4


def test_checkpoint_keeps_the_average(tmp_path):
    module, config = _averaged_config("iris")
    state = module.init(jax.random.PRNGKey(0), SPEC, 3, config)
    for i in range(3):
        state, _ = module.update(state, make_batch(jax.random.PRNGKey(300 + i), 3))
    checkpoint.save(tmp_path / "ckpt", 3, state)
    restored = checkpoint.restore(tmp_path / "ckpt", module.init(jax.random.PRNGKey(7), SPEC, 3, config))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert restored.actor.averaged_params is not None


def test_preset_decay_reaches_every_nested_learner_config():
    from experiments.learner_configs import learner_config
    from experiments.presets import CPU, GPU

    averaged = dataclasses.replace(CPU, policy_average_decay=0.99)
    for algo in ("bcq", "iql", "iris"):
        assert learner_config(algo, averaged).policy_average_decay == 0.99
        assert learner_config(algo, GPU).policy_average_decay == 0.0
    assert learner_config("iris", averaged).value.policy_average_decay == 0.99
