"""The learners by name, and the interface every one of them offers.

    learner = LEARNERS["iris"]
    state = learner.init(key, obs_spec, action_dim, learner.Config())
    state, metrics = learner.update(state, batch)
    carry = learner.initial_policy_state(state)
    action, carry = learner.policy_step(state, obs, carry, key)

Each learner is a module; `Learner` is the protocol those modules satisfy, so a caller (the
pipeline, the MJX and robosuite evaluations, the benchmarks) types against it and reaches a
learner through `LEARNERS` alone.
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol

import jax

from gsrl_jax.rl import bcq, iql, iris
from gsrl_jax.types import Batch

LearnerState = Any  # a learner's own State pytree
PolicyCarry = Any  # a learner's per-environment policy state (a pytree; () when memoryless)


class Learner(Protocol):
    """What the pipeline and the evaluations call on a learner module."""

    Config: type  # frozen dataclass of the learner's settings, robomimic's defaults

    def init(self, key: jax.Array, obs_spec: Mapping[str, jax.ShapeDtypeStruct], action_dim: int,
             config: Any) -> LearnerState: ...

    def update_step(self, state: LearnerState, batch: Batch) -> tuple[LearnerState, dict]:
        """One gradient step, un-jitted."""
        ...

    def update(self, state: LearnerState, batch: Batch) -> tuple[LearnerState, dict]:
        """`update_step` under jax.jit."""
        ...

    def initial_policy_state(self, state: LearnerState) -> PolicyCarry: ...

    def policy_step(self, state: LearnerState, obs: Mapping[str, jax.Array], carry: PolicyCarry,
                    key: jax.Array) -> tuple[jax.Array, PolicyCarry]:
        """One environment's action from ONE observation (no batch dim); vmap it over envs."""
        ...


LEARNERS: dict[str, Learner] = {"bcq": bcq, "iql": iql, "iris": iris}


def learner(name: str) -> Learner:
    """The learner called `name`; a ValueError naming the known ones for any other."""
    if name not in LEARNERS:
        raise ValueError(f"unknown learner {name!r}; expected one of {tuple(LEARNERS)}")
    return LEARNERS[name]


def learner_of(state: LearnerState) -> Learner:
    """The learner whose State `state` is; a TypeError for any other object."""
    for module in LEARNERS.values():
        if isinstance(state, module.State):
            return module
    raise TypeError(f"{type(state).__name__} is no learner's State (known: {tuple(LEARNERS)})")
