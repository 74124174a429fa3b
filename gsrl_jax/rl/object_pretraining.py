"""A learner's observation encoder trained, before the learner starts, to read the objects' state.

Why: behaviour cloning from a few demos teaches a set encoder where the cube is slowly and
poorly. On the cpu preset's Lift data the policy's features placed the cube 3.5 cm off at the
demos' own first steps, and the failed rollouts closed the gripper 2-9 cm from it. A set
encoder trained for exactly that question (regress the object state, a loss with a dense
answer for every observation) placed new placements within 1.4 cm after 750 steps of 384 sets.
Joined to the learner's loss as an auxiliary term (object_targets with IRIS) it did not help:
the learner's own gradients share the encoder's 16 features. Here the two are sequenced: the
encoder learns the object state first, then the learner starts from it, and can keep it frozen.

The target is robosuite's low-dimensional object state, `obs/object`, which every robomimic
file stores (object_targets.DATASET_KEY). It is a training label only: the policy still acts on
its camera modality alone, and rollouts give it no object state.

The head is linear (object_targets.ObjectHead) and reads the encoder's whole output, proprio
included, so the encoder's own features need to hold the object linearly and nothing else.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from flax.training.train_state import TrainState

from gsrl_jax.nets.obs_encoder import ObsEncoderConfig
from gsrl_jax.rl import common
from gsrl_jax.rl import moments as moments_lib
from gsrl_jax.rl import object_targets


@struct.dataclass
class State:
    train: TrainState  # params {"encoder": the ObsEncoder's, "head": the ObjectHead's}
    moments: moments_lib.Moments  # of the object targets, so that every dimension weighs alike
    encoder_config: ObsEncoderConfig = struct.field(pytree_node=False)
    obs_info: common.ObsInfo = struct.field(pytree_node=False)


def init(key: jax.Array, obs_spec, encoder_config: ObsEncoderConfig, target_dim: int,
         learning_rate: float) -> State:
    """An encoder of `encoder_config` over the observations of `obs_spec` (targets left out)
    and a linear head to `target_dim` object dimensions, under Adam at `learning_rate`."""
    if target_dim < 1:
        raise ValueError(f"object pretraining needs a target of >= 1 dimension, got {target_dim}")
    k_enc, k_head = jax.random.split(key)
    obs_info = common.ObsInfo.from_spec(obs_spec)
    encoder = obs_info.encoder(encoder_config)
    enc_params = common.init_encoder(encoder, k_enc, obs_info, None)
    feats = encoder.apply({"params": enc_params}, obs_info.example((1,)))
    head = common.init_head(object_targets.ObjectHead(target_dim), k_head, feats)
    return State(train=common.make_train_state({"encoder": enc_params, "head": head}, learning_rate),
                 moments=moments_lib.init(target_dim), encoder_config=encoder_config, obs_info=obs_info)


def update_step(state: State, obs, target: jax.Array, key: jax.Array):
    """One Adam step on the standardized squared error of the head's reading of `obs` (any
    leading batch dims) against `target` (the same dims, D) -> (state, metrics)."""
    encoder = state.obs_info.encoder(state.encoder_config)
    head = object_targets.ObjectHead(target.shape[-1])
    target = target.astype(jnp.float32)
    moments = moments_lib.update(state.moments, target)

    def loss(params):
        feats = common.encode(encoder, params["encoder"], obs, True, key, None)
        return object_targets.loss(head, params["head"], feats, target, moments)

    value, grads = jax.value_and_grad(loss)(state.train.params)
    return state.replace(train=state.train.apply_gradients(grads=grads), moments=moments), {"loss": value}


update = jax.jit(update_step)


def read_objects(state: State, obs) -> jax.Array:
    """The head's object state for `obs`, in the targets' own units (..., D)."""
    encoder = state.obs_info.encoder(state.encoder_config)
    head = object_targets.ObjectHead(state.moments.mean.shape[0])
    feats = common.encode(encoder, state.train.params["encoder"], obs, False, jax.random.PRNGKey(0), None)
    return moments_lib.unstandardize(state.moments, head.apply({"params": state.train.params["head"]}, feats))


def encoder_params(state: State):
    """The trained encoder's parameters, for a learner to start from."""
    return state.train.params["encoder"]
