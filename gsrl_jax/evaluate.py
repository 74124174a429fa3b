"""Batched evaluation rollouts: N envs, the whole episode one `lax.scan` under one `jit`.

Each step: render the task cameras of every env -> the modality transform (the frozen
Gaussian encoder included) -> the learner's policy -> env.step. Success is task success at any
step (robomimic's protocol: a rollout ends at success, so the first success is what counts).
Episode length is the control step of the first success, or the horizon.

Envs that reach success keep stepping (shapes stay static); their later steps do not change
the result. The learner is passed in as an argument (its parameters change between
evaluations), the env and encoder are closed over (static for a run).

The unroll is one large program (physics, cameras, encoder and policy in one scan): on the
2-core CPU its compile takes 100 s of the cpu preset's 20 minutes. `Rollout.compile_ahead`
compiles it on a background thread from a learner state of the right structure, so a caller can
overlap that compile with work that leaves a core idle (the object pretraining); the first
evaluation then waits for it and runs the same executable a plain call would have compiled.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gsrl_jax import parallel

# policy_step(learner_state, obs, carry, key) -> (action, carry); obs and carry of ONE env.
PolicyStep = Callable[[Any, Mapping[str, jax.Array], Any, jax.Array], tuple[jax.Array, Any]]
# observe(env_state, key) -> policy observation of ONE env (render + modality transform).
Observe = Callable[[Any, jax.Array], Mapping[str, jax.Array]]


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    num_rollouts: int = 50  # robomimic: 50 rollouts per evaluation
    horizon: int | None = None  # None: the task's robomimic horizon (400; Transport 700)
    video_envs: int = 0  # keep frames of this many envs (for a gif/mp4)

    def __post_init__(self):
        if self.num_rollouts < 1:
            raise ValueError(f"num_rollouts must be >= 1, got {self.num_rollouts}")
        if self.video_envs < 0 or self.video_envs > self.num_rollouts:
            raise ValueError(f"video_envs must be in [0, num_rollouts], got {self.video_envs}")


@struct.dataclass
class Rollouts:
    success: jax.Array  # (N,) bool: task success at any step
    episode_length: jax.Array  # (N,) int32: control steps until the first success, else horizon
    unstable: jax.Array  # (N,) bool: the physics blew up (counted as a failure)
    frames: jax.Array | None  # (video_envs, T, H, W, 3) uint8, or None

    @property
    def success_rate(self) -> float:
        return float(np.mean(np.asarray(self.success)))


def make_rollout(
    env,
    observe: Observe,
    policy_step: PolicyStep,
    initial_policy_state: Callable[[Any], Any],
    config: EvalConfig = EvalConfig(),
    frame_fn: Callable[[Any], jax.Array] | None = None,
    mesh=None,
) -> "Rollout":
    """A jitted `rollout(learner_state, key) -> Rollouts` over `config.num_rollouts` envs.

    `frame_fn(env_state) -> (H, W, 3) uint8` gives the video frame of one env; it is needed
    only when `config.video_envs > 0`. With a `mesh`, the env axis is split over its devices.
    """
    horizon = config.horizon or env.horizon
    n = config.num_rollouts
    if config.video_envs and frame_fn is None:
        raise ValueError("video_envs > 0 needs frame_fn (the frame renderer)")

    def unroll(learner_state, env_keys):
        reset_keys, step_keys = jax.vmap(lambda k: jax.random.split(k))(env_keys).swapaxes(0, 1)
        env_state = jax.vmap(env.reset)(reset_keys)
        carry0 = initial_policy_state(learner_state)
        policy_carry = jax.tree.map(lambda x: jnp.broadcast_to(x, (env_keys.shape[0],) + jnp.shape(x)), carry0)
        succeeded = jnp.zeros(env_keys.shape[0], bool)
        first_success = jnp.full(env_keys.shape[0], horizon, jnp.int32)
        unstable = jnp.zeros(env_keys.shape[0], bool)

        def body(carry, t):
            env_state, policy_carry, succeeded, first_success, unstable = carry
            keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, t), 2))(step_keys)
            obs = jax.vmap(observe)(env_state, keys[:, 0])
            action, policy_carry = jax.vmap(policy_step, in_axes=(None, 0, 0, 0))(
                learner_state, obs, policy_carry, keys[:, 1]
            )
            frame = jax.vmap(frame_fn)(jax.tree.map(lambda x: x[: config.video_envs], env_state)) if config.video_envs else None
            env_state = jax.vmap(env.step)(env_state, jnp.clip(action, -1.0, 1.0))
            bad = env_state.info["unstable"]
            now = env_state.success & ~bad & ~unstable
            first_success = jnp.where(now & ~succeeded, t + 1, first_success)
            succeeded = succeeded | now
            unstable = unstable | bad
            return (env_state, policy_carry, succeeded, first_success, unstable), frame

        init = (env_state, policy_carry, succeeded, first_success, unstable)
        (_, _, succeeded, first_success, unstable), frames = jax.lax.scan(body, init, jnp.arange(horizon))
        return succeeded, first_success, unstable, frames

    if config.video_envs and mesh is not None and mesh.devices.size > 1:
        raise ValueError("video frames are recorded on one device; use video_envs=0 with a mesh")
    # Frames ride along in the same compiled unroll (one compile, not two).
    compiled = parallel.sharded_over_envs(unroll if config.video_envs else (lambda p, k: unroll(p, k)[:3]), mesh)
    return Rollout(compiled, n, config.video_envs)


COMPILE_THREAD = "rollout-compile"  # the thread of Rollout.compile_ahead (CompileClock.thread_labels)


def _signature(tree) -> tuple:
    """What an AOT executable is specialised to: the tree's structure and each leaf's shape and dtype."""
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((jnp.shape(x), jnp.result_type(x), bool(getattr(x, "weak_type", False))) for x in leaves)


class Rollout:
    """`rollout(learner_state, key) -> Rollouts`; `compile_ahead(learner_state)` starts its compile
    on a background thread (see the module docstring)."""

    def __init__(self, compiled: Callable, num_rollouts: int, video_envs: int):
        self._jitted, self._n, self._video_envs = compiled, num_rollouts, video_envs
        self._thread: threading.Thread | None = None
        self._ahead: tuple | None = None  # (signature, executable) once compiled ahead
        self._ahead_error: BaseException | None = None

    def compile_ahead(self, learner_state) -> bool:
        """Compile for states shaped like `learner_state` in the background; False (nothing
        started) where the unroll is split over devices, which has no single executable."""
        if not hasattr(self._jitted, "lower") or self._thread is not None:
            return False
        keys = jax.random.split(jax.random.PRNGKey(0), self._n)
        signature = _signature((learner_state, keys))

        def work():
            try:
                self._ahead = (signature, self._jitted.lower(learner_state, keys).compile())
            except Exception as error:  # the first call then compiles as usual, and says why
                self._ahead_error = error

        self._thread = threading.Thread(target=work, name=COMPILE_THREAD, daemon=True)
        self._thread.start()
        return True

    def __call__(self, learner_state, key: jax.Array) -> Rollouts:
        keys = jax.random.split(key, self._n)
        if self._thread is not None:
            self._thread.join()
        if self._ahead_error is not None:
            print(f"[evaluate] compiling ahead failed ({type(self._ahead_error).__name__}: "
                  f"{self._ahead_error}); compiling now", flush=True)
            self._ahead_error = None
        out = None
        if self._ahead is not None and self._ahead[0] == _signature((learner_state, keys)):
            try:
                out = self._ahead[1](learner_state, keys)
            except TypeError:  # an aval the signature does not see (e.g. a sharding): compile now
                self._ahead = None
        if out is None:
            out = self._jitted(learner_state, keys)
        frames = jnp.swapaxes(out[3], 0, 1) if self._video_envs else None  # (video_envs, T, H, W, 3)
        return Rollouts(success=out[0], episode_length=out[1], unstable=out[2], frames=frames)


def summarize(rollouts: Rollouts) -> dict:
    """JSON-ready numbers of one evaluation."""
    success = np.asarray(rollouts.success)
    lengths = np.asarray(rollouts.episode_length)
    return {
        "success_rate": float(success.mean()),
        "num_rollouts": int(success.size),
        "mean_episode_length": float(lengths.mean()),
        "num_unstable": int(np.asarray(rollouts.unstable).sum()),
        # per rollout, so that success within any shorter horizon can be read off afterwards
        "episode_lengths": lengths.astype(int).tolist(),
        "successes": success.astype(int).tolist(),
    }
