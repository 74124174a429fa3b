"""Plain ReLU MLP, as robomimic's `MLP` (Linear + ReLU, no normalisation, no dropout)."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax


class MLP(nn.Module):
    """Hidden layers with ReLU; an optional linear output layer of size `out_dim`."""

    hidden_dims: Sequence[int]
    out_dim: int | None = None
    activate_final: bool = False  # only used when out_dim is None
    # robomimic's IQL actor re-initialises its last layer uniformly in +-init_last (iql_config).
    init_last: float | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, width in enumerate(self.hidden_dims):
            x = nn.Dense(width, name=f"hidden_{i}")(x)
            if i + 1 < len(self.hidden_dims) or self.out_dim is not None or self.activate_final:
                x = nn.relu(x)
        if self.out_dim is not None:
            if self.init_last is None:
                x = nn.Dense(self.out_dim, name="out")(x)
            else:
                init = nn.initializers.uniform(2 * self.init_last)
                shifted = lambda key, shape, dtype=float: init(key, shape, dtype) - self.init_last  # noqa: E731
                x = nn.Dense(self.out_dim, kernel_init=shifted, bias_init=shifted, name="out")(x)
        return x
