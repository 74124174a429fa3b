"""Reduced convex hulls (gsrl_jax.sim.hulls): the distance to a hull against a float64
closest-point-on-triangle reference, the reduction's bound, and the palm meshes of a build."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from gsrl_jax.sim.hulls import distance_outside, euclidean_outside, reduced_hull


def _closest_on_triangle(p, a, b, c):
    """The point of triangle abc nearest to p, by its Voronoi regions (Ericson, Real-Time
    Collision Detection, 5.1.5), in float64."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return a
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return a + d1 / (d1 - d3) * ab
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return a + d2 / (d2 - d6) * ac
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        return b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b)
    denom = 1.0 / (va + vb + vc)
    return a + ab * vb * denom + ac * vc * denom


def _reference_distance(p, hull_points):
    hull = ConvexHull(hull_points)
    if (hull.equations[:, :3] @ p + hull.equations[:, 3]).max() <= 0:
        return 0.0
    return min(np.linalg.norm(p - _closest_on_triangle(p, *hull_points[s])) for s in hull.simplices)


@pytest.fixture(scope="module")
def sphere_points():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(150, 3))
    return 0.05 * v / np.linalg.norm(v, axis=1, keepdims=True)  # a 5 cm sphere's surface


def test_the_distance_to_a_hull_matches_the_closest_point_reference(sphere_points):
    hull_points = sphere_points[:12]
    got = euclidean_outside(sphere_points, hull_points)
    want = np.array([_reference_distance(p, hull_points) for p in sphere_points])
    assert np.abs(got - want).max() < 1e-9
    assert (want > 1e-3).sum() > 50  # most points lie well outside 12 of them
    # The plane distance is a lower bound of it.
    assert (distance_outside(sphere_points, hull_points) <= want + 1e-12).all()


@pytest.mark.parametrize("max_error", [0.5e-3, 2e-3, 5e-3])
def test_every_vertex_lies_within_the_bound_of_the_reduced_hull(sphere_points, max_error):
    keep = reduced_hull(sphere_points, max_error)
    assert len(set(keep.tolist())) == len(keep)
    worst = max(_reference_distance(p, sphere_points[keep]) for p in sphere_points)
    assert worst <= max_error + 1e-12
    assert len(keep) < len(sphere_points)


def test_a_tighter_bound_keeps_more_vertices(sphere_points):
    sizes = [len(reduced_hull(sphere_points, e)) for e in (5e-3, 2e-3, 0.5e-3, 0.0)]
    assert sizes == sorted(sizes) and sizes[0] < sizes[-1]


def test_at_zero_error_a_box_keeps_its_corners_and_drops_the_rest():
    rng = np.random.default_rng(1)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-2, 2) for z in (-0.5, 0.5)], float)
    inside = rng.uniform(-0.5, 0.5, size=(40, 3))
    on_faces = np.column_stack([rng.uniform(-1, 1, 20), np.full(20, 2.0), rng.uniform(-0.5, 0.5, 20)])
    pts = np.vstack([inside, corners, on_faces])
    keep = reduced_hull(pts, 0.0)
    assert sorted(keep.tolist()) == list(range(40, 48))


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="N >= 4"):
        reduced_hull(np.zeros((3, 3)), 1e-3)
    with pytest.raises(ValueError, match="max_error"):
        reduced_hull(np.eye(4, 3), -1.0)
    with pytest.raises(ValueError, match="coplanar"):
        reduced_hull(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 3, 0]], float), 1e-3)


def test_a_build_with_reduced_palms_changes_only_the_palm_meshes():
    import mujoco

    from gsrl_jax.sim import build

    full, _ = build.load_model("lift")
    reduced, meta = build.load_model("lift", palm_hull_error=2e-3)
    before, after = meta["patches"]["palm_hull"]["vertices"]["gripper0_right_hand"]
    assert after < before
    palm = mujoco.mj_name2id(full, mujoco.mjtObj.mjOBJ_GEOM, "gripper0_right_hand_collision")
    assert reduced.mesh_vertnum[reduced.geom_dataid[palm]] == after
    assert (full.nbody, full.ngeom, full.nmesh) == (reduced.nbody, reduced.ngeom, reduced.nmesh)
    np.testing.assert_array_equal(full.body_mass, reduced.body_mass)
    others = [g for g in range(full.ngeom) if g != palm]
    np.testing.assert_array_equal(full.geom_size[others], reduced.geom_size[others])
    # The reduced palm's vertices are the full palm's, in the world frame of the same pose.
    def world(m, g):
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        i = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[i]: m.mesh_vertadr[i] + m.mesh_vertnum[i]]
        return v @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
    vf, vr = world(full, palm), world(reduced, palm)
    nearest = np.min(np.linalg.norm(vr[:, None] - vf[None], axis=-1), axis=1)
    assert nearest.max() < 1e-5
    assert euclidean_outside(vf, vr).max() <= 2e-3 + 1e-5


def test_the_fast_env_config_builds_all_three_levers():
    """EnvConfig.fast(): the env's model runs the pyramidal cone, 4 line-search steps and the
    palm hull within 2 mm, keeps the build's solver iterations, and takes overrides."""
    import mujoco

    from gsrl_jax.sim import build
    from gsrl_jax.sim.env import EnvConfig, make_env

    env = make_env("lift", EnvConfig.fast(horizon=7))
    m = env.mj_model
    assert env.horizon == 7
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert (m.opt.iterations, m.opt.ls_iterations) == (build.SOLVER_ITERATIONS, 4)
    palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "gripper0_right_hand_collision")
    before, after = env.meta["patches"]["palm_hull"]["vertices"]["gripper0_right_hand"]
    assert m.mesh_vertnum[m.geom_dataid[palm]] == after < before
    assert EnvConfig.fast(palm_hull_error=None).palm_hull_error is None


def test_msh_reader_reads_mujocos_binary_mesh_and_refuses_others(tmp_path):
    from gsrl_jax.sim.build import read_mesh_vertices

    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    good = tmp_path / "tet.msh"
    good.write_bytes(np.array([4, 0, 0, 4], np.int32).tobytes() + verts.tobytes() + faces.tobytes())
    np.testing.assert_array_equal(read_mesh_vertices(str(good)), verts.astype(np.float64))
    bad = tmp_path / "bad.msh"
    bad.write_bytes(np.array([4, 0, 0, 4], np.int32).tobytes() + verts.tobytes())  # faces missing
    with pytest.raises(ValueError, match="not a MuJoCo .msh"):
        read_mesh_vertices(str(bad))


def test_a_build_with_reduced_object_hulls_keeps_the_objects_mass_and_place():
    """Can's object hull within 1 mm: fewer vertices, all of them the full hull's in the world at
    the same state, the can's mass, inertia and centre of mass unchanged (as robosuite's mesh gives
    them), and nothing else in the model changed."""
    import mujoco

    from gsrl_jax.sim import build

    full, _ = build.load_model("can")
    reduced, meta = build.load_model("can", object_hull_error=1e-3)
    before, after = meta["patches"]["object_hull"]["vertices"]["Can_can_mesh"]
    assert after < before
    can = mujoco.mj_name2id(full, mujoco.mjtObj.mjOBJ_GEOM, "Can_g0")
    body = full.geom_bodyid[can]
    for name in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_subtreemass"):
        np.testing.assert_allclose(getattr(reduced, name), getattr(full, name), rtol=1e-12, err_msg=name)
    others = [g for g in range(full.ngeom) if g != can]
    np.testing.assert_array_equal(full.geom_size[others], reduced.geom_size[others])
    np.testing.assert_array_equal(full.geom_pos[others], reduced.geom_pos[others])

    def world(m, qpos):
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        mujoco.mj_forward(m, d)
        i = m.geom_dataid[can]
        v = m.mesh_vert[m.mesh_vertadr[i]: m.mesh_vertadr[i] + m.mesh_vertnum[i]]
        return v @ d.geom_xmat[can].reshape(3, 3).T + d.geom_xpos[can], d

    qpos = full.qpos0.copy()
    adr = full.jnt_qposadr[full.body_jntadr[body]]
    qpos[adr : adr + 7] = [0.1, -0.2, 0.9, np.cos(0.3), 0.0, np.sin(0.3), 0.0]  # moved and tipped
    (vf, df), (vr, dr) = world(full, qpos), world(reduced, qpos)
    assert len(vr) == after
    assert np.min(np.linalg.norm(vr[:, None] - vf[None], axis=-1), axis=1).max() < 1e-6
    np.testing.assert_allclose(dr.xipos[body], df.xipos[body], atol=1e-9)
    assert euclidean_outside(vf, vr).max() <= 1e-3 + 1e-6


def test_an_unknown_friction_cone_is_refused_by_name():
    from gsrl_jax.sim import build
    from gsrl_jax.sim.env import EnvConfig, make_env

    assert build.friction_cone("pyramidal") == 0 and build.friction_cone("elliptic") == 1
    with pytest.raises(ValueError, match="EnvConfig.cone .*'elliptic', 'pyramidal'.*got 'conic'"):
        make_env("lift", EnvConfig(cone="conic"))
