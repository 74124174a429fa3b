"""The learners' cosine learning-rate decay (rl.common.adam) and its preset switch."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import learner_configs
from experiments.presets import CPU
from gsrl_jax.rl import common

from config_fields import nested_values


def _cosine_rate(base: float, step: int, total: int) -> float:
    """The rate the decay should apply at update `step` (0-based), in float64."""
    t = min(step, total) / total
    return base * 0.5 * (1.0 + math.cos(math.pi * t))


def test_adam_decay_steps_follow_a_half_cosine_to_zero():
    """Under a constant gradient Adam's bias-corrected step is exactly the rate (m / sqrt(v) = 1
    up to eps), so each update's parameter change reads the applied rate back: it must follow
    the half cosine from the base rate and be 0 from the last decay step on."""
    base, total = 3e-3, 12
    state = common.make_train_state({"w": jnp.zeros((), jnp.float32)}, base, decay_steps=total)
    grads = {"w": jnp.ones((), jnp.float32)}
    apply = jax.jit(lambda s: s.apply_gradients(grads=grads))
    w = 0.0
    for step in range(total + 3):
        state = apply(state)
        new_w = float(state.params["w"])
        np.testing.assert_allclose(w - new_w, _cosine_rate(base, step, total), rtol=1e-4, atol=1e-9)
        w = new_w


def test_adam_without_decay_is_constant_and_negative_steps_are_refused():
    state = common.make_train_state({"w": jnp.zeros((), jnp.float32)}, 1e-3)
    grads = {"w": jnp.ones((), jnp.float32)}
    changes = []
    for _ in range(4):
        before = float(state.params["w"])
        state = state.apply_gradients(grads=grads)
        changes.append(before - float(state.params["w"]))
    np.testing.assert_allclose(changes, 1e-3, rtol=1e-4)
    with pytest.raises(ValueError, match="decay_steps"):
        common.adam(1e-3, -1)


def _decay_steps(config) -> list[int]:
    """Every lr_decay_steps in a (nested) learner config."""
    return nested_values(config, lambda name, value: name == "lr_decay_steps")


@pytest.mark.parametrize("algo", ["bcq", "iql", "iris"])
def test_preset_lr_decay_reaches_every_learner_config(algo):
    """`learner_lr_decay` sets the decay over the preset's learner steps in every config of a
    learner, IRIS's nested value BCQ included; off, every rate stays constant."""
    on = dataclasses.replace(CPU, learner_lr_decay=True, learner_steps=777)
    found = _decay_steps(learner_configs.learner_config(algo, on))
    assert found and all(steps == 777 for steps in found)
    off = dataclasses.replace(CPU, learner_lr_decay=False)
    assert all(steps == 0 for steps in _decay_steps(learner_configs.learner_config(algo, off)))
