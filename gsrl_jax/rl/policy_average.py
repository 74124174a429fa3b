"""An exponential moving average of a network's parameters, for acting rather than training.

A behaviour-cloning policy fitted to a few demos at a high learning rate moves a lot between
nearby steps, and so does its success rate: on the cpu preset a seed's IRIS policy fell from
10/24 to 3/24 between two evaluations 750 steps apart. Rolling out the average of the recent
parameters instead of the last ones smooths that out, and costs one extra copy of the
parameters. Training never reads the average; `policy_view` swaps it in for a rollout.

The average's weight on the past ramps up as in TensorFlow's `ExponentialMovingAverage` with
`num_updates`: decay_t = min(decay, (1 + t) / (10 + t)), so the first updates are not tied to
the random initialization.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from flax.training.train_state import TrainState


class AveragedTrainState(TrainState):
    """A TrainState that also keeps `averaged_params` when `average_decay` > 0 (else None)."""

    averaged_params: Any = None
    average_decay: float = struct.field(pytree_node=False, default=0.0)

    def apply_gradients(self, *, grads, **kwargs) -> "AveragedTrainState":
        new = super().apply_gradients(grads=grads, **kwargs)
        if self.average_decay <= 0.0:
            return new
        t = self.step.astype(jnp.float32)
        decay = jnp.minimum(self.average_decay, (1.0 + t) / (10.0 + t))
        averaged = optax.incremental_update(new.params, self.averaged_params, 1.0 - decay)
        return new.replace(averaged_params=averaged)


def create(params: Any, tx: optax.GradientTransformation, average_decay: float = 0.0) -> AveragedTrainState:
    if not 0.0 <= average_decay < 1.0:
        raise ValueError(f"average_decay must be in [0, 1), got {average_decay}")
    averaged = jax.tree.map(jnp.array, params) if average_decay > 0.0 else None
    return AveragedTrainState.create(apply_fn=None, params=params, tx=tx, averaged_params=averaged,
                                     average_decay=average_decay)


def _is_averaged(x: Any) -> bool:
    return isinstance(x, AveragedTrainState)


def policy_view(state: Any) -> Any:
    """`state` (any learner State pytree) with every averaged network's parameters replaced by
    their average; networks without one keep their own. For rollouts, never for updates."""
    def swap(x):
        if _is_averaged(x) and x.averaged_params is not None:
            return x.replace(params=x.averaged_params)
        return x

    return jax.tree.map(swap, state, is_leaf=_is_averaged)
