"""IRIS (Mandlekar et al. 2020), robomimic's algo/iris.py: a value planner over subgoals plus a
goal-conditioned BC-RNN.

- Planner: a cVAE p(g | s) with a learned 10-mode GMM prior over the state H = 10 steps ahead.
- Value: BCQ (see bcq.py) trained on single transitions from the same sequences.
- Actor: BC-RNN (LSTM 2x400, then MLP) on [obs features, subgoal], trained by MSE on the data's
  actions with the subgoal g = s_{t+H} of the sequence (robomimic "separate" mode).
- Acting: every 10 steps draw 100 subgoals from the cVAE, keep the one whose BCQ value
  max_j Q_1(g, a_j) is highest (robomimic's ValuePlanner, online critic); the LSTM state is reset
  every 10 steps (robomimic RNN horizon).

Subgoal space (our decision; robomimic only ran IRIS on low-dimensional states, where the subgoal
is the raw future observation): the subgoal is the FEATURE VECTOR z(s) = [proprio, modality
features] of IRIS's one observation encoder. The actor's behaviour-cloning loss and the
planner's loss train it (planner_trains_encoder): both are dense and depend on where the
object is, while the value's TD loss on a sparse reward says little in a few thousand steps.
The value reads the features through `stop_gradient`, so the value BCQ runs on features (an
identity encoder). Each update encodes every observation it reads once, in one batched call:
the actor's sequence, the first transition's next observation and the subgoal observation. For
"low_dim"/"object" runs the encoder is the identity concatenation, so only the standardized
features and the planner's offset target differ from robomimic's IRIS on raw states.

Batches are sequences (B, T, ...) with T >= H: the planner uses (s_0, s_H), the value BCQ the
transitions at t = 0, the actor the whole sequence.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct
from flax.training.train_state import TrainState

from gsrl_jax.nets.mlp import MLP
from gsrl_jax.nets.obs_encoder import ObsEncoderConfig, feature_proprio_keys
from gsrl_jax.rl import bcq, common
from gsrl_jax.rl import moments as moments_lib
from gsrl_jax.rl import object_targets
from gsrl_jax.rl import policy_average
from gsrl_jax.rl.vae import ConditionalVAE, VAEConfig
from gsrl_jax.types import Batch


@dataclasses.dataclass(frozen=True)
class Config:
    """robomimic iris_config.py + the paper's settings (GSRL Sec. V-A) + our own, each marked."""

    subgoal_horizon: int = 10  # value_planner.planner.subgoal_horizon
    subgoal_update_interval: int = 10  # algo.subgoal_update_interval
    num_subgoal_samples: int = 100  # value_planner.num_samples
    planner_vae: VAEConfig = VAEConfig(  # paper: latent 14, kl 5e-4, GMM prior 10 modes, (1024, 1024)
        latent_dim=14, kl_weight=5e-4, encoder_dims=(1024, 1024), decoder_dims=(1024, 1024),
        gmm_modes=10,
    )
    planner_lr: float = 1e-3  # paper: planner lr 1e-3
    # The cVAE models the subgoal's offset z(s_H) - z(s_0) rather than z(s_H) itself. Most
    # features barely move in H steps (quaternions, a resting cube), so the absolute target
    # spends its reconstruction loss re-encoding the present; the offset leaves only the motion.
    # With standardized features (below) it took the planner's samples on Lift state from 5.6 cm
    # to 1.1 cm of the true subgoal (the hand moves 5.9 cm; BENCHMARKS, "IRIS's planner").
    planner_residual: bool = True
    # IRIS's networks see the encoder's features standardized by running moments (moments.py):
    # raw, the subgoal's centimetre-scale motion sits beside the cVAE's unit-variance latent, and
    # the decoder learned it ~6x slower (Lift state, 1000 steps: 5.8 cm against 1.0 cm from the
    # true subgoal; BENCHMARKS, "IRIS's planner"). robomimic's low-dim runs feed raw observations.
    standardize_features: bool = True
    # The planner's loss also trains the encoder (through z(s_0); its targets stay fixed). The
    # actor alone trains it weakly: its goal z(s_H) holds the hand's future position, which gives
    # most of the action away, so behaviour cloning needs little of where the object is, while
    # predicting that future from the present needs exactly that.
    planner_trains_encoder: bool = True
    # Which part of z(s) the planner predicts and the actor is conditioned on (robomimic's
    # `observation.modalities.subgoal` keys): "features" is all of z(s); "proprio" is only its
    # proprioception (the hands' poses and grippers), so that the planner's target is fixed data
    # rather than the encoder's own, moving outputs, and predicting where the hand goes next
    # needs the object's position from the condition z(s_0).
    subgoal: str = "features"
    feature_momentum: float = 0.01  # the moments' EMA weight once past the first 100 updates
    # scores subgoal features; its own encoder is the identity on them (so `encoder` is unused)
    value: bcq.Config = bcq.Config(share_encoder=True)
    actor_lr: float = 1e-4  # bc_config optim_params.policy
    rnn_hidden: int = 400  # bc_config rnn.hidden_dim
    rnn_layers: int = 2  # bc_config rnn.num_layers
    rnn_horizon: int = 10  # bc_config rnn.horizon (LSTM state reset at rollout)
    actor_dims: tuple[int, ...] = (1024, 1024)  # bc_config actor_layer_dims (after the RNN)
    encoder: ObsEncoderConfig = ObsEncoderConfig()  # IRIS's one observation encoder (the subgoal space)
    # rollouts act with the parameters' moving average (policy_average); robomimic: 0, the last ones
    policy_average_decay: float = 0.0
    # Every learning rate follows a cosine from its value down to 0 over this many updates
    # (common.adam); 0: constant, as in robomimic's configs for these learners
    lr_decay_steps: int = 0
    # Weight of the auxiliary loss that reads the dataset's object state back from z(s)
    # (object_targets; training only, the policy acts on its camera modality alone). 0: the
    # paper's IRIS. Batches must then carry object_targets.OBJECT_TARGET.
    aux_object_weight: float = 0.0
    # The observation encoder keeps the parameters it starts from (`load_encoder`, e.g. those of
    # object_pretraining): no loss trains it, and an update computes no gradient through it.
    # False: the paper's IRIS, whose losses train the encoder.
    freeze_encoder: bool = False

    @property
    def encoder_lr(self) -> float:
        """The rate of the network that owns the observation encoder: the actor."""
        return self.actor_lr

    def small(self) -> "Config":
        """Narrow networks for CPU runs and tests: the small observation encoder (here and in the
        value BCQ), a 64-wide LSTM and actor, 128-wide cVAEs; every other setting as here."""
        value = dataclasses.replace(self.value.small(), encoder=self.encoder.small())
        return dataclasses.replace(self, encoder=self.encoder.small(), value=value, rnn_hidden=64, actor_dims=(64, 64),
                                   planner_vae=dataclasses.replace(self.planner_vae, encoder_dims=(128, 128),
                                                                   decoder_dims=(128, 128)))


class RNNActor(nn.Module):
    """[obs features, goal] sequence (B, T, F) -> actions (B, T, A) through stacked LSTMs."""

    action_dim: int
    hidden: int
    layers: int
    dims: tuple[int, ...]

    @nn.compact
    def __call__(self, x, carry):
        new_carry = []
        for i in range(self.layers):
            rnn = nn.RNN(nn.OptimizedLSTMCell(self.hidden), name=f"lstm_{i}")
            c, x = rnn(x, initial_carry=carry[i], return_carry=True)
            new_carry.append(c)
        actions = jnp.tanh(MLP(self.dims, out_dim=self.action_dim, name="mlp")(x))
        return actions, tuple(new_carry)

    def initial_carry(self, batch_shape):
        zeros = jnp.zeros(tuple(batch_shape) + (self.hidden,))
        return tuple((zeros, zeros) for _ in range(self.layers))


FEATURES_KEY = "low_dim"  # the value BCQ's observation: subgoal features, passed through unencoded
FROZEN_FEATURES_KEY = common.FROZEN_FEATURES_KEY


@struct.dataclass
class State:
    value: bcq.State  # BCQ over subgoal features {FEATURES_KEY: (F,)}
    planner: TrainState  # cVAE over subgoal features
    actor: TrainState  # {"encoder", "head"}; the encoder defines the subgoal space
    moments: moments_lib.Moments  # of the encoder's raw features (standardize_features)
    # of the object-state targets where aux_object_weight > 0, else None (orbax saves no empty arrays)
    object_moments: moments_lib.Moments | None
    rng: jax.Array
    config: Config = struct.field(pytree_node=False)
    obs_info: common.ObsInfo = struct.field(pytree_node=False)
    action_dim: int = struct.field(pytree_node=False)
    feature_dim: int = struct.field(pytree_node=False)
    subgoal_dim: int = struct.field(pytree_node=False)  # the leading dims of z(s) that form a subgoal


@struct.dataclass
class PolicyState:
    """What IRIS carries between rollout steps (one environment)."""

    subgoal: jax.Array  # (G,) current subgoal
    lstm: Any  # per-layer (c, h)
    step: jax.Array  # int32 steps taken so far


SUBGOALS = ("features", "proprio")


def _nets(c: Config, obs_info: common.ObsInfo, action_dim: int, subgoal_dim: int):
    return (obs_info.encoder(c.encoder), ConditionalVAE(subgoal_dim, c.planner_vae, squash=False),
            RNNActor(action_dim, c.rnn_hidden, c.rnn_layers, tuple(c.actor_dims)))


def subgoal_dim(config: Config, obs_info: common.ObsInfo, feature_dim: int) -> int:
    """How many leading dims of z(s) a subgoal keeps: all, or the proprio keys' (which the
    observation encoder puts first, `feature_proprio_keys`)."""
    if config.subgoal == "features":
        return feature_dim
    shapes = {k: shape for k, shape, _ in obs_info.shapes}
    keys = feature_proprio_keys(obs_info.modality, obs_info.proprio_keys, config.encoder)
    return sum(math.prod(shapes[k]) for k in keys)


def subgoal_of(state: "State", feats: jax.Array) -> jax.Array:
    """The subgoal part (..., G) of features z(s) (..., F)."""
    return feats[..., : state.subgoal_dim]


def _value_obs(features: jax.Array) -> dict:
    return {FEATURES_KEY: features}


def init(key: jax.Array, obs_spec, action_dim: int, config: Config = Config()) -> State:
    if not config.value.share_encoder:
        raise ValueError("IRIS's value BCQ must use share_encoder=True (it scores subgoal features)")
    if config.subgoal not in SUBGOALS:
        raise ValueError(f"IRIS subgoal must be one of {SUBGOALS}, got {config.subgoal!r}")
    if config.subgoal_horizon < 1:
        raise ValueError(f"subgoal_horizon must be >= 1, got {config.subgoal_horizon}")
    k_value, k_plan, k_enc, k_actor, rng = jax.random.split(key, 5)
    obs_info = common.ObsInfo.from_spec(obs_spec)
    encoder = obs_info.encoder(config.encoder)
    enc_params = common.init_encoder(encoder, k_enc, obs_info, None)
    feats = encoder.apply({"params": enc_params}, obs_info.example((1, 1)))  # (1, 1, F)
    fdim = int(feats.shape[-1])
    gdim = subgoal_dim(config, obs_info, fdim)
    if gdim == 0:
        raise ValueError("IRIS subgoal='proprio' needs proprio keys in the observation")
    value = bcq.init(k_value, _value_obs(jax.ShapeDtypeStruct((gdim,), jnp.float32)), action_dim, config.value)
    _, planner, actor = _nets(config, obs_info, action_dim, gdim)
    planner_params = common.init_head(planner, k_plan, jnp.zeros((1, gdim)), jnp.zeros((1, fdim)), k_plan)
    x = jnp.concatenate([feats, jnp.zeros((1, 1, gdim))], -1)
    head = common.init_head(actor, k_actor, x, actor.initial_carry((1,)))
    actor_params = {"encoder": enc_params, "head": head}
    object_dim = 0
    if config.aux_object_weight > 0:
        object_dim = obs_info.target_dim(object_targets.OBJECT_TARGET)
        actor_params["object_head"] = common.init_head(object_targets.ObjectHead(object_dim), k_actor, feats)
    return State(
        value=value, planner=common.make_train_state(planner_params, config.planner_lr, config.policy_average_decay,
                                        config.lr_decay_steps),
        actor=common.make_train_state(actor_params, config.actor_lr, config.policy_average_decay,
                                        config.lr_decay_steps),
        moments=moments_lib.init(fdim), object_moments=moments_lib.init(object_dim) if object_dim else None,
        rng=rng, config=config, obs_info=obs_info, action_dim=action_dim,
        feature_dim=fdim, subgoal_dim=gdim,
    )


def load_encoder(state: State, encoder_params) -> State:
    """`state` with its observation encoder's parameters replaced (same structure), e.g. by an
    encoder pretrained on the objects' state (object_pretraining). The feature moments restart,
    since they describe the old encoder's features."""
    params = common.load_encoder_params(state.actor.params, encoder_params, None, "IRIS")
    return state.replace(actor=common.replace_params(state.actor, params), moments=moments_lib.init(state.feature_dim))


def encoder_params(state: State):
    """The parameters of IRIS's one observation encoder (what `raw_features` runs)."""
    return state.actor.params["encoder"]


def _at(tree, t):
    return jax.tree.map(lambda x: x[:, t], tree)


def update_step(state: State, batch: Batch):
    """One gradient step -> (state, metrics), un-jitted: callers that compile it their own way
    (parallel.data_parallel_update) take this; `update` is it under jax.jit."""
    c = state.config
    h = c.subgoal_horizon
    if batch.actions.ndim != 3 or batch.actions.shape[1] < h:
        raise ValueError(f"IRIS needs sequence batches (B, T >= {h}, A), got actions {batch.actions.shape}")
    common.check_frozen_features(batch.obs, c.freeze_encoder)
    rng, k_plan, k_actor = jax.random.split(state.rng, 3)
    gdim = state.subgoal_dim
    encoder, planner, actor = _nets(c, state.obs_info, state.action_dim, gdim)
    seq = batch.actions.shape[1]
    # Every observation this update reads, in one (B, T + 2) batch: the sequence, s_1 (the
    # value's next observation) and s_H (the subgoal).
    every_obs = jax.tree.map(lambda o, n: jnp.concatenate([o, n[:, :1], n[:, h - 1:h]], axis=1),
                             batch.obs, batch.next_obs)
    actions = batch.actions.astype(jnp.float32)
    object_moments = state.object_moments
    if c.aux_object_weight > 0:
        object_state = every_obs[object_targets.OBJECT_TARGET][:, :seq]
        object_moments = moments_lib.update(object_moments, object_state, c.feature_momentum)

    # Actor: goal-conditioned BC-RNN over the sequence, goal z(s_H) at every step. Planner:
    # p(g(s_H) | z(s_0)), g the subgoal part of z. One loss, so that the planner's gradient can
    # reach the encoder.
    def losses(params, planner_params):
        # (B, T + 2, F); or a frozen encoder's output computed beforehand (FROZEN_FEATURES_KEY)
        raw = common.encode(encoder, params["encoder"], every_obs, True, k_actor, None)
        if c.freeze_encoder:
            raw = jax.lax.stop_gradient(raw)
        feats = _standardize(state, raw)
        z_goal = jax.lax.stop_gradient(subgoal_of(state, feats[:, seq + 1]))
        goal = jnp.broadcast_to(z_goal[:, None, :], (feats.shape[0], seq, gdim))
        pred, _ = actor.apply({"params": params["head"]}, jnp.concatenate([feats[:, :seq], goal], -1),
                              actor.initial_carry(feats.shape[:1]))
        loss_actor = jnp.mean((pred - actions) ** 2)
        z_now = feats[:, 0] if c.planner_trains_encoder else jax.lax.stop_gradient(feats[:, 0])
        g_now = jax.lax.stop_gradient(subgoal_of(state, z_now))
        target = z_goal - g_now if c.planner_residual else z_goal
        loss_plan, recon, kl = planner.apply({"params": planner_params}, target, z_now, k_plan)
        loss_object = jnp.zeros(())
        if c.aux_object_weight > 0:
            head = object_targets.ObjectHead(object_moments.mean.shape[0])
            loss_object = object_targets.loss(head, params["object_head"], feats[:, :seq], object_state,
                                              object_moments)
        total = loss_actor + loss_plan + c.aux_object_weight * loss_object
        return total, (loss_actor, loss_plan, recon, kl, loss_object, feats, raw)

    (_, (loss_actor, loss_plan, recon, kl, loss_object, feats, raw)), (grads, planner_grads) = jax.value_and_grad(
        losses, argnums=(0, 1), has_aux=True)(state.actor.params, state.planner.params)
    actor_state = state.actor.apply_gradients(grads=grads)
    planner_state = state.planner.apply_gradients(grads=planner_grads)
    moments = moments_lib.update(state.moments, raw, c.feature_momentum)
    feats = jax.lax.stop_gradient(feats)
    z_now, z_next = feats[:, 0], feats[:, seq]

    # Value: BCQ on the first transition of every sequence, in subgoal space (robomimic's value
    # scores subgoals, so it reads what a subgoal holds).
    first = Batch(_value_obs(subgoal_of(state, z_now)), batch.actions[:, 0], batch.rewards[:, 0],
                  _value_obs(subgoal_of(state, z_next)), batch.dones[:, 0])
    value_state, value_metrics = bcq.update_step(state.value, first)

    metrics = {f"value/{k}": v for k, v in value_metrics.items()}
    metrics.update({"planner/loss": loss_plan, "planner/recon": recon, "planner/kl": kl,
                    "actor/loss": loss_actor})
    if c.aux_object_weight > 0:
        metrics["actor/object_loss"] = loss_object
    new = state.replace(value=value_state, planner=planner_state, actor=actor_state, moments=moments,
                        object_moments=object_moments, rng=rng)
    return new, metrics


update = jax.jit(update_step)  # update_step, compiled: what a single-device training loop calls


def _standardize(state: State, raw: jax.Array) -> jax.Array:
    if not state.config.standardize_features:
        return raw
    return moments_lib.standardize(state.moments, raw)


def raw_features(state: State, obs) -> jax.Array:
    """The encoder's output before standardization, in evaluation mode, (..., F): with a frozen
    encoder (Config.freeze_encoder) what a batch may carry precomputed as FROZEN_FEATURES_KEY."""
    encoder, _, _ = _nets(state.config, state.obs_info, state.action_dim, state.subgoal_dim)
    return common.encode(encoder, state.actor.params["encoder"], obs, False, jax.random.PRNGKey(0), None)


def features(state: State, obs) -> jax.Array:
    """Evaluation-mode features z(s) of IRIS's encoder (the subgoal space), (..., F)."""
    return _standardize(state, raw_features(state, obs))


def sample_subgoals(state: State, z_now: jax.Array, key: jax.Array) -> jax.Array:
    """`num_subgoal_samples` cVAE subgoals for features (B, F) -> (B, S, G)."""
    c = state.config
    _, planner, _ = _nets(c, state.obs_info, state.action_dim, state.subgoal_dim)
    cond = jnp.broadcast_to(z_now[:, None, :], z_now.shape[:1] + (c.num_subgoal_samples, z_now.shape[-1]))
    goals = planner.apply({"params": state.planner.params}, cond, key, method=ConditionalVAE.sample)
    return goals + subgoal_of(state, cond) if c.planner_residual else goals


def plan_from_features(state: State, z_now: jax.Array, key: jax.Array) -> jax.Array:
    """Best of `num_subgoal_samples` cVAE subgoals by BCQ value, for features (B, F) -> (B, G)."""
    k_goal, k_value = jax.random.split(key)
    goals = sample_subgoals(state, z_now, k_goal)
    values = bcq.value_of_features(state.value, goals, k_value)  # (B, S)
    best = jnp.argmax(values, axis=-1)
    return jnp.take_along_axis(goals, best[:, None, None], axis=1)[:, 0]


def plan(state: State, obs, key: jax.Array) -> jax.Array:
    """Best of `num_subgoal_samples` cVAE subgoals by BCQ value, for a batch of obs -> (B, G)."""
    return plan_from_features(state, features(state, obs), key)


@jax.custom_batching.custom_vmap
def _replan_where_due(replan, state, z_now, key, subgoal):
    """plan from features z_now (F,) if `replan` else the current subgoal, for one environment."""
    return jax.lax.cond(replan, lambda: plan_from_features(state, z_now[None], key)[0], lambda: subgoal)


@_replan_where_due.def_vmap
def _replan_where_due_batched(axis_size, in_batched, replan, state, z_now, key, subgoal):
    # Under vmap a lax.cond turns into a select that plans on EVERY step. Environments of one
    # batched rollout replan together (every 10 steps), so plan only on steps where any env is
    # due, for the whole batch, and keep the old subgoal of the others.
    replan_b, state_b, z_b, key_b, subgoal_b = in_batched
    if any(jax.tree.leaves(state_b)):  # a batch of learner states: no shortcut, plain vmap
        def one(r, st, z, k, g):
            return jax.lax.cond(r, lambda: plan_from_features(st, z[None], k)[0], lambda: g)
        axes = [jax.tree.map(lambda b: 0 if b else None, x) for x in in_batched]
        return jax.vmap(one, in_axes=tuple(axes))(replan, state, z_now, key, subgoal), True

    def batch(x, is_batched):
        return jax.tree.map(lambda v, b: v if b else jnp.broadcast_to(v, (axis_size,) + v.shape),
                            x, is_batched)

    replan, z_now, key, subgoal = (batch(replan, replan_b), batch(z_now, z_b), batch(key, key_b),
                                   batch(subgoal, subgoal_b))

    def plan_all():
        fresh = jax.vmap(lambda z, k: plan_from_features(state, z[None], k)[0])(z_now, key)
        return jnp.where(replan[:, None], fresh, subgoal)

    return jax.lax.cond(jnp.any(replan), plan_all, lambda: subgoal), True


def initial_policy_state(state: State) -> PolicyState:
    _, _, actor = _nets(state.config, state.obs_info, state.action_dim, state.subgoal_dim)
    lstm = jax.tree.map(lambda x: x[0], actor.initial_carry((1,)))
    return PolicyState(subgoal=jnp.zeros((state.subgoal_dim,)), lstm=lstm, step=jnp.zeros((), jnp.int32))


def policy_step(state: State, obs, carry: PolicyState, key: jax.Array):
    """One observation (no batch dim) + carry -> (action (A,), new carry), acting with the
    networks' averaged parameters where the config keeps them."""
    state = policy_average.policy_view(state)
    c = state.config
    _, _, actor = _nets(c, state.obs_info, state.action_dim, state.subgoal_dim)
    feats = features(state, common.add_batch_dim(obs))  # (1, F): the actor's input and the planner's
    replan = carry.step % c.subgoal_update_interval == 0
    subgoal = _replan_where_due(replan, state, feats[0], key, carry.subgoal)
    fresh = jax.tree.map(lambda x: x[0], actor.initial_carry((1,)))
    lstm = jax.tree.map(lambda a, b: jnp.where(carry.step % c.rnn_horizon == 0, a, b), fresh, carry.lstm)
    x = jnp.concatenate([feats, subgoal[None]], -1)[:, None]  # (1, 1, F + G)
    lstm_b = jax.tree.map(lambda v: v[None], lstm)
    action, lstm_b = actor.apply({"params": state.actor.params["head"]}, x, lstm_b)
    new_carry = PolicyState(subgoal=subgoal, lstm=jax.tree.map(lambda v: v[0], lstm_b), step=carry.step + 1)
    return action[0, 0], new_carry


act = policy_step  # IRIS's policy is recurrent: act(state, obs, carry, key) -> (action, carry)
