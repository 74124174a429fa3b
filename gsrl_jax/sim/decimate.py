"""Error-bounded mesh decimation by quadric edge collapse, for the renderer's triangle meshes.

A camera of 32-128 px cannot show the robot's 4 mm CAD triangles (agentview's pixel is 1-3 cm
on the arm), yet the ray caster pays for every one of them. `decimate` merges the two ends of
an edge into one vertex while the surface moves by at most `max_error` metres, in the sense of
Garland and Heckbert's quadric error metric (SIGGRAPH 1997): each vertex keeps the sum of the
squared-distance quadrics of the original face planes merged into it, so sqrt(v^T Q v) bounds
the largest distance of the new vertex from any of those planes. Open borders get planes through
the border edge and perpendicular to its face, so a border moves by the same bound.

Collapses run in rounds, in the spirit of multiple-choice decimation (Wu and Kobbelt, 2002):
every round scores all edges at once (numpy), then takes the cheapest ones that share no face
with each other (so that they can be applied together), that keep the surface manifold (the
link condition: the ends' common neighbours are exactly the edge's opposite corners) and that
turn no face by more than `max_turn` (no fold-overs). A round removes a large share of the
removable edges; the loop stops when a round finds none.
"""

from __future__ import annotations

import numpy as np

# A face around a collapsed edge may turn by at most this (cosine of the angle) between its old
# and new normal; larger turns are the fold-overs the quadric alone does not see.
_MIN_NORMAL_DOT = 0.5
# Faces thinner than this share of their longest edge squared count as slivers and block a collapse.
_MIN_SHAPE = 1e-4


def weld(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices at the same position merged (meshes repeat them at normal or texture seams), and
    faces with a repeated corner dropped."""
    uniq, inverse = np.unique(np.asarray(verts, np.float64), axis=0, return_inverse=True)
    f = inverse.reshape(-1)[np.asarray(faces, np.int64)]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return uniq, f[keep]


def _face_planes(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 0
    n[ok] /= norm[ok, None]
    d = -np.sum(n * v[f[:, 0]], axis=1)
    return np.concatenate([n, d[:, None]], 1), ok


def _quadrics(v, f):
    """(V, 4, 4) sums of the face planes' quadrics at each vertex, plus border planes."""
    p, ok = _face_planes(v, f)
    k = p[:, :, None] * p[:, None, :] * ok[:, None, None]
    q = np.zeros((len(v), 4, 4))
    for c in range(3):
        np.add.at(q, f[:, c], k)
    # Border edges: those used by one face only.
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    face_of = np.tile(np.arange(len(f)), 3)
    key = np.sort(e, axis=1)
    _, idx, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    border = idx[counts == 1]
    if len(border):
        a, b = v[e[border, 0]], v[e[border, 1]]
        side = np.cross(b - a, p[face_of[border], :3])
        norm = np.linalg.norm(side, axis=1)
        good = norm > 0
        side[good] /= norm[good, None]
        bp = np.concatenate([side, -np.sum(side * a, 1, keepdims=True)], 1)
        kb = bp[:, :, None] * bp[:, None, :] * good[:, None, None]
        np.add.at(q, e[border, 0], kb)
        np.add.at(q, e[border, 1], kb)
    return q


def _edges(f):
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _collapse_costs(v, q, edges):
    """Per edge: the cheapest of the quadric's minimum (where it is well defined and within the
    edge's length of its midpoint), the two ends and the midpoint as the merged vertex, and its
    cost (the quadric's root, metres)."""
    qe = q[edges[:, 0]] + q[edges[:, 1]]
    a, b = v[edges[:, 0]], v[edges[:, 1]]
    mid = 0.5 * (a + b)
    A, rhs = qe[:, :3, :3], -qe[:, :3, 3]
    # A singular (flat or cylindrical neighbourhoods) leaves the minimum a line or a plane: take
    # the midpoint's place then.
    well = np.abs(np.linalg.det(A)) > 1e-12 * np.maximum(np.einsum("eii->e", A), 1e-30) ** 3
    opt = mid.copy()
    if np.any(well):
        opt[well] = np.linalg.solve(A[well], rhs[well][..., None])[..., 0]
    far = np.linalg.norm(opt - mid, axis=1) > np.linalg.norm(b - a, axis=1)
    opt[far] = mid[far]
    cands = np.stack([opt, a, b, mid], 1)  # (E, 4, 3)
    h = np.concatenate([cands, np.ones(cands.shape[:2] + (1,))], -1)
    err = np.einsum("eci,eij,ecj->ec", h, qe, h)
    best = np.argmin(err, axis=1)
    cost = np.sqrt(np.maximum(err[np.arange(len(edges)), best], 0.0))
    return cands[np.arange(len(edges)), best], cost


def _vertex_faces(f, nv):
    """CSR lists of the faces around each vertex."""
    owner = f.reshape(-1)
    order = np.argsort(owner, kind="stable")
    start = np.zeros(nv + 1, np.int64)
    np.add.at(start, owner + 1, 1)
    return np.cumsum(start), order // 3


def _collapse_ok(v, f, around_a, around_b, a, b, target):
    """Link condition and no face turned over or made a sliver, for merging b into a at target."""
    fa, fb = f[around_a], f[around_b]
    shared = np.intersect1d(around_a, around_b)
    ring_a = set(fa.reshape(-1).tolist()) - {a, b}
    ring_b = set(fb.reshape(-1).tolist()) - {a, b}
    opposite = set(f[shared].reshape(-1).tolist()) - {a, b}
    if ring_a & ring_b != opposite:
        return False
    moved = np.setdiff1d(np.union1d(around_a, around_b), shared)
    if len(moved) == 0:
        return True
    tri = f[moved]
    old = v[tri]
    new = old.copy()
    new[(tri == a) | (tri == b)] = target
    n_old = np.cross(old[:, 1] - old[:, 0], old[:, 2] - old[:, 0])
    n_new = np.cross(new[:, 1] - new[:, 0], new[:, 2] - new[:, 0])
    len_old = np.linalg.norm(n_old, axis=1)
    len_new = np.linalg.norm(n_new, axis=1)
    longest = np.max(np.sum((new - np.roll(new, 1, axis=1)) ** 2, axis=2), axis=1)
    if np.any(len_new <= _MIN_SHAPE * longest):
        return False
    return bool(np.all(np.sum(n_old * n_new, 1) >= _MIN_NORMAL_DOT * len_old * len_new))


def decimate(verts: np.ndarray, faces: np.ndarray, max_error: float,
             max_rounds: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V', 3), faces (F', 3)) of the mesh with edges collapsed while no original face
    plane is more than `max_error` metres from the vertices merged from it (module docstring).
    Face winding is kept. max_error <= 0 only welds coincident vertices."""
    return decimate_welded(*weld(verts, faces), max_error, max_rounds)


def decimate_welded(v: np.ndarray, f: np.ndarray, max_error: float,
                    max_rounds: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """`decimate` of a mesh `weld` has already welded (v float64, f int64, no repeated corner)."""
    v = np.array(v, np.float64)  # moved in place below
    if max_error <= 0 or len(f) == 0:
        return v, f
    q = _quadrics(v, f)
    for _ in range(max_rounds):
        edges = _edges(f)
        target, cost = _collapse_costs(v, q, edges)
        cand = np.flatnonzero(cost <= max_error)
        if len(cand) == 0:
            break
        cand = cand[np.argsort(cost[cand], kind="stable")]
        start, face_ids = _vertex_faces(f, len(v))
        locked = np.zeros(len(v), bool)
        merge_into = np.arange(len(v))
        new_pos = {}
        for e in cand:
            a, b = int(edges[e, 0]), int(edges[e, 1])
            if locked[a] or locked[b]:
                continue
            around_a = face_ids[start[a] : start[a + 1]]
            around_b = face_ids[start[b] : start[b + 1]]
            if not _collapse_ok(v, f, around_a, around_b, a, b, target[e]):
                continue
            # Every corner of a face touching either end is locked, so the collapses of one round
            # touch disjoint sets of faces.
            locked[f[around_a]] = True
            locked[f[around_b]] = True
            merge_into[b] = a
            new_pos[a] = target[e]
        if not new_pos:
            break
        idx = np.fromiter(new_pos.keys(), np.int64)
        v[idx] = np.stack(list(new_pos.values()))
        gone = np.flatnonzero(merge_into != np.arange(len(v)))
        q[merge_into[gone]] += q[gone]
        f = merge_into[f]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


# A corner's normal averages the faces around its vertex whose normals are within this cosine
# of its own face's: the rule by which MuJoCo's renderer keeps a mesh's hard edges (a corner
# normal further than that from its face is replaced by the face's, gsrl_jax.sim.meshes).
CREASE_MIN_DOT = 0.8


def crease_normals(verts: np.ndarray, faces: np.ndarray, min_dot: float = CREASE_MIN_DOT) -> np.ndarray:
    """(F, 3, 3) unit corner normals: the area-weighted mean of the normals of the faces around
    the corner's vertex that lie within `min_dot` of the corner's face (smooth across soft
    edges, faceted across hard ones)."""
    v, f = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length: twice the area
    unit = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
    start, face_ids = _vertex_faces(f, len(v))
    out = np.zeros((len(f), 3, 3))
    for c in range(3):
        vert = f[:, c]
        counts = start[vert + 1] - start[vert]
        corner = np.repeat(np.arange(len(f)), counts)
        offs = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        other = face_ids[start[vert][corner] + offs]
        near = np.sum(unit[corner] * unit[other], 1) >= min_dot
        acc = np.zeros((len(f), 3))
        np.add.at(acc, corner[near], cross[other[near]])
        out[:, c] = acc
    norm = np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(norm > 0, out / np.maximum(norm, 1e-300), unit[:, None])
