"""Import gsrl_jax before anything starts a jax backend: it sets the CPU XLA flags."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gsrl_jax  # noqa: E402,F401
