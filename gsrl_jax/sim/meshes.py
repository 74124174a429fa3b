"""The visual meshes' own triangles, for RenderConfig(meshes="triangles").

A convex proxy (gsrl_jax.sim.proxies) stands in for a mesh with a hull of a few dozen planes:
its silhouette and its normals are those of the hull, not of the mesh (the Panda's fingers,
hand and links). This module keeps every triangle of every opaque visual mesh the scene draws,
in the mesh geom's frame, grouped into clusters of `cluster_size` spatially close triangles.
A cluster's bounding box takes the place of a polytope in the renderer's tile cull, so a tile
tests only the clusters its rays may meet, and each test is one ray-triangle intersection
(`ray_triangle`). Back faces are culled, as MuJoCo's renderer does (its scene flag
mjRND_CULL_FACE is on by default); the robot's shell meshes have inner walls that only this
keeps out of sight.

The clusters come from splitting the mesh's triangles in two, along the longest side of their
centroids' bounding box, at a multiple of `cluster_size` near the median, until each part
holds at most `cluster_size` triangles (a binary space partition read as its leaves). Padding
triangles are all zeros: their determinant is 0, so they are never hit.

Shading follows MuJoCo's smooth meshes: each triangle corner carries the normal that
mjr_uploadMesh (mujoco src/render/classic/render_context.c) sends to OpenGL, and OpenGL's
fixed-function pipeline lights the corners and interpolates the colour over the triangle
(Gouraud shading, `gsrl_jax.sim.render`). That normal is the mesh's (`mesh_normal` addressed by
`mesh_facenormal`), except on a mesh without texture coordinates, where a corner normal whose
dot product with the face's normal (from its winding) is below 0.8 is replaced by the face's
normal (`render_normals`): the Panda gripper's finger meshes have corners whose normals point
into the finger, and MuJoCo shows those faces lit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gsrl_jax.sim import decimate
from gsrl_jax.sim.textures import uv_texture

_MESH = 7  # mjtGeom mjGEOM_MESH


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """How meshes become triangle clusters."""

    # Triangles per cluster. Smaller clusters cull tighter but cost more pairs (each pair pays
    # its gathers and a scatter into its tile); 64, an 8 x 8 tile's pixel count, is not tuned.
    cluster_size: int = 64
    # Metres a mesh's surface may move when it is decimated (gsrl_jax.sim.decimate) before its
    # triangles are clustered; 0 keeps every triangle. RenderConfig.mesh_error names it per look.
    max_error: float = 0.0

    def __post_init__(self):
        if int(self.cluster_size) < 1:
            raise ValueError(f"MeshConfig.cluster_size must be >= 1, got {self.cluster_size}")
        if not float(self.max_error) >= 0.0:
            raise ValueError(f"MeshConfig.max_error must be >= 0 (metres), got {self.max_error}")


@struct.dataclass
class MeshClusters:
    """N clusters of K triangles, in their geom frames."""

    tri: jax.Array  # (N, K, 3, 3) float32 rows v0, e1 = v1 - v0, e2 = v2 - v0 (zeros: padding)
    normals: jax.Array  # (N, K, 3, 3) float32 unit normals at v0, v1, v2 (MuJoCo's smooth normals)
    geom: jax.Array  # (N,) int32 MuJoCo geom id (its pose gives the cluster's)
    poly: jax.Array  # (N,) int32 index of one of the geom's polytopes in the scene's concatenated groups
    center: jax.Array  # (N, 3) float32 bounding-box centre, geom frame
    half: jax.Array  # (N, 3) float32 bounding-box half-extents, geom axes
    radius: jax.Array  # (N,) float32 bounding-sphere radius about `center`
    replaced: jax.Array  # (Gtot,) bool: polytopes whose geom the triangles draw (left out of the cast)
    uv: jax.Array  # (N, K, 3, 2) float32 texture coordinates at v0, v1, v2 (zeros: the mesh has none)
    uv_density: jax.Array  # (N, K) float32 texture units per metre of surface (0: no coordinates)
    max_error: float = struct.field(pytree_node=False, default=0.0)  # MeshConfig.max_error they were built with

    @property
    def num_triangles(self) -> int:
        return int(self.tri.shape[0] * self.tri.shape[1])


def _clusters(centroids: np.ndarray, k: int) -> list[np.ndarray]:
    """Index sets of at most k triangles each, by recursive splits (module docstring)."""
    out = []
    stack = [np.arange(len(centroids))]
    while stack:
        idx = stack.pop()
        if len(idx) <= k:
            out.append(idx)
            continue
        pts = centroids[idx]
        axis = int(np.argmax(np.ptp(pts, axis=0)))
        order = idx[np.argsort(pts[:, axis], kind="stable")]
        # Left part a multiple of k (at least one cluster, at most all but one): full leaves.
        cut = max(k, min(len(idx) - 1, int(round(len(idx) / 2 / k)) * k))
        stack += [order[cut:], order[:cut]]
    return out


def mesh_triangles(m: mujoco.MjModel, geom: int) -> tuple[np.ndarray, np.ndarray]:
    """(corners (T, 3, 3), corner normals (T, 3, 3)) of a mesh geom, geom frame, float64."""
    if int(m.geom_type[geom]) != _MESH:
        raise ValueError(f"geom {geom} is not a mesh (type {int(m.geom_type[geom])})")
    mesh = int(m.geom_dataid[geom])
    vadr, vnum = int(m.mesh_vertadr[mesh]), int(m.mesh_vertnum[mesh])
    nadr, nnum = int(m.mesh_normaladr[mesh]), int(m.mesh_normalnum[mesh])
    fadr, fnum = int(m.mesh_faceadr[mesh]), int(m.mesh_facenum[mesh])
    verts = np.asarray(m.mesh_vert[vadr : vadr + vnum], np.float64)  # already in the geom frame
    normals = np.asarray(m.mesh_normal[nadr : nadr + nnum], np.float64)
    corners = verts[np.asarray(m.mesh_face[fadr : fadr + fnum], np.int64)]
    corner_n = normals[np.asarray(m.mesh_facenormal[fadr : fadr + fnum], np.int64)]
    corner_n /= np.maximum(np.linalg.norm(corner_n, axis=-1, keepdims=True), 1e-12)
    return corners, corner_n


def mesh_texcoords(m: mujoco.MjModel, geom: int) -> np.ndarray | None:
    """(T, 3, 2) texture coordinates of a mesh geom's triangle corners, as MuJoCo stores them
    (`mesh_texcoord` addressed by `mesh_facetexcoord`); None for a mesh without them."""
    mesh = int(m.geom_dataid[geom])
    tadr = int(m.mesh_texcoordadr[mesh])
    if tadr < 0:
        return None
    fadr, fnum = int(m.mesh_faceadr[mesh]), int(m.mesh_facenum[mesh])
    tnum = int(m.mesh_texcoordnum[mesh])
    coords = np.asarray(m.mesh_texcoord[tadr : tadr + tnum], np.float64)
    return coords[np.asarray(m.mesh_facetexcoord[fadr : fadr + fnum], np.int64)]


# mjr_uploadMesh's test: a corner normal this far from its face's (dot product below) is replaced.
_CORNER_NORMAL_MIN_DOT = 0.8


def render_normals(m: mujoco.MjModel, geom: int, corners: np.ndarray, corner_n: np.ndarray) -> np.ndarray:
    """The corner normals MuJoCo's renderer uses (module docstring): (T, 3, 3) unit vectors."""
    mesh = int(m.geom_dataid[geom])
    if int(m.mesh_texcoordadr[mesh]) >= 0:
        return corner_n
    face = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    face /= np.maximum(np.linalg.norm(face, axis=-1, keepdims=True), 1e-12)
    far = np.sum(corner_n * face[:, None], -1) < _CORNER_NORMAL_MIN_DOT
    return np.where(far[..., None], face[:, None], corner_n)


def build_mesh_clusters(m: mujoco.MjModel, groups, config: MeshConfig = MeshConfig()) -> MeshClusters | None:
    """Triangle clusters of the opaque mesh geoms among the polytopes of `groups`
    (RenderScene.groups, concatenated in order); None when there are none."""
    k = int(config.cluster_size)
    tri, nrm, geom, poly, center, half, radius, uvs, dens = [], [], [], [], [], [], [], [], []
    replaced = []
    first: dict[int, int] = {}
    offset = 0
    for grp in groups:
        ids = [int(g) for g in np.asarray(grp.geom)]
        for i, g in enumerate(ids):
            take = (not grp.transparent) and int(m.geom_type[g]) == _MESH
            replaced.append(take)
            if take and g not in first:
                first[g] = offset + i
        offset += len(ids)
    for g, p in first.items():
        corners, corner_n = mesh_triangles(m, g)
        corner_n = render_normals(m, g, corners, corner_n)
        # Textured where MuJoCo maps a 2D texture by the mesh's coordinates (textures.UV).
        uv = mesh_texcoords(m, g) if uv_texture(m, g) >= 0 else None
        # A textured mesh keeps its triangles: decimation would lose its texture coordinates.
        if config.max_error > 0 and uv is None:
            corners, corner_n = decimated_triangles(corners, corner_n, config.max_error)
        if uv is None:
            uv = np.zeros(corners.shape[:2] + (2,))
        area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
        du, dv = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        uv_area = 0.5 * np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0])
        density = np.sqrt(uv_area / np.maximum(area, 1e-30))
        keep = area > 0
        corners, corner_n, uv, density = corners[keep], corner_n[keep], uv[keep], density[keep]
        if len(corners) == 0:
            continue
        for idx in _clusters(corners.mean(1), k):
            c = corners[idx]
            rows = np.zeros((k, 3, 3))
            rows[: len(idx), 0] = c[:, 0]
            rows[: len(idx), 1] = c[:, 1] - c[:, 0]
            rows[: len(idx), 2] = c[:, 2] - c[:, 0]
            n = np.zeros((k, 3, 3))
            n[: len(idx)] = corner_n[idx]
            tc = np.zeros((k, 3, 2))
            tc[: len(idx)] = uv[idx]
            dn = np.zeros(k)
            dn[: len(idx)] = density[idx]
            uvs.append(tc), dens.append(dn)
            pts = c.reshape(-1, 3)
            lo, hi = pts.min(0), pts.max(0)
            mid = 0.5 * (lo + hi)
            tri.append(rows), nrm.append(n), geom.append(g), poly.append(p), center.append(mid)
            # Widened so float32 rounding cannot let a triangle poke out of its bounds.
            half.append(0.5 * (hi - lo) * (1 + 1e-5) + 1e-6)
            radius.append(np.linalg.norm(pts - mid, axis=1).max() * (1 + 1e-5) + 1e-6)
    if not tri:
        return None
    f32 = lambda a: jnp.asarray(np.asarray(a), jnp.float32)  # noqa: E731
    return MeshClusters(
        tri=f32(np.stack(tri)), normals=f32(np.stack(nrm)), geom=jnp.asarray(geom, jnp.int32),
        poly=jnp.asarray(poly, jnp.int32), center=f32(center), half=f32(half), radius=f32(radius),
        replaced=jnp.asarray(np.asarray(replaced, bool)), uv=f32(np.stack(uvs)), uv_density=f32(np.stack(dens)),
        max_error=float(config.max_error),
    )


def decimated_triangles(corners: np.ndarray, corner_n: np.ndarray, max_error: float):
    """A mesh's (corners, corner normals), both (T, 3, 3), decimated within `max_error` metres
    (gsrl_jax.sim.decimate). A mesh no collapse shortens keeps MuJoCo's own normals; a shortened
    one gets crease-angle normals of its new faces, with the crease at the same 0.8 cosine by
    which MuJoCo's renderer keeps hard edges (`render_normals`)."""
    flat = corners.reshape(-1, 3)
    welded_v, welded_f = decimate.weld(flat, np.arange(len(flat)).reshape(-1, 3))
    verts, kept = decimate.decimate_welded(welded_v, welded_f, max_error)
    # A mesh smaller than the bound collapses to nothing; it keeps its triangles instead.
    if len(kept) >= len(welded_f) or len(kept) == 0:
        return corners, corner_n
    tri = verts[kept]
    return tri, decimate.crease_normals(verts, kept)


def ray_triangle(tri, origin, direction):
    """Möller-Trumbore intersection of rays with front-facing triangles (batched, broadcast).

    tri (..., 3, 3) rows v0, e1, e2; origin, direction (..., 3). Returns (t, hit): the ray
    parameter of the hit (origin + t direction) and whether the ray meets the triangle's front
    (counter-clockwise) side at t > 0. Edges count as inside (u, v >= 0, u + v <= 1), so a ray
    through a shared edge hits one of its triangles at least.
    """
    v0, e1, e2 = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    pvec = jnp.cross(direction, e2)
    det = jnp.sum(e1 * pvec, -1)
    tvec = origin - v0
    qvec = jnp.cross(tvec, e1)
    u = jnp.sum(tvec * pvec, -1)
    v = jnp.sum(direction * qvec, -1)
    t_num = jnp.sum(e2 * qvec, -1)
    hit = (det > 0) & (u >= 0) & (v >= 0) & (u + v <= det) & (t_num > 0)
    return t_num / jnp.where(det > 0, det, 1.0), hit


def barycentric(tri, p):
    """Weights (..., 3) of v0, v1, v2 for points p (..., 3) in the triangles' planes."""
    v0, e1, e2 = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    w = p - v0
    d00, d01, d11 = jnp.sum(e1 * e1, -1), jnp.sum(e1 * e2, -1), jnp.sum(e2 * e2, -1)
    d20, d21 = jnp.sum(w * e1, -1), jnp.sum(w * e2, -1)
    den = d00 * d11 - d01 * d01
    den = jnp.where(den > 0, den, 1.0)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    return jnp.stack([1.0 - b1 - b2, b1, b2], -1)
