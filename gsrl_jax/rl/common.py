"""Pieces every learner shares: observation encoders owned by networks, ensembles, targets.

Each network is an (encoder, head) pair with params {"encoder": ..., "head": ...}. With
`share_encoder=False` (robomimic's default: every network has its own ObservationEncoder) each
network trains its own encoder. With `share_encoder=True` the critic's encoder is the only one:
other networks read its features through `stop_gradient`, so only the critic loss trains it.
Ensembles (twin Q nets) stack their params along a leading axis and run under `jax.vmap`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax.training.train_state import TrainState

from gsrl_jax.nets.mlp import MLP
from gsrl_jax.nets.obs_encoder import ObsEncoderConfig, ObsEncoder, example_obs, parse_obs_spec
from gsrl_jax.rl import moments as moments_lib
from gsrl_jax.rl import object_targets, policy_average

Params = Any

# A frozen encoder's output never changes, so a training batch may carry it precomputed under
# this key, in place of the observations it comes from: an update then runs no encoder.
FROZEN_FEATURES_KEY = "frozen_features"


@dataclasses.dataclass(frozen=True)
class ObsInfo:
    """The static part of an observation spec: which modality and which proprio keys."""

    modality: str
    proprio_keys: tuple[str, ...]
    shapes: tuple[tuple[str, tuple[int, ...], str], ...]  # (key, shape, dtype name)
    # training-only targets a batch carries beside the observation (object_targets), (key, shape)
    targets: tuple[tuple[str, tuple[int, ...]], ...] = ()

    @classmethod
    def from_spec(cls, obs_spec: Mapping[str, jax.ShapeDtypeStruct]) -> "ObsInfo":
        policy_spec, target_spec = object_targets.split(obs_spec)
        modality, proprio = parse_obs_spec(policy_spec)
        shapes = tuple(
            (k, tuple(int(d) for d in s.shape), jnp.dtype(s.dtype).name) for k, s in sorted(policy_spec.items())
        )
        targets = tuple((k, tuple(int(d) for d in s.shape)) for k, s in sorted(target_spec.items()))
        return cls(modality, proprio, shapes, targets)

    def target_dim(self, key: str) -> int:
        """The size of training target `key`; a ValueError names the targets the spec holds."""
        for name, shape in self.targets:
            if name == key:
                if len(shape) != 1:
                    raise ValueError(f"training target {key!r} must be a vector, got shape {shape}")
                return shape[0]
        raise ValueError(f"the observation spec holds no training target {key!r} "
                         f"(it holds {[name for name, _ in self.targets]})")

    @property
    def spec(self) -> dict[str, jax.ShapeDtypeStruct]:
        return {k: jax.ShapeDtypeStruct(shape, jnp.dtype(dt)) for k, shape, dt in self.shapes}

    def example(self, batch_shape=(1,)) -> dict:
        return example_obs(self.spec, batch_shape)

    def encoder(self, config: ObsEncoderConfig) -> ObsEncoder:
        return ObsEncoder(self.modality, self.proprio_keys, config)

    def batch_shape(self, obs: Mapping[str, jax.Array]) -> tuple[int, ...]:
        key, shape, _ = next(s for s in self.shapes if s[0] == self.modality)
        x = obs[key]
        return tuple(x.shape[: x.ndim - len(shape)])


@functools.lru_cache(maxsize=None)
def adam(learning_rate: float, decay_steps: int = 0) -> optax.GradientTransformation:
    """Adam at `learning_rate`, or, with `decay_steps` > 0, at a rate that follows a half cosine
    from `learning_rate` to 0 over that many updates and stays at 0 after them (optax's
    cosine_decay_schedule; Loshchilov & Hutter's SGDR without restarts).

    Cached: one optimizer object per setting keeps States from separate `init`s (or a restore)
    structurally equal, so a jitted `update` is not recompiled for them. robomimic: torch Adam
    with L2 regularisation 0 and no decay in these learners' configs. A run of a few thousand
    steps at the cpu preset's raised rates ends on a moving policy; the decay lets it settle."""
    if decay_steps < 0:
        raise ValueError(f"decay_steps must be >= 0, got {decay_steps}")
    if decay_steps == 0:
        return optax.adam(learning_rate)
    return optax.adam(optax.cosine_decay_schedule(learning_rate, decay_steps, alpha=0.0))


def make_train_state(params: Params, learning_rate: float, average_decay: float = 0.0,
                     decay_steps: int = 0) -> TrainState:
    """Adam over `params` (see `adam` for `decay_steps`); with `average_decay` > 0 the state also
    keeps the parameters' moving average, which rollouts act with (policy_average.policy_view)."""
    return policy_average.create(params, adam(learning_rate, decay_steps), average_decay)


def replace_params(train_state: TrainState, params: Params) -> TrainState:
    """`train_state` holding `params` (same structure), its moving average too where it keeps
    one; the optimizer's moments stay."""
    new = train_state.replace(params=params)
    if getattr(new, "averaged_params", None) is not None:
        new = new.replace(averaged_params=params)
    return new


def soft_update(target: Params, online: Params, tau: float, frozen_encoder: bool = False) -> Params:
    """Polyak averaging target <- tau * online + (1 - tau) * target (robomimic soft_update). A
    frozen encoder's target stays as it is: averaging two equal arrays rounds them apart."""
    new = optax.incremental_update(online, target, tau)
    return {**new, "encoder": target["encoder"]} if frozen_encoder else new


def init_encoder(encoder: ObsEncoder, key: jax.Array, obs_info: ObsInfo, ensemble: int | None):
    obs = obs_info.example()
    init = lambda k: encoder.init({"params": k, "crop": k}, obs, train=False).get("params", {})  # noqa: E731
    if ensemble is None:
        return init(key)
    return jax.vmap(init)(jax.random.split(key, ensemble))


def encode(encoder: ObsEncoder, params: Params, obs, train: bool, key: jax.Array,
           ensemble: int | None) -> jax.Array:
    """Features (..., F), or (n, ..., F) for an ensemble of n encoders (independent crops). An
    observation that carries FROZEN_FEATURES_KEY is a frozen encoder's output already (the same
    for every member of an ensemble loaded from one encoder, `load_encoder_params`)."""
    if FROZEN_FEATURES_KEY in obs:
        feats = obs[FROZEN_FEATURES_KEY].astype(jnp.float32)
        return feats if ensemble is None else jnp.broadcast_to(feats, (ensemble,) + feats.shape)
    apply = lambda p, k: encoder.apply({"params": p}, obs, train=train, rngs={"crop": k})  # noqa: E731
    if ensemble is None:
        return apply(params, key)
    return jax.vmap(apply)(params, jax.random.split(key, ensemble))


def load_encoder_params(network_params: Params, encoder_params: Params, ensemble: int | None,
                        owner: str) -> Params:
    """`network_params` ({"encoder", "head", ...}) with the encoder's parameters replaced by
    `encoder_params`, copied to each of an ensemble's n stacked encoders. A ValueError naming
    `owner` when they do not fit (another ObsEncoderConfig or observation spec)."""
    old = network_params["encoder"]
    new = encoder_params if ensemble is None else jax.tree.map(
        lambda p: jnp.broadcast_to(p, (ensemble,) + p.shape), encoder_params)
    if jax.tree.structure(old) != jax.tree.structure(new) or any(
            a.shape != b.shape for a, b in zip(jax.tree.leaves(old), jax.tree.leaves(new))):
        raise ValueError(f"load_encoder: the parameters do not fit {owner}'s observation encoder "
                         "(a different ObsEncoderConfig or observation spec?)")
    return {**network_params, "encoder": jax.tree.map(jnp.asarray, new)}


def first_encoder_params(network_params: Params, shared: bool) -> Params:
    """The encoder parameters of a network's first ensemble member (or the shared encoder's)."""
    params = network_params["encoder"]
    return params if shared else jax.tree.map(lambda p: p[0], params)


def folded_moments(moments: "moments_lib.Moments | None", raw_features, obs, momentum: float):
    """`moments` with the batch's raw features `raw_features(obs)` folded in, or None where the
    networks read raw features (no moments kept)."""
    if moments is None:
        return None
    return moments_lib.update(moments, raw_features(obs), momentum)


def check_standardizable(config) -> None:
    """Standardized features need one feature space: the shared encoder's."""
    if config.standardize_features and not config.share_encoder:
        raise ValueError("standardize_features needs share_encoder=True: the networks' own encoders "
                         "would each need their own statistics")


def standardized(moments: "moments_lib.Moments | None", feats: jax.Array) -> jax.Array:
    """`feats` standardized by `moments`, or as they are where there are none."""
    return feats if moments is None else moments_lib.standardize(moments, feats)


def check_frozen_features(obs, frozen: bool) -> None:
    """Only a frozen encoder's output may stand in for the observations of a training batch."""
    if FROZEN_FEATURES_KEY in obs and not frozen:
        raise ValueError(f"the batch carries precomputed {FROZEN_FEATURES_KEY!r}, which only a frozen "
                         "encoder (Config.freeze_encoder) may stand in for")


def init_head(module: nn.Module, key: jax.Array, *example_inputs, ensemble: int | None = None,
              method: str | None = None, extra_rngs: tuple[str, ...] = ()):
    def init(k):
        rngs = {"params": k, **{name: k for name in extra_rngs}}
        kwargs = {} if method is None else {"method": method}
        return module.init(rngs, *example_inputs, **kwargs)["params"]

    if ensemble is None:
        return init(key)
    return jax.vmap(init)(jax.random.split(key, ensemble))


def apply_ensemble(module: nn.Module, params: Params, features: jax.Array, *args,
                   features_stacked: bool) -> jax.Array:
    """Run n stacked heads. `features` is (n, ..., F) if stacked (separate encoders) else shared."""
    in_axes = (0, 0 if features_stacked else None) + (None,) * len(args)
    return jax.vmap(lambda p, f, *a: module.apply({"params": p}, f, *a), in_axes=in_axes)(
        params, features, *args
    )


class QHead(nn.Module):
    """Q(features, action) -> (...,): robomimic ActionValueNetwork's MLP on [features, action]."""

    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, features: jax.Array, actions: jax.Array) -> jax.Array:
        lead = jnp.broadcast_shapes(features.shape[:-1], actions.shape[:-1])
        features = jnp.broadcast_to(features, lead + features.shape[-1:])
        actions = jnp.broadcast_to(actions.astype(features.dtype), lead + actions.shape[-1:])
        x = jnp.concatenate([features, actions], axis=-1)
        return MLP(self.hidden_dims, out_dim=1)(x)[..., 0]


class VHead(nn.Module):
    """V(features) -> (...,): robomimic ValueNetwork's MLP."""

    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        return MLP(self.hidden_dims, out_dim=1)(features)[..., 0]


def add_batch_dim(obs: Mapping[str, jax.Array]) -> dict:
    return {k: v[None] for k, v in obs.items()}


def stateless_policy(act: Callable) -> tuple[Callable, Callable]:
    """(initial_policy_state, policy_step) for a memoryless `act(state, obs, key)`: the carry is an
    empty tuple, so BCQ and IQL share IRIS's recurrent rollout interface."""

    def initial_policy_state(state) -> tuple:
        del state
        return ()

    def policy_step(state, obs, carry, key):
        return act(policy_average.policy_view(state), obs, key), carry

    return initial_policy_state, policy_step


def metrics_mean(**values: jax.Array) -> dict[str, jax.Array]:
    return {k: jnp.mean(v) for k, v in values.items()}
