"""Convex hulls with fewer vertices, within a distance of the full hull.

MJX collides two convex meshes by testing every face normal of both against every vertex of
both, and every edge of one against every edge of the other, for every candidate pair at every
substep (`mujoco.mjx._src.collision_convex._sat_gaussmap`), so a pair's cost grows with the
product of the two hulls' sizes. The Panda hand's collision hull has 102 vertices, 200 faces and
300 edges; against Lift's cube and table it is most of the collision step (BENCHMARKS.md, sim).

`reduced_hull` keeps a subset of the hull's vertices, chosen as an incremental hull
construction chooses them (Quickhull's order: always the vertex farthest outside the hull so
far), and stops once no vertex lies more than `max_error` outside. The reduced hull lies inside
the full one (its vertices are the full hull's), so contact starts at most `max_error` later.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls
from scipy.spatial import ConvexHull


def distance_outside(points: np.ndarray, hull_points: np.ndarray) -> np.ndarray:
    """(N,) how far each point lies outside the convex hull of hull_points: the largest signed
    distance to a facet plane (<= 0 inside). For points outside near an edge or corner this is a
    lower bound of the Euclidean distance, and the exact one beyond a facet."""
    eq = ConvexHull(hull_points).equations  # (F, 4) unit normals n and offsets c: n.x + c <= 0 inside
    return (points @ eq[:, :3].T + eq[:, 3]).max(axis=1)


def euclidean_outside(points: np.ndarray, hull_points: np.ndarray) -> np.ndarray:
    """(N,) the Euclidean distance of each point to the convex hull of hull_points (0 inside):
    the nearest convex combination, a non-negative least-squares problem with the weights'
    sum held at 1 by a heavily weighted extra row."""
    pts, hp = np.asarray(points, np.float64), np.asarray(hull_points, np.float64)
    centre = hp.mean(axis=0)
    scale = max(float(np.abs(hp - centre).max()), 1e-12)
    a = np.vstack([((hp - centre) / scale).T, 1e4 * np.ones(len(hp))])
    out = np.zeros(len(pts))
    for i in np.nonzero(distance_outside(pts, hp) > 0.0)[0]:
        target = (pts[i] - centre) / scale
        w, _ = nnls(a, np.append(target, 1e4))
        out[i] = scale * np.linalg.norm(a[:3] @ w - target)
    return out


def reduced_hull(vertices: np.ndarray, max_error: float) -> np.ndarray:
    """Indices into `vertices` (N, 3) of a subset whose hull is within `max_error` (metres) of
    the hull of all of them, in the order they were chosen."""
    v = np.asarray(vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
        raise ValueError(f"reduced_hull needs (N >= 4, 3) vertices, got shape {v.shape}")
    if not max_error >= 0.0:
        raise ValueError(f"max_error must be >= 0, got {max_error}")
    # A first tetrahedron: the two points farthest apart along the longest axis, the point
    # farthest from their line, then the point farthest from their plane.
    axis = int(np.argmax(np.ptp(v, axis=0)))
    a, b = int(np.argmin(v[:, axis])), int(np.argmax(v[:, axis]))
    line = (v[b] - v[a]) / np.linalg.norm(v[b] - v[a])
    off = (v - v[a]) - np.outer((v - v[a]) @ line, line)
    c = int(np.argmax(np.linalg.norm(off, axis=1)))
    normal = np.cross(v[b] - v[a], v[c] - v[a])
    if np.linalg.norm(normal) == 0.0:
        raise ValueError("reduced_hull: the vertices are collinear")
    d = int(np.argmax(np.abs((v - v[a]) @ normal)))
    if abs((v[d] - v[a]) @ normal) <= 1e-12 * np.linalg.norm(normal):
        raise ValueError("reduced_hull: the vertices are coplanar")
    chosen = [a, b, c, d]
    # Rounding: points on the hull's faces read a few 1e-16 of the extent outside (1e-9 here
    # also covers the least-squares distance's own error).
    bound = max_error + 1e-9 * float(np.ptp(v, axis=0).max())
    while True:
        out = distance_outside(v, v[chosen])
        if out.max() <= bound:
            # A point beyond an edge or a corner is farther than its farthest plane.
            out = euclidean_outside(v, v[chosen])
            if out.max() <= bound:
                return np.asarray(chosen)
        out[chosen] = -np.inf
        chosen.append(int(np.argmax(out)))
