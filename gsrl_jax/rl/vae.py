"""Conditional VAE p(x | c), robomimic's VAE (models/vae_nets.py) for actions and subgoals.

Encoder q(z | x, c) and decoder p(x | z, c) are MLPs on concatenated inputs; the prior is N(0, 1)
or, when `gmm_modes > 0`, a learned unconditioned Gaussian mixture with uniform (or learned)
weights. Losses follow robomimic: reconstruction = mean squared error over batch and elements;
KL = analytic KL to N(0, 1) summed over latents and averaged over the batch, or, for the GMM prior,
the one-sample estimate log q(z | x, c) - log p(z) averaged over the batch, with log-variances
clamped to [-8, 30].
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from gsrl_jax.nets.mlp import MLP


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    latent_dim: int = 14  # robomimic bc_config vae.latent_dim (twice the 7-dim action)
    kl_weight: float = 1.0  # robomimic bc_config vae.kl_weight
    encoder_dims: tuple[int, ...] = (300, 400)  # robomimic bc_config vae.encoder_layer_dims
    decoder_dims: tuple[int, ...] = (300, 400)  # robomimic bc_config vae.decoder_layer_dims
    gmm_modes: int = 0  # 0: N(0, 1) prior; robomimic prior.gmm_num_modes = 10 when use_gmm
    gmm_learn_weights: bool = False  # robomimic prior.gmm_learn_weights


def _log_normal(x, mean, var):
    return -0.5 * jnp.sum(jnp.log(2 * math.pi * var) + (x - mean) ** 2 / var, axis=-1)


class ConditionalVAE(nn.Module):
    out_dim: int
    config: VAEConfig
    squash: bool  # tanh on decoded values (actions live in [-1, 1]; subgoal features don't)

    def setup(self):
        c = self.config
        self.encoder_net = MLP(c.encoder_dims, out_dim=2 * c.latent_dim)
        self.decoder_net = MLP(c.decoder_dims, out_dim=self.out_dim)
        if c.gmm_modes > 0:
            self.prior_means = self.param(
                "prior_means", nn.initializers.normal(1.0), (c.gmm_modes, c.latent_dim)
            )
            self.prior_logvars = self.param(
                "prior_logvars", nn.initializers.zeros, (c.gmm_modes, c.latent_dim)
            )
            if c.gmm_learn_weights:
                self.prior_logits = self.param("prior_logits", nn.initializers.zeros, (c.gmm_modes,))

    def _mode_logits(self):
        if self.config.gmm_learn_weights:
            return self.prior_logits
        return jnp.zeros((self.config.gmm_modes,))

    def posterior(self, x, cond):
        out = self.encoder_net(jnp.concatenate([x, cond], axis=-1))
        mean, logvar = jnp.split(out, 2, axis=-1)
        return mean, logvar

    def decode(self, z, cond):
        out = self.decoder_net(jnp.concatenate([z, cond], axis=-1))
        return jnp.tanh(out) if self.squash else out

    def sample_prior(self, key, batch_shape):
        c = self.config
        if c.gmm_modes == 0:
            return jax.random.normal(key, tuple(batch_shape) + (c.latent_dim,))
        mode_key, noise_key = jax.random.split(key)
        modes = jax.random.categorical(mode_key, self._mode_logits(), shape=tuple(batch_shape))
        mean, logvar = self.prior_means[modes], self.prior_logvars[modes]
        noise = jax.random.normal(noise_key, mean.shape)
        return mean + jnp.exp(0.5 * logvar) * noise

    def sample(self, cond, key):
        """One draw x ~ p(x | cond) per row of `cond`."""
        return self.decode(self.sample_prior(key, cond.shape[:-1]), cond)

    def kl(self, mean, logvar, z):
        c = self.config
        if c.gmm_modes == 0:
            return jnp.mean(-0.5 * jnp.sum(1 + logvar - mean**2 - jnp.exp(logvar), axis=-1))
        var = jnp.exp(jnp.clip(logvar, -8.0, 30.0))
        prior_var = jnp.exp(jnp.clip(self.prior_logvars, -8.0, 30.0))
        log_q = _log_normal(z, mean, var)
        log_w = jax.nn.log_softmax(self._mode_logits())
        log_p_modes = _log_normal(z[..., None, :], self.prior_means, prior_var) + log_w
        return jnp.mean(log_q - jax.nn.logsumexp(log_p_modes, axis=-1))

    def __call__(self, x, cond, key):
        """(loss, reconstruction MSE, KL) for targets x given conditions cond."""
        mean, logvar = self.posterior(x, cond)
        z = mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape)
        recon = jnp.mean((self.decode(z, cond) - x) ** 2)
        kl = self.kl(mean, logvar, z)
        return recon + self.config.kl_weight * kl, recon, kl
