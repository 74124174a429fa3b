"""evaluate.Rollout.compile_ahead: the rollout compiled on a background thread gives exactly what
a plain call gives, is the executable the first call then runs, and a state of another
structure falls back to compiling at the call."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax import evaluate
from gsrl_jax.compile_clock import CompileClock
from reach_env import Reach, observe


def _policy_step(learner, obs, carry, key):
    return -learner["gain"] * obs["pos"] + 0.05 * jax.random.normal(key, (2,)), carry


def _rollout():
    return evaluate.make_rollout(Reach(), observe, _policy_step, lambda p: (), evaluate.EvalConfig(num_rollouts=16))


def test_compiled_ahead_matches_a_plain_call_and_is_used():
    learner = {"gain": jnp.float32(0.5)}
    plain = _rollout()(learner, jax.random.PRNGKey(3))
    ahead = _rollout()
    with CompileClock() as clock:
        clock.thread_labels[evaluate.COMPILE_THREAD] = "evaluate"
        clock.label = "elsewhere"
        assert ahead.compile_ahead(learner)
        out = ahead({"gain": jnp.float32(0.5)}, jax.random.PRNGKey(3))
    for field in ("success", "episode_length", "unstable"):
        np.testing.assert_array_equal(np.asarray(getattr(out, field)), np.asarray(getattr(plain, field)))
    assert 0 < plain.success_rate < 1  # the comparison sees both outcomes
    assert ahead._ahead is not None  # the call ran the executable made ahead ...
    labels = clock.per_label()
    assert labels.get("evaluate", 0) > 0  # ... whose compile was booked to the stage it serves
    # the call itself compiled nothing large: only the key split ran on the main thread
    assert labels.get("elsewhere", 0) < labels["evaluate"]


def test_another_structure_compiles_at_the_call():
    ahead = _rollout()
    assert ahead.compile_ahead({"gain": jnp.float32(0.5)})
    other = {"gain": jnp.full((2,), 0.5, jnp.float32)}  # a shape the executable was not made for
    out = ahead(other, jax.random.PRNGKey(3))
    plain = _rollout()(other, jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(out.episode_length), np.asarray(plain.episode_length))
