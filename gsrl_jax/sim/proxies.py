"""Render proxies: every visible geom of an MjModel as a convex polytope (a set of half-spaces).

Built once, on the host, from the model's static geometry. The renderer (`gsrl_jax.sim.render`)
casts camera rays against these polytopes: a ray enters a convex polytope at the largest entry
distance over its planes and leaves at the smallest exit distance, so one kernel covers boxes,
planes, prisms and hulls alike, with a cost of a few multiply-adds per pixel and plane.

Approximations (chosen so that depth stays within millimetres at robomimic's 84x84):
- box and plane geoms are exact (a plane geom is a 1 mm thick slab under its surface);
- cylinders are prisms whose faces are tangent to the true cylinder (`cylinder_sides`);
- spheres, capsules, ellipsoids and meshes become the convex hull of surface points / mesh
  vertices, simplified to at most `max_planes` planes by greedily keeping the hull vertices that
  stick out farthest (an inner approximation whose error shrinks as `max_planes` grows);
- a geom rigidly attached to a camera and seen by it from within `closeup_range` (the gripper
  hand under an eye-in-hand camera, a few centimetres away and at grazing angles, where 1 mm of
  hull error is a pixel row) gets up to `closeup_max_planes` planes;
- a strongly concave mesh (the area-weighted mean gap between its hull and its surface exceeds
  `concavity_tolerance`: robosuite's robot pedestal, not the arm links) is cut through the middle
  of the worst piece's longest side, into at most `max_pieces` pieces, each its own hull;
- a geom whose polytope lies inside another polytope of the same body (within
  `contain_tolerance`) can never be seen in front of it and is dropped;
- materials give one colour per geom: rgba times the mean of its RGB texture, no texture maps;
- geoms with alpha < 1 are blended over the nearest opaque hit (one layer), as in robosuite they
  are absent from depth but present in segmentation.

Polytopes are grouped by plane count (boxes 6, prisms `cylinder_sides + 2`, hulls padded to
`max_planes`, close-up hulls to `closeup_max_planes`) so that padded work stays small.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from scipy.spatial import ConvexHull, QhullError

# mjtGeom values (mujoco/include/mujoco/mjmodel.h).
_PLANE, _HFIELD, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = 0, 1, 2, 3, 4, 5, 6, 7
# mjtTextureRole mjTEXROLE_RGB (mjmodel.h): the colour texture slot of mat_texid.
_TEXROLE_RGB = 1
# MuJoCo uses the material colour only when the geom's rgba is left at its default (mjmodel.h
# documents geom_rgba's default 0.5 0.5 0.5 1; engine_vis_visualize.c tests for it).
_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
# Half-space used to pad a polytope to its group's plane count: 0 . x <= 1 always holds.
_PAD_PLANE = np.array([0.0, 0.0, 0.0, 1.0], np.float32)


@dataclasses.dataclass(frozen=True)
class ProxyConfig:
    """How geoms become polytopes."""

    geom_groups: tuple[int, ...] = (1, 2)  # robosuite renders groups 1 and 2 (base.py sets geomgroup[0]=0, MjvOption shows 0-2)
    max_planes: int = 48  # cap on a hull's planes (a few dozen per robot link keeps every link within ~2 mm)
    # Measured on TwoArmTransport's eye-in-hand cameras: the hand hull needs 130-160 planes
    # (~1 mm greedy error) before its silhouette edge lands on robosuite's pixel row.
    closeup_max_planes: int = 192
    closeup_range: float = 0.15  # metres from a rigidly attached camera within which a geom is close-up
    cylinder_sides: int = 24  # tangent prism: corners stick out r (1/cos(pi/24) - 1) = 0.9% of r
    sphere_points: int = 162  # surface samples for sphere / capsule / ellipsoid hulls
    min_extent: float = 1.5e-3  # geoms smaller than this (metres) are below a pixel at 84x84: dropped
    concavity_tolerance: float = 0.012  # mean gap (m) between a mesh's hull and its surface that triggers a cut
    max_pieces: int = 16  # convex pieces per mesh at most (the pedestal: 8 -> 16 pieces cut its overhang seen from Transport's hand cameras by ~15%)
    contain_tolerance: float = 2e-3  # metres a geom may stick out of a same-body polytope and still be dropped
    plane_slab: float = 1e-3  # thickness (metres) of the slab standing in for a plane geom
    infinite_plane_half: float = 50.0  # half-size used for a plane geom with size 0 (infinite)


@struct.dataclass
class PolytopeGroup:
    """G polytopes with F planes each, in their geom frames: inside is n . x <= d."""

    planes: jax.Array  # (G, F, 4) float32 rows (nx, ny, nz, d), unit normals
    geom: jax.Array  # (G,) int32 model geom id (poses come from data.geom_xpos / geom_xmat)
    body: jax.Array  # (G,) int32 body id, the segmentation label
    rgb: jax.Array  # (G, 3) float32 base colour in [0, 1]
    center: jax.Array  # (G, 3) float32 bounding-sphere centre in the geom frame (the points' box centre)
    radius: jax.Array  # (G,) float32 bounding-sphere radius about `center`
    half: jax.Array  # (G, 3) float32 half-extents of the bounding box about `center`, geom axes
    alpha: jax.Array  # (G,) float32 opacity, geom rgba[3]
    # MuJoCo's OpenGL renderer leaves geoms with alpha < 1 out of the depth buffer (robosuite's
    # depth sees through TwoArmTransport's bin walls and lid) but draws them in segmentation.
    transparent: bool = struct.field(pytree_node=False)
    # Opaque mesh geoms the proxies leave out (hidden inside a same-body hull, or below
    # min_extent) but whose own triangles may show (RenderConfig(meshes="triangles")): the
    # polytope cast skips this group; it carries their materials, labels and bounds.
    mesh_only: bool = struct.field(pytree_node=False, default=False)


@struct.dataclass
class RenderScene:
    """Static render geometry of one model (see `build_render_scene`)."""

    groups: tuple[PolytopeGroup, ...]
    cam_fovy: jax.Array  # (ncam,) degrees, MuJoCo's cam_fovy
    background_depth: float = struct.field(pytree_node=False)  # depth (m) of pixels that hit nothing
    near_depth: float = struct.field(pytree_node=False)  # near clip (m): nothing closer is drawn
    camera_names: tuple[str, ...] = struct.field(pytree_node=False)
    ngeom: int = struct.field(pytree_node=False)
    # Materials, normal models and lights for RenderConfig(shading="mujoco"), built on request by
    # gsrl_jax.sim.render.build_render_scene (gsrl_jax.sim.shading.build_shade_model); None here.
    shade: object = None
    # The visual meshes' triangles for RenderConfig(meshes="triangles") (gsrl_jax.sim.meshes),
    # built on request by gsrl_jax.sim.render.build_render_scene(..., meshes=True); None here.
    meshes: object = None

    @property
    def num_polytopes(self) -> int:
        return sum(int(g.geom.shape[0]) for g in self.groups)

    @property
    def num_planes(self) -> int:
        return sum(int(g.planes.shape[0] * g.planes.shape[1]) for g in self.groups)


def _box_planes(half: np.ndarray) -> np.ndarray:
    eye = np.eye(3)
    normals = np.concatenate([eye, -eye])
    return np.concatenate([normals, np.concatenate([half, half])[:, None]], axis=1)


def _prism_planes(radius: float, half_height: float, sides: int) -> np.ndarray:
    theta = 2.0 * np.pi * np.arange(sides) / sides
    side = np.stack([np.cos(theta), np.sin(theta), np.zeros(sides), np.full(sides, radius)], axis=1)
    caps = np.array([[0.0, 0.0, 1.0, half_height], [0.0, 0.0, -1.0, half_height]])
    return np.concatenate([side, caps])


def _sphere_points(n: int) -> np.ndarray:
    """n nearly uniform unit vectors (Fibonacci sphere), poles included."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    z = np.concatenate([[1.0], z, [-1.0]])
    r = np.sqrt(np.clip(1.0 - z**2, 0.0, None))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * np.arange(n + 2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _hull_planes(points: np.ndarray) -> np.ndarray:
    """Unique face planes (n, d) of the convex hull of `points`; coplanar triangles merged."""
    hull = ConvexHull(points)
    eq = hull.equations  # rows (n, offset) with n . x + offset <= 0 inside
    planes = np.concatenate([eq[:, :3], -eq[:, 3:]], axis=1)
    scale = max(float(np.abs(points).max()), 1e-6)
    key = np.round(np.concatenate([planes[:, :3], planes[:, 3:] / scale], axis=1) * 1e4)
    _, keep = np.unique(key, axis=0, return_index=True)
    return planes[np.sort(keep)]


def _seed_tetrahedron(verts: np.ndarray) -> list[int]:
    """Indices of 4 well-spread points of a full-dimensional set (qhull accepted it)."""
    i0 = int(np.argmax(np.linalg.norm(verts - verts.mean(0), axis=1)))
    i1 = int(np.argmax(np.linalg.norm(verts - verts[i0], axis=1)))
    rel = verts - verts[i0]
    axis = rel[i1] / np.linalg.norm(rel[i1])
    i2 = int(np.argmax(np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)))
    normal = np.cross(axis, rel[i2])
    i3 = int(np.argmax(np.abs(rel @ normal)))
    return [i0, i1, i2, i3]


def simplified_hull_planes(points: np.ndarray, max_planes: int) -> tuple[np.ndarray, np.ndarray]:
    """(hull planes of `points`, at most `max_planes` of them, the full hull's vertices).

    Too many planes: grow a hull of a subset of the hull's vertices greedily, each time adding
    the vertex farthest outside the current one, until the next vertex would exceed
    `max_planes`. The result lies inside the full hull (an inner approximation) and, unlike a
    uniform subset, spends its planes where the error is largest.
    """
    points = np.asarray(points, np.float64)
    try:
        hull = ConvexHull(points)
    except QhullError:  # flat or degenerate point set: thicken it slightly
        jitter = np.random.default_rng(0).normal(scale=1e-5, size=points.shape)
        points = points + jitter
        hull = ConvexHull(points)
    verts = points[hull.vertices]
    planes = _hull_planes(verts)
    if len(planes) <= max_planes:
        return planes, verts
    chosen = _seed_tetrahedron(verts)
    best = _hull_planes(verts[chosen])
    # Merged near-coplanar faces leave chosen vertices a hair outside: ignore that much.
    tol = 1e-7 * float(np.ptp(verts, axis=0).max())
    taken = np.zeros(len(verts), bool)
    taken[chosen] = True
    while True:
        gap = np.max(verts @ best[:, :3].T - best[:, 3], axis=1)
        gap[taken] = -np.inf
        nxt = int(np.argmax(gap))
        if gap[nxt] <= tol:
            break
        grown = _hull_planes(verts[chosen + [nxt]])
        if len(grown) > max_planes:
            break
        chosen.append(nxt)
        taken[nxt] = True
        best = grown
    return best, verts


def _material_rgb(m: mujoco.MjModel, geom: int) -> np.ndarray:
    rgba = np.asarray(m.geom_rgba[geom], np.float32)
    mat = int(m.geom_matid[geom])
    if mat < 0 or not np.allclose(rgba, _DEFAULT_GEOM_RGBA):
        return rgba[:3].copy()
    rgb = np.asarray(m.mat_rgba[mat, :3], np.float32).copy()
    tex = int(np.asarray(m.mat_texid).reshape(m.nmat, -1)[mat, _TEXROLE_RGB])
    if tex >= 0:
        nch = int(m.tex_nchannel[tex])
        n = int(m.tex_width[tex] * m.tex_height[tex])
        adr = int(m.tex_adr[tex])
        data = np.asarray(m.tex_data[adr : adr + n * nch]).reshape(n, nch).astype(np.float32) / 255.0
        if nch >= 3:
            rgb = rgb * data[:, :3].mean(0)
    return rgb


def _surface_samples(verts: np.ndarray, faces: np.ndarray, n: int, rng) -> np.ndarray:
    tri = verts[faces]  # (T, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if area.sum() <= 0:
        return verts
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    a, b = rng.random((2, n, 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tri[pick]
    return np.concatenate([verts, t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])])


def _hull_bulge(verts: np.ndarray, faces: np.ndarray, tree) -> float:
    """Area-weighted mean distance (m) from the hull of these faces to the sampled mesh surface.

    A mean, not a max: visual meshes are often open shells, and one hull facet spanning an
    opening that another geom covers should not force cuts.
    """
    pts = verts[np.unique(faces)]
    try:
        hull = ConvexHull(pts)
    except QhullError:
        return 0.0
    tri = pts[hull.simplices]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    gap = tree.query(tri.mean(1))[0]
    return float((gap * area).sum() / max(area.sum(), 1e-12))


def convex_pieces(verts: np.ndarray, faces: np.ndarray, cfg: ProxyConfig) -> list[np.ndarray]:
    """Split a mesh's faces into at most cfg.max_pieces groups whose hulls fit the surface."""
    from scipy.spatial import cKDTree

    if len(faces) == 0:
        return [np.arange(len(verts))[:, None]]
    if cfg.max_pieces <= 1 or np.ptp(verts, axis=0).max() < 4 * cfg.concavity_tolerance:
        return [faces]  # too small for a mean gap of concavity_tolerance to matter
    tree = cKDTree(_surface_samples(verts, faces, 5000, np.random.default_rng(0)))
    pieces = [(faces, _hull_bulge(verts, faces, tree))]
    while len(pieces) < cfg.max_pieces:
        worst = max(range(len(pieces)), key=lambda i: pieces[i][1])
        piece, bulge = pieces[worst]
        if bulge <= cfg.concavity_tolerance or len(piece) < 8:
            break
        centroid = verts[piece].mean(1)
        corners = verts[piece].reshape(-1, 3)
        lo, hi = corners.min(0), corners.max(0)
        axis = int(np.argmax(hi - lo))
        below = centroid[:, axis] <= 0.5 * (lo[axis] + hi[axis])
        if below.all() or not below.any():
            below = centroid[:, axis] <= np.median(centroid[:, axis])
        if below.all() or not below.any():
            break
        parts = [piece[below], piece[~below]]
        pieces[worst : worst + 1] = [(p, _hull_bulge(verts, p, tree)) for p in parts]
    return [p for p, _ in pieces]


def _geom_planes(m: mujoco.MjModel, geom: int, cfg: ProxyConfig) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """Convex pieces [(planes (F, 4), points on the surface (N, 3))] in the geom frame, or None."""
    gtype = int(m.geom_type[geom])
    size = np.asarray(m.geom_size[geom], np.float64)
    if gtype == _BOX:
        planes = _box_planes(size)
        corners = np.array(np.meshgrid(*[[-1, 1]] * 3, indexing="ij")).reshape(3, -1).T * size
        return [(planes, corners)]
    if gtype == _PLANE:
        hx = size[0] if size[0] > 0 else cfg.infinite_plane_half
        hy = size[1] if size[1] > 0 else cfg.infinite_plane_half
        planes = _box_planes(np.array([hx, hy, 0.0]))
        planes[5, 3] = cfg.plane_slab  # the slab spans z in [-plane_slab, 0]: the surface is z = 0
        corners = np.array(np.meshgrid([-hx, hx], [-hy, hy], [-cfg.plane_slab, 0.0], indexing="ij")).reshape(3, -1).T
        return [(planes, corners)]
    if gtype == _CYLINDER:
        planes = _prism_planes(size[0], size[1], cfg.cylinder_sides)
        r = size[0] / np.cos(np.pi / cfg.cylinder_sides)
        theta = 2 * np.pi * (np.arange(cfg.cylinder_sides) + 0.5) / cfg.cylinder_sides
        ring = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
        pts = np.concatenate([np.c_[ring, np.full(len(ring), z)] for z in (-size[1], size[1])])
        return [(planes, pts)]
    if gtype in (_SPHERE, _ELLIPSOID, _CAPSULE):
        unit = _sphere_points(cfg.sphere_points)
        if gtype == _SPHERE:
            pts = unit * size[0]
        elif gtype == _ELLIPSOID:
            pts = unit * size[:3]
        else:  # capsule: hemispheres of radius size[0] at z = +-size[1]
            pts = unit * size[0] + np.sign(unit[:, 2:3] + 1e-12) * np.array([0.0, 0.0, size[1]])
            pts = np.concatenate([pts, unit * size[0] + [0, 0, size[1]], unit * size[0] - [0, 0, size[1]]])
        return [simplified_hull_planes(pts, cfg.max_planes)]
    if gtype == _MESH:
        mesh = int(m.geom_dataid[geom])
        adr, num = int(m.mesh_vertadr[mesh]), int(m.mesh_vertnum[mesh])
        verts = np.asarray(m.mesh_vert[adr : adr + num], np.float64)  # already in the geom frame
        fadr, fnum = int(m.mesh_faceadr[mesh]), int(m.mesh_facenum[mesh])
        faces = np.asarray(m.mesh_face[fadr : fadr + fnum], np.int64)  # indices into this mesh's verts
        return [simplified_hull_planes(verts[np.unique(f)], cfg.max_planes) for f in convex_pieces(verts, faces, cfg)]
    if gtype == _HFIELD:
        raise ValueError(f"geom {geom} is a height field, which the renderer does not support")
    return None


def _contained(points: np.ndarray, planes: np.ndarray, tol: float) -> bool:
    return bool(np.all(points @ planes[:, :3].T - planes[:, 3] <= tol))


def build_render_scene(mj_model: mujoco.MjModel, config: ProxyConfig = ProxyConfig(),
                       mesh_only_group: bool = False) -> RenderScene:
    """Render proxies of every geom robosuite's renderer would draw (by group, alpha > 0).

    mesh_only_group: also a last group (`PolytopeGroup.mesh_only`) of the opaque mesh geoms left
    out, for the triangle renderer; the polytope cast ignores it."""
    m = mj_model
    if not isinstance(m, mujoco.MjModel):
        raise TypeError(f"build_render_scene expects a mujoco.MjModel, got {type(m).__name__}")
    closeup = _closeup_test(m, config)
    fine = dataclasses.replace(config, max_planes=max(config.max_planes, config.closeup_max_planes))
    candidates = []  # (geom, body, planes, surface points in the geom frame)
    drawn = []  # every geom robosuite draws
    for g in range(m.ngeom):
        if int(m.geom_group[g]) not in config.geom_groups or float(m.geom_rgba[g, 3]) <= 0.0:
            continue
        drawn.append(g)
        out = _geom_planes(m, g, config)
        if out and closeup(g, np.concatenate([pts for _, pts in out])):
            out = _geom_planes(m, g, fine)
        for planes, pts in out or ():
            if np.ptp(pts, axis=0).max() >= config.min_extent:
                candidates.append((g, int(m.geom_bodyid[g]), planes, pts))

    # Geoms of one body share a rigid frame: drop those hidden inside a same-body polytope.
    def to_body(g, pts):
        return pts @ _quat_to_mat(m.geom_quat[g]).T + m.geom_pos[g]

    def planes_in_body(g, planes):
        rot = _quat_to_mat(m.geom_quat[g])
        n = planes[:, :3] @ rot.T
        return np.concatenate([n, (planes[:, 3] + n @ m.geom_pos[g])[:, None]], axis=1)

    kept = []
    for i, (g, b, planes, pts) in enumerate(candidates):
        pts_b = to_body(g, pts)
        hidden = False
        for j, (g2, b2, planes2, pts2) in enumerate(candidates):
            if j == i or b2 != b:
                continue
            if _contained(pts_b, planes_in_body(g2, planes2), config.contain_tolerance):
                # Break ties between mutually containing (duplicate) geoms by keeping the first.
                mutual = _contained(to_body(g2, pts2), planes_in_body(g, planes), config.contain_tolerance)
                if not mutual or j < i:
                    hidden = True
                    break
        if not hidden:
            kept.append((g, b, planes, pts))

    by_count: dict[tuple, list] = {}
    if mesh_only_group:
        have = {g for g, *_ in kept}
        for g in drawn:
            if g in have or int(m.geom_type[g]) != _MESH or float(m.geom_rgba[g, 3]) < 1.0:
                continue
            planes, pts = _geom_planes(m, g, dataclasses.replace(config, max_pieces=1))[0]
            by_count.setdefault((False, config.max_planes, True), []).append((g, int(m.geom_bodyid[g]), planes, pts))
    for g, b, planes, pts in kept:
        if len(planes) <= 6:
            f = 6
        elif len(planes) == config.cylinder_sides + 2:
            f = len(planes)
        else:
            f = config.max_planes if len(planes) <= config.max_planes else fine.max_planes
        transparent = float(m.geom_rgba[g, 3]) < 1.0
        by_count.setdefault((transparent, f, False), []).append((g, b, planes, pts))
    groups = []
    for transparent, f, mesh_only in sorted(by_count, key=lambda key: (key[2], key[0], key[1])):
        items = by_count[(transparent, f, mesh_only)]
        padded = np.stack([np.concatenate([p, np.tile(_PAD_PLANE, (f - len(p), 1))]) for _, _, p, _ in items])
        groups.append(
            PolytopeGroup(
                planes=jnp.asarray(padded, jnp.float32),
                geom=jnp.asarray([g for g, *_ in items], jnp.int32),
                body=jnp.asarray([b for _, b, *_ in items], jnp.int32),
                rgb=jnp.asarray(np.stack([_material_rgb(m, g) for g, *_ in items]), jnp.float32),
                center=jnp.asarray(np.stack([_box_center(pts) for *_, pts in items]), jnp.float32),
                # float32 rounding of centre and planes must not let a polytope poke out of its sphere
                radius=jnp.asarray([np.linalg.norm(pts - _box_center(pts), axis=1).max() * (1 + 1e-5) + 1e-6
                                    for *_, pts in items], jnp.float32),
                half=jnp.asarray(np.stack([0.5 * np.ptp(pts, axis=0) * (1 + 1e-5) + 1e-6 for *_, pts in items]),
                                 jnp.float32),
                alpha=jnp.asarray([float(m.geom_rgba[g, 3]) for g, *_ in items], jnp.float32),
                transparent=transparent,
                mesh_only=mesh_only,
            )
        )
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, c) or "" for c in range(m.ncam))
    # MuJoCo's far clip is zfar * extent (mjvisual.map docs); robosuite reports it for empty pixels.
    far = float(m.vis.map.zfar * m.stat.extent)
    near = float(m.vis.map.znear * m.stat.extent)
    return RenderScene(
        groups=tuple(groups),
        cam_fovy=jnp.asarray(m.cam_fovy, jnp.float32),
        background_depth=far,
        near_depth=near,
        camera_names=names,
        ngeom=int(m.ngeom),
    )


def _closeup_test(m: mujoco.MjModel, cfg: ProxyConfig):
    """closeup(geom, points in the geom frame) -> bool: a rigidly attached fixed camera sees a
    point of the geom within cfg.closeup_range.

    Bodies with the same `body_weldid` move as one, so their relative poses at qpos0 hold in
    every state. The view cone is that of a square image (half-diagonal angle) plus 5 degrees.
    """
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    cams = [c for c in range(m.ncam) if int(m.cam_mode[c]) == int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED)]
    weld = np.asarray(m.body_weldid)

    def closeup(g: int, pts: np.ndarray) -> bool:
        body = int(m.geom_bodyid[g])
        world = pts @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        for c in cams:
            if weld[int(m.cam_bodyid[c])] != weld[body]:
                continue
            rel = world - d.cam_xpos[c]
            dist = np.linalg.norm(rel, axis=1)
            forward = -d.cam_xmat[c].reshape(3, 3)[:, 2]  # MuJoCo cameras look down their -z
            half = np.arctan(np.sqrt(2.0) * np.tan(np.deg2rad(m.cam_fovy[c]) / 2.0)) + np.deg2rad(5.0)
            seen = (rel @ forward >= dist * np.cos(half)) & (dist <= cfg.closeup_range)
            if seen.any():
                return True
        return False

    return closeup


def _box_center(pts: np.ndarray) -> np.ndarray:
    return 0.5 * (pts.min(0) + pts.max(0))


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, np.float64))
    return out.reshape(3, 3)
