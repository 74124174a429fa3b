"""Batch-Constrained Q-learning (Fujimoto et al. 2019) as robomimic runs it (algo/bcq.py).

An action VAE models the data's actions; n Q networks with Polyak targets are trained on
  y = r + (1 - done) * gamma * max_j [w * min_k Q'_k(s', a_j) + (1 - w) * max_k Q'_k(s', a_j)],
a_j ~ VAE(s'), j = 1..10, w = 0.75; the perturbation actor is off (robomimic's default), so the
policy is argmax_j Q_1(s, a_j) over 100 VAE samples. As in robomimic the VAE steps first and the
target uses the updated VAE. Unlike robomimic, the observation is encoded once and its features
tiled over the action samples (robomimic re-encodes the tiled observations), which is equivalent.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from flax.training.train_state import TrainState

from gsrl_jax.nets.obs_encoder import ObsEncoderConfig
from gsrl_jax.rl import common
from gsrl_jax.rl import moments as moments_lib
from gsrl_jax.rl.vae import ConditionalVAE, VAEConfig
from gsrl_jax.types import Batch


@dataclasses.dataclass(frozen=True)
class Config:
    """robomimic BCQ, image PH paper config (robomimic's published image configs); bcq_config.py where that is silent."""

    discount: float = 0.99  # bcq_config algo.discount
    target_tau: float = 5e-4  # image paper config (bcq_config default 0.005)
    critic_lr: float = 1e-3  # bcq_config optim_params.critic
    critic_dims: tuple[int, ...] = (300, 400)  # bcq_config critic.layer_dims
    num_critics: int = 2  # bcq_config critic.ensemble.n
    ensemble_weight: float = 0.75  # bcq_config critic.ensemble.weight
    num_action_samples: int = 10  # bcq_config critic.num_action_samples
    num_action_samples_rollout: int = 100  # bcq_config critic.num_action_samples_rollout
    vae: VAEConfig = VAEConfig(  # image paper config: latent 14, kl 0.05, (1024, 1024)
        latent_dim=14, kl_weight=0.05, encoder_dims=(1024, 1024), decoder_dims=(1024, 1024)
    )
    vae_lr: float = 1e-4  # image paper config (bcq_config default 1e-3)
    encoder: ObsEncoderConfig = ObsEncoderConfig()
    share_encoder: bool = False  # robomimic: every network has its own observation encoder
    # rollouts act with the parameters' moving average (policy_average); robomimic: 0, the last ones
    policy_average_decay: float = 0.0
    # Every learning rate follows a cosine from its value down to 0 over this many updates
    # (common.adam); 0: constant, as in robomimic's configs for these learners
    lr_decay_steps: int = 0
    # The observation encoders keep the parameters they start from (`load_encoder`, e.g. those of
    # object_pretraining): no loss trains them, and an update computes no gradient through them.
    # False: robomimic's BCQ, whose losses train its encoders.
    freeze_encoder: bool = False
    # The networks read the shared encoder's features standardized by running moments (moments.py),
    # as IRIS's do: a pretrained encoder's features mix the hand's position in metres (a few cm of
    # spread) with learned features of unit scale. False: robomimic's BCQ, raw. Needs share_encoder.
    standardize_features: bool = False
    feature_momentum: float = 0.01  # the moments' EMA weight once past the first 100 updates

    @property
    def encoder_lr(self) -> float:
        """The rate of the network that owns the (shared) encoder: the critic."""
        return self.critic_lr

    def small(self) -> "Config":
        """Narrow networks for CPU runs and tests: the small observation encoder, 64-wide critics
        and a 128-wide VAE; every other setting as here."""
        return dataclasses.replace(self, encoder=self.encoder.small(), critic_dims=(64, 64), vae=dataclasses.replace(
            self.vae, encoder_dims=(128, 128), decoder_dims=(128, 128)))


@struct.dataclass
class State:
    critic: TrainState  # params {"encoder", "head"}, stacked over the ensemble axis
    critic_target: Any
    vae: TrainState  # params {"head"} (+ "encoder" unless shared)
    # of the shared encoder's features where Config.standardize_features, else None
    moments: moments_lib.Moments | None
    rng: jax.Array
    config: Config = struct.field(pytree_node=False)
    obs_info: common.ObsInfo = struct.field(pytree_node=False)
    action_dim: int = struct.field(pytree_node=False)


def _nets(config: Config, obs_info: common.ObsInfo, action_dim: int):
    encoder = obs_info.encoder(config.encoder)
    q_head = common.QHead(tuple(config.critic_dims))
    vae = ConditionalVAE(action_dim, config.vae, squash=True)
    return encoder, q_head, vae


def init(key: jax.Array, obs_spec, action_dim: int, config: Config = Config()) -> State:
    if action_dim <= 0:
        raise ValueError(f"action_dim must be positive, got {action_dim}")
    common.check_standardizable(config)
    obs_info = common.ObsInfo.from_spec(obs_spec)
    encoder, q_head, vae = _nets(config, obs_info, action_dim)
    k_enc, k_q, k_venc, k_vae, rng = jax.random.split(key, 5)
    n = config.num_critics
    enc_params = common.init_encoder(encoder, k_enc, obs_info, None if config.share_encoder else n)
    feats = encoder.apply({"params": enc_params if config.share_encoder else
                           jax.tree.map(lambda p: p[0], enc_params)}, obs_info.example())
    actions = jnp.zeros((1, action_dim))
    critic_params = {"encoder": enc_params,
                     "head": common.init_head(q_head, k_q, feats, actions, ensemble=n)}
    vae_params = {"head": common.init_head(vae, k_vae, actions, feats, k_vae)}
    if not config.share_encoder:
        vae_params["encoder"] = common.init_encoder(encoder, k_venc, obs_info, None)
    return State(
        critic=common.make_train_state(critic_params, config.critic_lr, config.policy_average_decay,
                                        config.lr_decay_steps),
        critic_target=critic_params,
        vae=common.make_train_state(vae_params, config.vae_lr, config.policy_average_decay,
                                        config.lr_decay_steps),
        moments=moments_lib.init(feats.shape[-1]) if config.standardize_features else None,
        rng=rng, config=config, obs_info=obs_info, action_dim=action_dim,
    )


def _critic_features(state: State, params, obs, train, key):
    """(features, stacked): (n, ..., F) per-critic features, or shared (..., F)."""
    encoder, _, _ = _nets(state.config, state.obs_info, state.action_dim)
    n = None if state.config.share_encoder else state.config.num_critics
    feats = common.encode(encoder, params["encoder"], obs, train, key, n)
    feats = common.standardized(state.moments, feats)
    return (jax.lax.stop_gradient(feats) if state.config.freeze_encoder else feats), n is not None


def _vae_features(state: State, vae_params, critic_params, obs, train, key):
    encoder, _, _ = _nets(state.config, state.obs_info, state.action_dim)
    if state.config.share_encoder:
        feats = common.encode(encoder, critic_params["encoder"], obs, train, key, None)
        return jax.lax.stop_gradient(common.standardized(state.moments, feats))
    feats = common.encode(encoder, vae_params["encoder"], obs, train, key, None)
    return jax.lax.stop_gradient(feats) if state.config.freeze_encoder else feats


def _q_values(state: State, params, feats, stacked, actions):
    _, q_head, _ = _nets(state.config, state.obs_info, state.action_dim)
    return common.apply_ensemble(q_head, params["head"], feats, actions, features_stacked=stacked)


def _sample_actions(state: State, vae_params, cond, num: int, key):
    """(..., F) conditions -> (..., num, A) VAE samples."""
    _, _, vae = _nets(state.config, state.obs_info, state.action_dim)
    tiled = jnp.broadcast_to(cond[..., None, :], cond.shape[:-1] + (num, cond.shape[-1]))
    return vae.apply({"params": vae_params["head"]}, tiled, key, method=ConditionalVAE.sample)


def _target_values(state: State, vae_params, batch: Batch, key):
    c = state.config
    k_cond, k_samp, k_feat = jax.random.split(key, 3)
    cond = _vae_features(state, vae_params, state.critic.params, batch.next_obs, True, k_cond)
    next_actions = _sample_actions(state, vae_params, cond, c.num_action_samples, k_samp)
    feats, stacked = _critic_features(state, state.critic_target, batch.next_obs, True, k_feat)
    feats = feats[..., None, :]  # broadcast over the action samples
    q = _q_values(state, state.critic_target, feats, stacked, next_actions)  # (n, B, S)
    mixed = c.ensemble_weight * q.min(0) + (1 - c.ensemble_weight) * q.max(0)
    value = mixed.max(-1)
    not_done = 1.0 - batch.dones.astype(jnp.float32)
    return batch.rewards.astype(jnp.float32) + not_done * c.discount * value


def update_step(state: State, batch: Batch):
    """One gradient step -> (state, metrics), un-jitted: callers that compile it their own way
    (parallel.data_parallel_update) take this; `update` is it under jax.jit."""
    c = state.config
    common.check_frozen_features(batch.obs, c.freeze_encoder)
    # this batch's features join the statistics before they are used
    state = state.replace(moments=common.folded_moments(state.moments, lambda obs: raw_features(state, obs),
                                                        batch.obs, c.feature_momentum))
    rng, k_vae_feat, k_vae, k_target, k_critic = jax.random.split(state.rng, 5)
    _, _, vae = _nets(c, state.obs_info, state.action_dim)
    actions = batch.actions.astype(jnp.float32)

    def vae_loss(vae_params):
        cond = _vae_features(state, vae_params, state.critic.params, batch.obs, True, k_vae_feat)
        loss, recon, kl = vae.apply({"params": vae_params["head"]}, actions, cond, k_vae)
        return loss, (recon, kl)

    (loss_vae, (recon, kl)), grads = jax.value_and_grad(vae_loss, has_aux=True)(state.vae.params)
    vae_state = state.vae.apply_gradients(grads=grads)

    targets = jax.lax.stop_gradient(_target_values(state, vae_state.params, batch, k_target))

    def critic_loss(params):
        feats, stacked = _critic_features(state, params, batch.obs, True, k_critic)
        q = _q_values(state, params, feats, stacked, actions)  # (n, B)
        # robomimic: one MSE per critic, each with its own optimizer -> the sum of the losses.
        return jnp.sum(jnp.mean((q - targets) ** 2, axis=-1)), q

    (loss_q, q), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic.params)
    critic_state = state.critic.apply_gradients(grads=grads)
    critic_target = common.soft_update(state.critic_target, critic_state.params, c.target_tau, c.freeze_encoder)
    new_state = state.replace(critic=critic_state, critic_target=critic_target, vae=vae_state, rng=rng)
    metrics = {"vae/loss": loss_vae, "vae/recon": recon, "vae/kl": kl,
               "critic/loss": loss_q / c.num_critics, "critic/q": jnp.mean(q),
               "critic/target": jnp.mean(targets)}
    return new_state, metrics


update = jax.jit(update_step)  # update_step, compiled: what a single-device training loop calls


def load_encoder(state: State, encoder_params) -> State:
    """`state` with every observation encoder (each critic's, its targets', the VAE's unless
    shared) starting from `encoder_params`, e.g. an encoder pretrained on the objects' state
    (object_pretraining)."""
    n = None if state.config.share_encoder else state.config.num_critics
    critic = common.load_encoder_params(state.critic.params, encoder_params, n, "BCQ")
    vae = state.vae.params
    if not state.config.share_encoder:
        vae = common.load_encoder_params(vae, encoder_params, None, "BCQ")
    return state.replace(critic=common.replace_params(state.critic, critic),
                         critic_target={**state.critic_target, "encoder": critic["encoder"]},
                         vae=common.replace_params(state.vae, vae))


def encoder_params(state: State):
    """The first critic's observation encoder's parameters (what `raw_features` runs)."""
    return common.first_encoder_params(state.critic.params, state.config.share_encoder)


def raw_features(state: State, obs) -> jax.Array:
    """The first critic's encoder features in evaluation mode, before any standardization,
    (..., F): with a frozen encoder loaded into every network (`load_encoder`), what a batch may
    carry precomputed as common.FROZEN_FEATURES_KEY."""
    encoder, _, _ = _nets(state.config, state.obs_info, state.action_dim)
    return common.encode(encoder, encoder_params(state), obs, False, jax.random.PRNGKey(0), None)


def q_value(state: State, obs, actions) -> jax.Array:
    """Q_1(s, a) of the first critic for a batch (evaluation mode), as robomimic's value queries."""
    feats, stacked = _critic_features(state, state.critic.params, obs, False, jax.random.PRNGKey(0))
    return _q_values(state, state.critic.params, feats, stacked, actions)[0]


def best_value_and_action(state: State, obs, key, num_samples: int | None = None, target=False):
    """robomimic `_get_best_value`: max_j Q_1(s, a_j) over VAE samples, for a batch of obs.
    With `target=True` the target critic is used (IRIS plans in the target encoder's space)."""
    num = state.config.num_action_samples_rollout if num_samples is None else num_samples
    k_cond, k_samp = jax.random.split(key)
    critic = state.critic_target if target else state.critic.params
    cond = _vae_features(state, state.vae.params, critic, obs, False, k_cond)
    candidates = _sample_actions(state, state.vae.params, cond, num, k_samp)  # (B, S, A)
    feats, stacked = _critic_features(state, critic, obs, False, k_cond)
    q = _q_values(state, critic, feats[..., None, :], stacked, candidates)[0]  # (B, S)
    best = jnp.argmax(q, axis=-1)
    take = lambda x: jnp.take_along_axis(x, best[..., None], axis=-1)[..., 0]  # noqa: E731
    action = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    return take(q), action


def act(state: State, obs, key: jax.Array) -> jax.Array:
    """One observation (no batch dim) -> action (A,)."""
    _, action = best_value_and_action(state, common.add_batch_dim(obs), key)
    return action[0]


initial_policy_state, policy_step = common.stateless_policy(act)


def value_of_features(state: State, feats: jax.Array, key: jax.Array, num_samples: int | None = None,
                      target: bool = False) -> jax.Array:
    """max_j Q_1(z, a_j), a_j ~ VAE(z), for features z (..., F) of the shared encoder.

    Only meaningful with `share_encoder=True`, where the VAE and every critic read the same
    features; IRIS uses it to score subgoals given in that feature space."""
    if not state.config.share_encoder:
        raise ValueError("value_of_features needs a BCQ state built with share_encoder=True")
    num = state.config.num_action_samples_rollout if num_samples is None else num_samples
    critic = state.critic_target if target else state.critic.params
    candidates = _sample_actions(state, state.vae.params, feats, num, key)  # (..., S, A)
    q = _q_values(state, critic, feats[..., None, :], False, candidates)[0]
    return q.max(-1)


def encode_shared(state: State, obs, target: bool = False) -> jax.Array:
    """Evaluation-mode features of the shared critic encoder (the space IRIS plans in)."""
    if not state.config.share_encoder:
        raise ValueError("encode_shared needs a BCQ state built with share_encoder=True")
    critic = state.critic_target if target else state.critic.params
    feats, _ = _critic_features(state, critic, obs, False, jax.random.PRNGKey(0))
    return feats
