"""Implicit Q-Learning (Kostrikov et al. 2021) as robomimic runs it (algo/iql.py).

  Q_k loss:  (Q_k(s, a) - [r + (1 - done) * gamma * V(s')])^2        (V has no target network)
  V loss:    |tau - 1(u < 0)| u^2,  u = min_k Q'_k(s, a) - V(s),  tau = 0.9 (target critics)
  actor:     -w * log pi(a | s),  w = min(exp((min_k Q'_k(s, a) - V(s)) / beta), 100)

Temperature: we DIVIDE the advantage by beta, as robomimic does (`exp(adv / beta)`, beta = 1); the
IQL paper and jaxrl2 multiply (`exp(beta * adv)`, beta being an inverse temperature). At robomimic's
beta = 1 both agree. All three losses use the pre-update networks (robomimic computes all losses,
then steps). The actor is robomimic's GaussianActorNetwork: tanh-squashed mean, softplus std scaled
so that it starts near 0.3, std clipped to [0.007, 7.5]; evaluation returns the mean (robomimic's
`low_noise_eval` samples with std 1e-4).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct
from flax.training.train_state import TrainState

from gsrl_jax.nets.mlp import MLP
from gsrl_jax.nets.obs_encoder import ObsEncoderConfig
from gsrl_jax.rl import common
from gsrl_jax.rl import moments as moments_lib
from gsrl_jax.types import Batch


@dataclasses.dataclass(frozen=True)
class Config:
    """robomimic iql_config.py defaults (the paper's IQL settings)."""

    discount: float = 0.99  # algo.discount
    target_tau: float = 0.01  # algo.target_tau
    critic_lr: float = 1e-4  # optim_params.critic
    vf_lr: float = 1e-4  # optim_params.vf
    actor_lr: float = 1e-4  # optim_params.actor
    critic_dims: tuple[int, ...] = (300, 400)  # critic.layer_dims (also the V network)
    actor_dims: tuple[int, ...] = (300, 400)  # actor.layer_dims
    num_critics: int = 2  # critic.ensemble.n
    expectile: float = 0.9  # vf_quantile
    beta: float = 1.0  # adv.beta, a temperature: weights exp(adv / beta)
    max_weight: float = 100.0  # adv.use_final_clip clamps weights to [-100, 100]
    init_std: float = 0.3  # actor.net.gaussian.init_std
    init_last_fc: float = 0.001  # actor.net.gaussian.init_last_fc_weight
    std_limits: tuple[float, float] = (0.007, 7.5)  # GaussianActorNetwork std_limits
    mean_limits: tuple[float, float] = (-9.0, 9.0)  # GaussianActorNetwork mean_limits
    encoder: ObsEncoderConfig = ObsEncoderConfig()
    share_encoder: bool = False  # robomimic: every network has its own observation encoder
    # rollouts act with the parameters' moving average (policy_average); robomimic: 0, the last ones
    policy_average_decay: float = 0.0
    # Every learning rate follows a cosine from its value down to 0 over this many updates
    # (common.adam); 0: constant, as in robomimic's configs for these learners
    lr_decay_steps: int = 0
    # The observation encoders keep the parameters they start from (`load_encoder`, e.g. those of
    # object_pretraining): no loss trains them, and an update computes no gradient through them.
    # False: robomimic's IQL, whose losses train its encoders.
    freeze_encoder: bool = False
    # The networks read the shared encoder's features standardized by running moments (moments.py),
    # as IRIS's do: a pretrained encoder's features mix the hand's position in metres (a few cm of
    # spread) with learned features of unit scale. False: robomimic's IQL, raw. Needs share_encoder.
    standardize_features: bool = False
    feature_momentum: float = 0.01  # the moments' EMA weight once past the first 100 updates

    @property
    def encoder_lr(self) -> float:
        """The rate of the network that owns the (shared) encoder: the critic."""
        return self.critic_lr

    def small(self) -> "Config":
        """Narrow networks for CPU runs and tests: the small observation encoder and 64-wide
        critics and actor; every other setting as here."""
        return dataclasses.replace(self, encoder=self.encoder.small(), critic_dims=(64, 64), actor_dims=(64, 64))


class GaussianActor(nn.Module):
    """features -> (mean, std) of a diagonal Gaussian over actions."""

    action_dim: int
    hidden_dims: tuple[int, ...]
    config: Config

    @nn.compact
    def __call__(self, features):
        c = self.config
        h = MLP(self.hidden_dims, activate_final=True, name="trunk")(features)
        # robomimic has one output layer per output key ("mean", "scale"), each re-initialised.
        mean = MLP((), out_dim=self.action_dim, init_last=c.init_last_fc, name="mean")(h)
        scale = MLP((), out_dim=self.action_dim, init_last=c.init_last_fc, name="scale")(h)
        mean = jnp.tanh(jnp.clip(mean, *c.mean_limits))
        std = nn.softplus(scale) * (c.init_std / nn.softplus(0.0))
        return mean, jnp.clip(std, *c.std_limits)


def gaussian_log_prob(mean, std, x):
    return jnp.sum(-0.5 * ((x - mean) / std) ** 2 - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi), -1)


def expectile_loss(diff: jax.Array, expectile: float) -> jax.Array:
    """mean(|tau - 1(diff < 0)| diff^2) with diff = target - prediction (robomimic vf loss)."""
    weight = jnp.where(diff > 0, expectile, 1.0 - expectile)
    return jnp.mean(weight * diff**2)


@struct.dataclass
class State:
    critic: TrainState  # {"encoder", "head"} stacked over the ensemble axis
    critic_target: Any
    vf: TrainState  # {"head"} (+ "encoder" unless shared)
    actor: TrainState  # {"head"} (+ "encoder" unless shared)
    # of the shared encoder's features where Config.standardize_features, else None
    moments: moments_lib.Moments | None
    rng: jax.Array
    config: Config = struct.field(pytree_node=False)
    obs_info: common.ObsInfo = struct.field(pytree_node=False)
    action_dim: int = struct.field(pytree_node=False)


def _nets(state_or_config, obs_info=None, action_dim=None):
    if isinstance(state_or_config, State):
        c, obs_info, action_dim = state_or_config.config, state_or_config.obs_info, state_or_config.action_dim
    else:
        c = state_or_config
    return (obs_info.encoder(c.encoder), common.QHead(tuple(c.critic_dims)),
            common.VHead(tuple(c.critic_dims)), GaussianActor(action_dim, tuple(c.actor_dims), c))


def init(key: jax.Array, obs_spec, action_dim: int, config: Config = Config()) -> State:
    if action_dim <= 0:
        raise ValueError(f"action_dim must be positive, got {action_dim}")
    common.check_standardizable(config)
    obs_info = common.ObsInfo.from_spec(obs_spec)
    encoder, q_head, v_head, actor = _nets(config, obs_info, action_dim)
    keys = jax.random.split(key, 7)
    n = config.num_critics
    enc = common.init_encoder(encoder, keys[0], obs_info, None if config.share_encoder else n)
    one = enc if config.share_encoder else jax.tree.map(lambda p: p[0], enc)
    feats = encoder.apply({"params": one}, obs_info.example())
    actions = jnp.zeros((1, action_dim))
    critic = {"encoder": enc, "head": common.init_head(q_head, keys[1], feats, actions, ensemble=n)}
    vf = {"head": common.init_head(v_head, keys[2], feats)}
    pi = {"head": common.init_head(actor, keys[3], feats)}
    if not config.share_encoder:
        vf["encoder"] = common.init_encoder(encoder, keys[4], obs_info, None)
        pi["encoder"] = common.init_encoder(encoder, keys[5], obs_info, None)
    return State(
        critic=common.make_train_state(critic, config.critic_lr, config.policy_average_decay,
                                        config.lr_decay_steps), critic_target=critic,
        vf=common.make_train_state(vf, config.vf_lr, config.policy_average_decay,
                                        config.lr_decay_steps),
        actor=common.make_train_state(pi, config.actor_lr, config.policy_average_decay,
                                        config.lr_decay_steps),
        moments=moments_lib.init(feats.shape[-1]) if config.standardize_features else None,
        rng=keys[6], config=config, obs_info=obs_info, action_dim=action_dim,
    )


def _q(state: State, params, obs, actions, train, key):
    encoder, q_head, _, _ = _nets(state)
    n = None if state.config.share_encoder else state.config.num_critics
    feats = common.standardized(state.moments, common.encode(encoder, params["encoder"], obs, train, key, n))
    if state.config.freeze_encoder:
        feats = jax.lax.stop_gradient(feats)
    return common.apply_ensemble(q_head, params["head"], feats, actions, features_stacked=n is not None)


def _features(state: State, own_params, obs, train, key):
    """Features for V or the actor: their own encoder, or the critic's behind stop_gradient."""
    encoder = _nets(state)[0]
    if state.config.share_encoder:
        feats = common.encode(encoder, state.critic.params["encoder"], obs, train, key, None)
        return jax.lax.stop_gradient(common.standardized(state.moments, feats))
    feats = common.encode(encoder, own_params["encoder"], obs, train, key, None)
    return jax.lax.stop_gradient(feats) if state.config.freeze_encoder else feats


def _value(state: State, vf_params, obs, train, key):
    return _nets(state)[2].apply({"params": vf_params["head"]}, _features(state, vf_params, obs, train, key))


def update_step(state: State, batch: Batch):
    """One gradient step -> (state, metrics), un-jitted: callers that compile it their own way
    (parallel.data_parallel_update) take this; `update` is it under jax.jit."""
    c = state.config
    common.check_frozen_features(batch.obs, c.freeze_encoder)
    # this batch's features join the statistics before they are used
    state = state.replace(moments=common.folded_moments(state.moments, lambda obs: raw_features(state, obs),
                                                        batch.obs, c.feature_momentum))
    rng, k_next, k_q, k_target, k_v, k_pi = jax.random.split(state.rng, 6)
    actions = batch.actions.astype(jnp.float32)
    rewards = batch.rewards.astype(jnp.float32)
    not_done = 1.0 - batch.dones.astype(jnp.float32)
    actor_net = _nets(state)[3]

    next_v = _value(state, state.vf.params, batch.next_obs, True, k_next)
    q_target = jax.lax.stop_gradient(rewards + not_done * c.discount * next_v)

    def critic_loss(params):
        q = _q(state, params, batch.obs, actions, True, k_q)  # (n, B)
        return jnp.sum(jnp.mean((q - q_target) ** 2, axis=-1)), q

    (loss_q, q), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic.params)
    critic_state = state.critic.apply_gradients(grads=grads)

    q_min = jax.lax.stop_gradient(_q(state, state.critic_target, batch.obs, actions, True, k_target).min(0))

    def vf_loss(params):
        v = _value(state, params, batch.obs, True, k_v)
        return expectile_loss(q_min - v, c.expectile), v

    (loss_v, v), grads = jax.value_and_grad(vf_loss, has_aux=True)(state.vf.params)
    vf_state = state.vf.apply_gradients(grads=grads)

    advantage = q_min - jax.lax.stop_gradient(v)
    weights = jnp.clip(jnp.exp(advantage / c.beta), -c.max_weight, c.max_weight)

    def actor_loss(params):
        mean, std = actor_net.apply({"params": params["head"]}, _features(state, params, batch.obs, True, k_pi))
        log_prob = gaussian_log_prob(mean, std, actions)
        return jnp.mean(-log_prob * weights), log_prob

    (loss_pi, log_prob), grads = jax.value_and_grad(actor_loss, has_aux=True)(state.actor.params)
    actor_state = state.actor.apply_gradients(grads=grads)

    new_state = state.replace(
        critic=critic_state, vf=vf_state, actor=actor_state, rng=rng,
        critic_target=common.soft_update(state.critic_target, critic_state.params, c.target_tau, c.freeze_encoder),
    )
    metrics = {"critic/loss": loss_q / c.num_critics, "critic/q": jnp.mean(q), "vf/loss": loss_v,
               "vf/v": jnp.mean(v), "actor/loss": loss_pi, "actor/log_prob": jnp.mean(log_prob),
               "adv/mean": jnp.mean(advantage), "adv/weight": jnp.mean(weights)}
    return new_state, metrics


update = jax.jit(update_step)  # update_step, compiled: what a single-device training loop calls


def load_encoder(state: State, encoder_params) -> State:
    """`state` with every observation encoder (each critic's, its targets', V's and the actor's
    unless shared) starting from `encoder_params`, e.g. an encoder pretrained on the objects'
    state (object_pretraining)."""
    n = None if state.config.share_encoder else state.config.num_critics
    critic = common.load_encoder_params(state.critic.params, encoder_params, n, "IQL")
    vf, actor = state.vf.params, state.actor.params
    if not state.config.share_encoder:
        vf = common.load_encoder_params(vf, encoder_params, None, "IQL")
        actor = common.load_encoder_params(actor, encoder_params, None, "IQL")
    return state.replace(critic=common.replace_params(state.critic, critic),
                         critic_target={**state.critic_target, "encoder": critic["encoder"]},
                         vf=common.replace_params(state.vf, vf), actor=common.replace_params(state.actor, actor))


def encoder_params(state: State):
    """The first critic's observation encoder's parameters (what `raw_features` runs)."""
    return common.first_encoder_params(state.critic.params, state.config.share_encoder)


def raw_features(state: State, obs) -> jax.Array:
    """The first critic's encoder features in evaluation mode, before any standardization,
    (..., F): with a frozen encoder loaded into every network (`load_encoder`), what a batch may
    carry precomputed as common.FROZEN_FEATURES_KEY."""
    return common.encode(_nets(state)[0], encoder_params(state), obs, False, jax.random.PRNGKey(0), None)


def q_value(state: State, obs, actions) -> jax.Array:
    """min_k Q_k(s, a) of the online critics (evaluation mode) for a batch."""
    return _q(state, state.critic.params, obs, actions, False, jax.random.PRNGKey(0)).min(0)


def value(state: State, obs) -> jax.Array:
    return _value(state, state.vf.params, obs, False, jax.random.PRNGKey(0))


def act(state: State, obs, key: jax.Array) -> jax.Array:
    """One observation (no batch dim) -> the Gaussian's mean action (A,)."""
    del key  # deterministic evaluation (robomimic low_noise_eval)
    feats = _features(state, state.actor.params, common.add_batch_dim(obs), False, jax.random.PRNGKey(0))
    mean, _ = _nets(state)[3].apply({"params": state.actor.params["head"]}, feats)
    return mean[0]


initial_policy_state, policy_step = common.stateless_policy(act)
