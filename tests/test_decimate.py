"""Mesh decimation (gsrl_jax.sim.decimate): the error bound, topology, winding and normals."""

import numpy as np
import pytest
import trimesh

from gsrl_jax.sim.decimate import crease_normals, decimate, weld


def _edge_counts(faces):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)[1]


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=5, radius=0.1)  # 20480 faces, 1.6 mm edges
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


@pytest.mark.parametrize("tol", [2e-4, 1e-3])
def test_a_sphere_stays_within_the_bound_closed_and_outward(sphere, tol):
    v, f = sphere
    vd, fd = decimate(v, f, tol)
    assert len(fd) < 0.5 * len(f)  # far fewer triangles
    # Every merged vertex lies within the bound of the sphere's surface (the original planes are
    # the sphere's tangents to within the sagitta of a 1.6 mm edge, 3 microns).
    assert np.abs(np.linalg.norm(vd, axis=1) - 0.1).max() <= tol + 5e-6
    # Closed and manifold: every edge has exactly two faces; Euler characteristic of a sphere.
    assert np.all(_edge_counts(fd) == 2)
    assert len(vd) - len(fd) * 3 // 2 + len(fd) == 2
    # Winding kept: every face still faces outward.
    n = np.cross(vd[fd[:, 1]] - vd[fd[:, 0]], vd[fd[:, 2]] - vd[fd[:, 0]])
    assert np.all(np.sum(n * vd[fd].mean(1), axis=1) > 0)


def test_a_larger_bound_removes_more(sphere):
    v, f = sphere
    counts = [len(decimate(v, f, tol)[1]) for tol in (1e-4, 5e-4, 2e-3)]
    assert counts[0] > counts[1] > counts[2]


def test_a_flat_sheet_keeps_its_border_and_plane():
    # A 20 x 20 grid of unit squares in z = 0.3, open along its border.
    n = 20
    xs, ys = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.3)], 1).astype(np.float64)
    idx = lambda i, j: i * (n + 1) + j  # noqa: E731
    f = []
    for i in range(n):
        for j in range(n):
            f += [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]]
    f = np.asarray(f)
    vd, fd = decimate(v, f, 1e-3)
    assert len(fd) < 0.2 * len(f)
    assert np.allclose(vd[:, 2], 0.3)  # nothing leaves the plane
    area = 0.5 * np.linalg.norm(np.cross(vd[fd[:, 1]] - vd[fd[:, 0]], vd[fd[:, 2]] - vd[fd[:, 0]]), axis=1)
    assert np.isclose(area.sum(), n * n)  # the border does not move: the sheet's area is kept
    assert np.all(np.cross(vd[fd[:, 1]] - vd[fd[:, 0]], vd[fd[:, 2]] - vd[fd[:, 0]])[:, 2] > 0)


def test_zero_bound_only_welds():
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    soup_v = np.asarray(box.vertices)[np.asarray(box.faces)].reshape(-1, 3)  # every corner its own vertex
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    vw, fw = weld(soup_v, soup_f)
    assert len(vw) == 8 and len(fw) == 12
    vd, fd = decimate(soup_v, soup_f, 0.0)
    assert len(vd) == 8 and np.array_equal(np.sort(vd, 0), np.sort(vw, 0)) and len(fd) == 12


def test_crease_normals_are_faceted_on_a_box_and_smooth_on_a_sphere(sphere):
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    cn = crease_normals(v, f)
    face_n = np.asarray(box.face_normals)
    assert np.allclose(cn, face_n[:, None], atol=1e-12)  # 90-degree edges: every corner its face's
    v, f = sphere
    cn = crease_normals(v, f)
    radial = v[f] / np.linalg.norm(v[f], axis=-1, keepdims=True)
    assert np.min(np.sum(cn * radial, -1)) > 0.9999
