"""gsrl_jax: Reinforcement Learning with Generalizable Gaussian Splatting, in JAX.

Importing the package first sets XLA's CPU flags (see `_xla_env`), so import
`gsrl_jax` before any code starts a jax backend.
"""

from gsrl_jax import _xla_env

_xla_env.apply()

__version__ = "0.1.0"
