"""RasterConfig(antialiased=True): the energy-preserving 2D filter (Mip-Splatting; gsplat's
rasterize_mode="antialiased") against the float64 dense reference of test_splat, central
differences, the energy it is meant to preserve, and degenerate splats."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_splat import (
    BG, GRAD_FIELDS, assert_gradients_match, assert_render_matches_float64, camera_params,
    central_difference_problem, random_scene, reference_render, rel_err,
)

from gsrl_jax.splat import RasterConfig, render
from gsrl_jax.splat.project import project_gaussians
from gsrl_jax.types import Camera, Gaussians


@pytest.fixture(scope="module")
def scene64():
    return random_scene(np.random.default_rng(0), 64), camera_params()


@pytest.mark.parametrize(
    "cfg",
    [
        RasterConfig(antialiased=True),  # the default chunked compositor
        RasterConfig(antialiased=True, compositor="cumsum", selection="top_k"),
        RasterConfig(antialiased=True, compositor="chunked", chunk=8, eps2d=1.0),
    ],
    ids=["chunked", "cumsum-top_k", "chunked8-eps1"],
)
def test_matches_dense_reference_float64(scene64, cfg):
    scene, cam = scene64
    ref = reference_render(scene, cam, BG, eps2d=cfg.eps2d, antialiased=True)
    plain = reference_render(scene, cam, BG, eps2d=cfg.eps2d)
    assert ref[2].max() > 0.5  # the scene still covers part of the image
    assert rel_err(ref[2], plain[2]) > 1e-2  # the filter changes the image measurably
    assert_render_matches_float64(scene, cam, cfg, ref)


# ---------------------------------------------------------------- gradients (float64)

@pytest.fixture(scope="module")
def fd_problem_aa():
    """test_splat's finite-difference problem with the filter on (its own seed)."""
    return central_difference_problem(
        2, RasterConfig(compositor="cumsum", capacity=64, antialiased=True), GRAD_FIELDS + ("translation",))


@pytest.mark.parametrize("compositor", ["cumsum", "chunked"])
def test_gradients_match_central_differences(fd_problem_aa, compositor):
    assert_gradients_match(fd_problem_aa, RasterConfig(compositor=compositor, capacity=64, chunk=8,
                                                       antialiased=True))


# ---------------------------------------------------------------- energy

EPS2D = (0.1, 0.3, 1.0)
SIZE, FOCAL = 32, 40.0
# Screen std of the test splat in pixels (about 0.8 x 0.6): small enough that the dilation
# dominates its footprint, wide enough that summing pixel centres integrates it (the sampling
# error of a Gaussian of std s on the unit grid is about exp(-2 pi^2 s^2) < 1e-4).
STD_PX = (0.8, 0.6)


def one_small_splat(opacity=0.8) -> tuple[Gaussians, Camera]:
    z = 2.0
    s = [v * z / FOCAL for v in STD_PX] + [0.01]
    g = Gaussians(
        means=jnp.array([[0.013, -0.007, z]]), quats=jnp.array([[1.0, 0.0, 0.0, 0.0]]),
        scales=jnp.array([s]), colors=jnp.array([[0.5, 0.5, 0.5]]), opacities=jnp.array([[opacity]]),
    )
    k = jnp.array([[FOCAL, 0.0, SIZE / 2], [0.0, FOCAL, SIZE / 2], [0.0, 0.0, 1.0]])
    return g, Camera(K=k, world_to_cam=jnp.eye(4), height=SIZE, width=SIZE)


@pytest.fixture(scope="module")
def energies():
    """Sum over pixels of alpha for one small splat, per (antialiased, eps2d)."""
    g, cam = one_small_splat()
    cfgs = [RasterConfig(compositor="cumsum", eps2d=e, antialiased=aa) for aa in (False, True)
            for e in EPS2D]
    fn = jax.jit(lambda g, cam: [jnp.sum(render(g, cam, jnp.zeros(3), c).alpha) for c in cfgs])
    values = np.asarray(fn(g, cam)).reshape(2, len(EPS2D))
    return {False: values[0], True: values[1]}


def test_antialiased_energy_is_invariant_to_eps2d(energies):
    e = energies[True]
    # A Gaussian's integral is o 2 pi sqrt(det S); only its tail below alpha 1/255 is lost.
    analytic = 0.8 * 2 * np.pi * STD_PX[0] * STD_PX[1]
    assert np.all(np.abs(e / analytic - 1.0) < 0.03), (e, analytic)
    assert e.max() / e.min() - 1.0 < 0.02, e


def test_plain_dilation_adds_energy(energies):
    e = energies[False]
    assert np.all(np.diff(e) > 0), e
    # ~ sqrt(det(S + eps I)): 1.49 / 0.58 from eps2d 0.1 to 1.0
    assert e[-1] / e[0] > 2.0, e
    np.testing.assert_allclose(energies[True][0] / e[0], np.sqrt(0.64 * 0.36 / (0.74 * 0.46)),
                               rtol=0.02)


# ---------------------------------------------------------------- degenerate splats


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_zero_area_splats_are_culled_with_finite_gradients(dtype):
    """det S = 0 (a point, zero scales) gets factor 0 and is culled; a needle (two zero
    scales) has det S at rounding level, so its factor is ~0 and it is culled too; gradients of
    every field stay finite."""
    with jax.enable_x64(dtype == jnp.float64):
        g, cam = one_small_splat()
        g = Gaussians(
            means=jnp.concatenate([g.means, g.means + 0.02, g.means - 0.02]).astype(dtype),
            quats=jnp.asarray([[1.0, 0, 0, 0], [1.0, 0, 0, 0], [0.9, 0.3, -0.2, 0.1]], dtype),
            scales=jnp.asarray([g.scales[0], [0.0, 0.0, 0.0], [0.05, 0.0, 0.0]], dtype),
            colors=jnp.full((3, 3), 0.5, dtype),
            opacities=jnp.full((3, 1), 0.9, dtype),
        )
        cam = Camera(K=cam.K.astype(dtype), world_to_cam=cam.world_to_cam.astype(dtype),
                     height=cam.height, width=cam.width)
        cfg = RasterConfig(antialiased=True, capacity=8)
        proj = jax.jit(project_gaussians, static_argnums=2)(g, cam, cfg)
        assert bool(proj.valid[0]) and not bool(proj.valid[1]) and not bool(proj.valid[2])
        assert float(proj.opacity[1]) == 0.0

        def loss(g):
            out = render(g, cam, jnp.asarray(BG, dtype), cfg)
            return jnp.sum(out.rgb) + jnp.sum(out.alpha) + jnp.sum(out.depth)

        grads = jax.jit(jax.grad(loss))(g)
        for field in GRAD_FIELDS:
            assert np.all(np.isfinite(np.asarray(getattr(grads, field)))), field
        assert np.abs(np.asarray(grads.means[0])).sum() > 0  # the normal splat still learns
