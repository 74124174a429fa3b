"""Running feature moments (gsrl_jax.rl.moments) against float64 references."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.rl import moments


def test_first_batches_pool_exactly():
    """While 1/(n+1) >= momentum the statistics are the pooled mean and variance of every
    sample seen (equal batch sizes), as numpy computes them in float64."""
    rng = np.random.default_rng(0)
    batches = [rng.normal(loc=i * 0.3, scale=1.0 + i, size=(16, 5)) * [1, 1e-2, 1e2, 1, 1] for i in range(7)]
    m = moments.init(5)
    update = jax.jit(lambda m, x: moments.update(m, x, momentum=0.01))
    for b in batches:
        m = update(m, jnp.asarray(b, jnp.float32))
    every = np.concatenate(batches)
    np.testing.assert_allclose(m.mean, every.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m.var, every.var(0), rtol=1e-4)
    assert int(m.count) == len(batches)


def test_later_batches_follow_a_moving_distribution():
    """Past 1/momentum batches the weight stays at `momentum`, so the statistics forget the
    old distribution at that rate (an exact EMA, checked step by step in float64)."""
    rng = np.random.default_rng(1)
    m = moments.init(3)
    ref_mean, ref_var = np.zeros(3), np.ones(3)
    for n in range(300):
        x = rng.normal(loc=0.0 if n < 150 else 5.0, size=(8, 3))
        w = max(1.0 / (n + 1), 0.05)
        bm, bv = x.mean(0), x.var(0)
        ref_var = (1 - w) * ref_var + w * bv + w * (1 - w) * (bm - ref_mean) ** 2
        ref_mean = ref_mean + w * (bm - ref_mean)
        m = moments.update(m, jnp.asarray(x, jnp.float32), momentum=0.05)
    np.testing.assert_allclose(m.mean, ref_mean, rtol=1e-4)
    np.testing.assert_allclose(m.var, ref_var, rtol=1e-3)
    assert np.all(np.abs(np.asarray(m.mean) - 5.0) < 0.3)  # the old mean is forgotten


def test_standardize_gives_unit_scale_and_keeps_constant_features_finite():
    x = jnp.stack([jnp.linspace(0.9, 1.1, 64), jnp.full((64,), 3.0)], -1)  # a varying and a constant feature
    m = moments.update(moments.init(2), x)
    z = moments.standardize(m, x)
    assert abs(float(jnp.std(z[:, 0])) - 1.0) < 0.02
    assert np.all(np.asarray(z[:, 1]) == 0.0)
    assert np.all(np.isfinite(np.asarray(z)))


def test_unstandardize_inverts_standardize():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(loc=[1.0, -3.0], scale=[1e-2, 5.0], size=(32, 2)), jnp.float32)
    m = moments.update(moments.init(2), x)
    np.testing.assert_allclose(moments.unstandardize(m, moments.standardize(m, x)), x, rtol=1e-5, atol=1e-6)
