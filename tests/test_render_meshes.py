"""RenderConfig(meshes="triangles"): the visual meshes' own triangles (gsrl_jax.sim.meshes).

The kernel is checked against a float64 numpy reference written differently (the ray's plane
crossing, then the crossing point's barycentric coordinates); the rendered depth against
MuJoCo's own ray caster (mj_ray, which intersects a mesh's triangles) on Lift's robot.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from gsrl_jax.sim.meshes import MeshConfig, barycentric, build_mesh_clusters, mesh_triangles, ray_triangle
from gsrl_jax.sim.render import RenderConfig, build_render_scene, poses_from_mjdata, render_cameras, renderer_id

SIZE = 32
CAMERAS = ("agentview", "robot0_eye_in_hand")


def _reference(corners, origin, direction):
    """float64: (t, hit, margin) of rays against front faces; margin = distance of the
    barycentric coordinates from an edge (small margins may go either way in float32)."""
    with np.errstate(divide="ignore", invalid="ignore"):  # degenerate (zero-area) triangles
        return _reference_f64(corners, origin, direction)


def _reference_f64(corners, origin, direction):
    v0, v1, v2 = corners[:, 0], corners[:, 1], corners[:, 2]
    n = np.cross(v1 - v0, v2 - v0)
    den = np.sum(n * direction, -1)
    t = np.sum(n * (v0 - origin), -1) / np.where(den == 0, 1.0, den)
    p = origin + t[:, None] * direction
    # Barycentric coordinates from the sub-triangle areas, signed along n.
    nn = np.sum(n * n, -1)
    b0 = np.sum(np.cross(v1 - p, v2 - p) * n, -1) / nn
    b1 = np.sum(np.cross(v2 - p, v0 - p) * n, -1) / nn
    b2 = 1.0 - b0 - b1
    margin = np.min(np.abs(np.stack([b0, b1, b2])), axis=0)
    hit = (den < 0) & (t > 0) & (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
    return t, hit, margin, np.stack([b0, b1, b2], -1)


def test_ray_triangle_matches_float64_reference():
    rng = np.random.default_rng(0)
    n = 20000
    corners = rng.normal(size=(n, 3, 3))
    origin = rng.normal(size=(n, 3)) * 3.0
    # Aim at points near the triangles so that about half the rays hit.
    target = corners.mean(1) + rng.normal(size=(n, 3)) * 0.5
    direction = target - origin
    tri = np.stack([corners[:, 0], corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]], 1)
    t, hit = ray_triangle(jnp.asarray(tri, jnp.float32), jnp.asarray(origin, jnp.float32),
                          jnp.asarray(direction, jnp.float32))
    t, hit = np.asarray(t), np.asarray(hit)
    t_ref, hit_ref, margin, bary_ref = _reference(corners, origin, direction)
    sure = margin > 1e-4
    assert 0.1 < hit_ref.mean() < 0.6  # both outcomes (and back faces, half the rays) are exercised
    np.testing.assert_array_equal(hit[sure], hit_ref[sure])
    both = hit & hit_ref
    np.testing.assert_allclose(t[both], t_ref[both], rtol=1e-4, atol=1e-5)
    p = origin + t_ref[:, None] * direction
    bary = np.asarray(barycentric(jnp.asarray(tri, jnp.float32), jnp.asarray(p, jnp.float32)))
    np.testing.assert_allclose(bary[both], bary_ref[both], atol=2e-3)


def test_clusters_keep_every_triangle_once():
    from gsrl_jax.sim.build import load_model

    m, _ = load_model("lift")
    scene = build_render_scene(m)
    mc = build_mesh_clusters(m, scene.groups, MeshConfig(cluster_size=64))
    tri = np.asarray(mc.tri, np.float64)
    geom = np.asarray(mc.geom)
    for g in np.unique(geom)[:6]:
        corners, _ = mesh_triangles(m, int(g))
        area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
        ours = tri[geom == g].reshape(-1, 3, 3)
        ours = ours[np.abs(ours[:, 1:]).sum((1, 2)) > 0]  # drop the padding
        assert len(ours) == int((area > 0).sum())
        ref = np.concatenate([corners[:, :1], corners[:, 1:] - corners[:, :1]], 1)[area > 0]
        gap, match = cKDTree(ref.reshape(len(ref), -1)).query(ours.reshape(len(ours), -1))
        assert gap.max() < 1e-6 and len(np.unique(match)) == len(ref)  # the same triangles, each once
        # Every triangle lies in its cluster's bounds.
        lo = np.asarray(mc.center - mc.half)[geom == g][:, None, None]
        hi = np.asarray(mc.center + mc.half)[geom == g][:, None, None]
        c = tri[geom == g]
        pts = np.concatenate([c[:, :, :1], c[:, :, :1] + c[:, :, 1:]], 2)
        pad = np.abs(c[:, :, 1:]).sum((2, 3)) == 0
        inside = np.all((pts >= lo - 1e-6) & (pts <= hi + 1e-6), axis=(2, 3)) | pad
        assert inside.all()


@pytest.fixture(scope="module")
def lift_triangles():
    from gsrl_jax.sim.build import load_model
    from gsrl_jax.sim.random_states import random_states

    m, _ = load_model("lift")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    q = random_states(m, d, 1, seed=3)[0]
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    scene = build_render_scene(m, meshes=True)
    fn = jax.jit(lambda p: render_cameras(scene, p, CAMERAS, SIZE, SIZE, RenderConfig(meshes="triangles")))
    rgb, depth, seg = (np.asarray(a) for a in fn(poses_from_mjdata(d)))
    return m, d, scene, rgb, depth, seg


def _nearest_front_hit(m, d, body, eye, vec):
    """float64: distance along the unit ray to the nearest front-facing triangle of `body`'s
    visual meshes (inf: none)."""
    best = np.inf
    for g in range(m.ngeom):
        if int(m.geom_bodyid[g]) != body or int(m.geom_type[g]) != 7 or m.geom_group[g] not in (1, 2):
            continue
        c, _ = mesh_triangles(m, g)
        R, x = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
        t, hit, _, _ = _reference(c, (R.T @ (eye - x))[None], (R.T @ vec)[None])
        if hit.any():
            best = min(best, float(t[hit].min()))
    return best


def test_triangle_depth_matches_float64_and_mj_ray(lift_triangles):
    """Where the port sees a mesh, its depth is the float64 nearest front-facing triangle's along
    the pixel-centre ray; MuJoCo's mj_ray (which does not cull back faces) agrees on most pixels
    and is never farther."""
    from gsrl_jax.sim.render import camera_params

    m, d, scene, _, depth, seg = lift_triangles
    mesh_bodies = set(int(m.geom_bodyid[g]) for g in np.asarray(scene.meshes.geom))
    groups = np.zeros(6, np.uint8)
    groups[1:3] = 1  # robosuite's visual groups (ProxyConfig.geom_groups)
    geomid = np.zeros(1, np.int32)
    ours_all, ref_all, ray_all = [], [], []
    for c, name in enumerate(CAMERAS):
        cam = camera_params(m, d, name, SIZE, SIZE)
        K = np.asarray(cam.K, np.float64)
        w2c = np.asarray(cam.world_to_cam, np.float64)
        eye = -w2c[:3, :3].T @ w2c[:3, 3]
        for i in range(0, SIZE, 3):
            for j in range(0, SIZE, 3):
                body = int(seg[c, i, j])
                if body not in mesh_bodies:
                    continue
                r = np.linalg.solve(K, [j + 0.5, i + 0.5, 1.0])
                r /= r[2]
                vec = w2c[:3, :3].T @ r
                vec /= np.linalg.norm(vec)
                ref = _nearest_front_hit(m, d, body, eye, vec)
                dist = mujoco.mj_ray(m, d, eye, vec, groups, 1, -1, geomid)
                if not np.isfinite(ref) or geomid[0] < 0 or int(m.geom_bodyid[geomid[0]]) != body:
                    continue  # in front of this body's mesh stands a non-mesh geom of it, or another body
                ours_all.append(float(depth[c, i, j]) * np.linalg.norm(r))
                ref_all.append(ref)
                ray_all.append(dist)
    ours, ref, ray = map(np.asarray, (ours_all, ref_all, ray_all))
    assert len(ours) > 40
    np.testing.assert_allclose(ours, ref, rtol=2e-5, atol=2e-5)
    assert np.mean(np.abs(ours - ray) < 1e-4) > 0.9
    assert np.all(ray <= ours + 1e-4)


def test_triangles_change_only_the_mesh_pixels(lift_triangles):
    """Boxes and the floor render as before; the meshes' pixels move to their true outline."""
    m, d, scene, rgb, depth, seg = lift_triangles
    fn = jax.jit(lambda p: render_cameras(scene, p, CAMERAS, SIZE, SIZE, RenderConfig()))
    _, depth0, seg0 = (np.asarray(a) for a in fn(poses_from_mjdata(d)))
    mesh_bodies = np.asarray(sorted(set(int(m.geom_bodyid[g]) for g in np.asarray(scene.meshes.geom))))
    neither = ~np.isin(seg, mesh_bodies) & ~np.isin(seg0, mesh_bodies)
    assert neither.mean() > 0.3
    np.testing.assert_array_equal(seg[neither], seg0[neither])
    np.testing.assert_allclose(depth[neither], depth0[neither], rtol=1e-6)


def test_triangle_config_checks():
    with pytest.raises(ValueError, match="meshes"):
        RenderConfig(meshes="hulls")
    with pytest.raises(ValueError, match="tiles"):
        RenderConfig(meshes="triangles", cull="view")
    with pytest.raises(ValueError, match="cluster_size"):
        MeshConfig(cluster_size=0)
    assert renderer_id(RenderConfig(meshes="triangles"))[0] == 4
    assert renderer_id(RenderConfig(shading="mujoco", meshes="triangles"))[0] == 5
    assert renderer_id(RenderConfig(shading="mujoco", samples=1, meshes="triangles"))[0] == 4


def test_decimated_meshes_keep_the_picture_with_fewer_triangles(lift_triangles):
    """Decimated within 1 mm (gsrl_jax.sim.decimate), the meshes keep their outline: the labels
    agree on nearly every pixel and the depth stays within millimetres, with a fraction of the
    triangles; a scene decimated otherwise than its config says is refused."""
    from gsrl_jax.sim.render import scene_mesh_config, with_mesh_triangles

    m, d, scene, rgb, depth, seg = lift_triangles
    look = RenderConfig(meshes="triangles", mesh_error=1e-3)
    coarse = with_mesh_triangles(scene, m, scene_mesh_config(look))
    assert coarse.meshes.max_error == 1e-3
    assert coarse.meshes.num_triangles < 0.5 * scene.meshes.num_triangles
    fn = jax.jit(lambda p: render_cameras(coarse, p, CAMERAS, SIZE, SIZE, look))
    _, depth1, seg1 = (np.asarray(a) for a in fn(poses_from_mjdata(d)))
    same = seg1 == seg
    assert same.mean() > 0.97
    hit = same & (seg >= 0) & np.isfinite(depth) & (depth < 5)
    assert np.median(np.abs(depth1[hit] - depth[hit])) < 1e-3
    with pytest.raises(ValueError, match="mesh_error"):
        render_cameras(scene, poses_from_mjdata(d), CAMERAS, SIZE, SIZE, look)
    with pytest.raises(ValueError, match="max_error"):
        MeshConfig(max_error=-1.0)



def test_the_tile_size_changes_the_cost_not_the_pixels(lift_triangles):
    """8-pixel tiles (an accelerator's default; 4 on a CPU, RenderConfig.tile_size) cast the
    same rays against the same triangles as the CPU's 4."""
    m, d, scene, rgb, depth, seg = lift_triangles
    assert RenderConfig().tile_size == (4 if jax.default_backend() == "cpu" else 8)
    other = 8 if RenderConfig().tile_size == 4 else 4
    fn = jax.jit(lambda p: render_cameras(scene, p, CAMERAS, SIZE, SIZE, RenderConfig(meshes="triangles", tile=other)))
    rgb4, depth4, seg4 = (np.asarray(a) for a in fn(poses_from_mjdata(d)))
    np.testing.assert_array_equal(seg4, seg)
    np.testing.assert_array_equal(rgb4, rgb)
    np.testing.assert_allclose(depth4, depth, rtol=1e-6)
    with pytest.raises(ValueError, match="tile"):
        RenderConfig(tile=0)
