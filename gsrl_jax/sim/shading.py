"""MuJoCo's lighting of a model, evaluated per pixel for the ray-cast renderer (shading="mujoco").

What robosuite 1.5.1 renders with (installed sources, mujoco 3.9.0):
- robosuite/utils/binding_utils.py, MjRenderContext: `mujoco.MjrContext(model, mjFONTSCALE_150)`
  and `mjr_setBuffer(mjFB_OFFSCREEN)`; a default `mujoco.MjvOption()` (robosuite/environments/
  base.py then sets `vopt.geomgroup[0] = 0`, `geomgroup[1] = 1`: visual geoms only) and a
  default `MjvScene(model, maxgeom=10000)`, whose flags are MuJoCo's defaults: shadow,
  reflection, skybox, haze and back-face culling on, fog and wireframe off (mjtRndFlag in
  mujoco/include/mujoco/mjvisualize.h; `list(MjvScene(...).flags)` = 1,0,1,0,1,0,1,0,0,0,1).
  `render()` calls `mjv_updateScene(..., mjCAT_ALL, scn)` then `mjr_render(viewport(0, 0, w, h))`
  and `mjr_readPixels` of the w x h corner of the offscreen buffer.
- The offscreen buffer is the model's `vis.global_.offwidth/offheight` (640 x 480 here: no
  <global> in robosuite's MJCF), grown when a larger image is asked for; MSAA samples are the
  model's `vis.quality.offsamples` = 4 (MuJoCo's default; robosuite/models/assets/base.xml sets
  only `<map znear="0.001"/>`).
- Lights: `vis.headlight` is MuJoCo's default (active, ambient 0.1, diffuse 0.4, specular 0.5),
  a directional light along the camera's view. The arena MJCF adds one light on the world body:
  Lift / Can / Square a directional light (pos 1 1 1.5, dir (-1,-1,-5)/|.|, diffuse 0.7,
  specular 0.3, ambient 0); Transport two spot lights ("light1" at 1 1 4, "light2" at -3 -3 4,
  diffuse 0.8, specular 0.3, cutoff 45 deg, exponent 10, attenuation 1 0 0). Every light has
  castshadow="false" (model.light_castshadow), so no task casts shadows although the scene's
  shadow flag is on.
- Materials: rgba, specular, shininess (OpenGL exponent 128 x shininess), emission,
  reflectance (the floor, 0.01, reflects: `reflecting_geom`; the table legs' 0.8 does nothing,
  they are cylinders). Textures: a gradient skybox, 2D textures on the floor (texrepeat 2 2,
  texuniform) and walls (3 3), cube textures on the table and the objects.
- Transparent geoms (alpha < 1: Transport's bin walls and lid, 0.3) stay out of the depth
  buffer and are drawn twice, front to back and back to front, so a single layer shows with
  alpha 1 - (1 - a)^2, and two blend as near, far, far, near (gsrl_jax.sim.render,
  RenderConfig.transparent_layers).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gsrl_jax.sim.textures import Textures, build_textures, texture_image

# mjtGeom (mujoco/include/mujoco/mjmodel.h)
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = 0, 2, 3, 4, 5, 6, 7
# How a polytope's shading normal is found.
FACE, CYLINDER, ELLIPSOID, CAPSULE, MESH = 0, 1, 2, 3, 4
_TEXROLE_RGB = 1  # mjtTextureRole mjTEXROLE_RGB
_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo uses the material only then


@dataclasses.dataclass(frozen=True)
class LightingModel:
    """Which of OpenGL's fixed-function lighting options MuJoCo's renderer sets (measured
    against `mujoco.Renderer` on test scenes, tests/test_render_rgb.py)."""

    local_viewer: bool = True  # specular half-vector towards the eye point, not along -z
    separate_specular: bool = False  # False: the texture modulates the clamped sum, specular included
    global_ambient: float = 0.0  # GL_LIGHT_MODEL_AMBIENT (OpenGL's default is 0.2)
    shininess_scale: float = 128.0  # OpenGL exponent = this x MuJoCo's shininess


@struct.dataclass
class Surfaces:
    """Per polytope (the renderer's concatenated groups): material and normal model."""

    rgb: jax.Array  # (G, 3) colour: geom rgba, or material rgba (the texture modulates it)
    tex_mean: jax.Array  # (G, 3) the colour texture's mean colour (1 where none)
    specular: jax.Array  # (G,)
    shininess: jax.Array  # (G,)
    emission: jax.Array  # (G,)
    kind: jax.Array  # (G,) int32: FACE, CYLINDER, ELLIPSOID, CAPSULE or MESH
    size: jax.Array  # (G, 3) geom size (a sphere's radius repeated)
    mesh_slot: jax.Array  # (G,) int32 row of a mesh polytope in the sample grids (-1: not a mesh)
    grid_lo: jax.Array  # (G, 3) geom-frame corner of the sample grid (the polytope's bounding box)
    grid_step: jax.Array  # (G, 3) grid cell size
    samp_pos: jax.Array  # (M, cells^3, K, 3) mesh surface samples near each cell, geom frame
    samp_nrm: jax.Array  # (M, cells^3, K, 3) the mesh's normals there
    samp_w: jax.Array  # (M, cells^3, K) 1 for a sample, 0 for padding
    grid_cells: int = struct.field(pytree_node=False)


@struct.dataclass
class Lights:
    """The model's lights in the world frame, and the headlight."""

    pos: jax.Array  # (L, 3)
    dir: jax.Array  # (L, 3) unit
    directional: jax.Array  # (L,) float 1 / 0
    ambient: jax.Array  # (L, 3)
    diffuse: jax.Array  # (L, 3)
    specular: jax.Array  # (L, 3)
    attenuation: jax.Array  # (L, 3) constant, linear, quadratic
    cos_cutoff: jax.Array  # (L,) cosine of the spot cutoff (-1: none)
    exponent: jax.Array  # (L,) spot exponent
    head: jax.Array  # (3, 3) headlight ambient, diffuse, specular rows (zeros if inactive)


@struct.dataclass
class ShadeModel:
    surfaces: Surfaces
    lights: Lights
    textures: Textures
    # The reflecting geom (`reflecting_geom`): MuJoCo geom id (-1: none), its material's
    # reflectance, and the height of its mirror plane above the geom frame (a box's top face).
    mirror_geom: int = struct.field(pytree_node=False, default=-1)
    mirror_reflectance: float = struct.field(pytree_node=False, default=0.0)
    mirror_offset: float = struct.field(pytree_node=False, default=0.0)


def reflecting_geom(m: mujoco.MjModel, geoms) -> tuple[int, float, float]:
    """(geom id, reflectance, mirror height) of the geom MuJoCo's renderer draws a reflection in,
    or (-1, 0, 0).

    mjr_render (render_gl3.c) reflects in one geom only: the first in scene order (model order
    here) that is a plane or a box, opaque (alpha >= 0.995) and of reflectance > 0, mirrored at its
    plane (a box's +z face). Inside that geom's pixels it first draws every other opaque geom
    mirrored, with rgb times the reflectance (ambient, diffuse and emission scale, the
    material's specular does not), clipped to the mirror's front, and no skybox; then the geom
    itself is drawn with additive blending on top. All robosuite arenas have a floor of
    reflectance 0.01: its reflection adds 4-5 levels to Can's floor (agentview, 84 px), mostly
    the specular highlights of what stands on it.
    """
    for g in sorted(int(x) for x in geoms):
        if int(m.geom_type[g]) not in (_PLANE, _BOX):
            continue
        mat = int(m.geom_matid[g])
        if mat < 0 or float(m.mat_reflectance[mat]) <= 0:
            continue
        default_rgba = np.allclose(m.geom_rgba[g], _DEFAULT_GEOM_RGBA)
        alpha = float(m.mat_rgba[mat, 3]) if default_rgba else float(m.geom_rgba[g, 3])
        if alpha < 0.995:
            continue
        offset = float(m.geom_size[g, 2]) if int(m.geom_type[g]) == _BOX else 0.0
        return g, float(m.mat_reflectance[mat]), offset
    return -1, 0.0, 0.0


def _material(m: mujoco.MjModel, geom: int):
    """(rgb, texture mean, specular, shininess, emission) as MuJoCo picks them for a geom."""
    rgba = np.asarray(m.geom_rgba[geom], np.float32)
    mat = int(m.geom_matid[geom])
    if mat < 0:
        return rgba[:3].copy(), np.ones(3, np.float32), 0.5, 0.5, 0.0  # mjsMaterial defaults
    spec, shin, emis = float(m.mat_specular[mat]), float(m.mat_shininess[mat]), float(m.mat_emission[mat])
    if not np.allclose(rgba, _DEFAULT_GEOM_RGBA):
        return rgba[:3].copy(), np.ones(3, np.float32), spec, shin, emis
    rgb = np.asarray(m.mat_rgba[mat, :3], np.float32).copy()
    tex = int(np.asarray(m.mat_texid).reshape(m.nmat, -1)[mat, _TEXROLE_RGB])
    mean = np.ones(3, np.float32)
    if tex >= 0:
        mean = texture_image(m, tex).reshape(-1, 3).mean(0).astype(np.float32)
    return rgb, mean, spec, shin, emis


def _mesh_samples(m: mujoco.MjModel, geom: int, n: int, rng):
    """n points spread over a mesh geom's surface (area-weighted), geom frame, with the mesh's
    normals interpolated there from its triangle corners, as MuJoCo's renderer interpolates them."""
    mesh = int(m.geom_dataid[geom])
    vadr, nadr = int(m.mesh_vertadr[mesh]), int(m.mesh_normaladr[mesh])
    fadr, fnum = int(m.mesh_faceadr[mesh]), int(m.mesh_facenum[mesh])
    verts = np.asarray(m.mesh_vert[vadr : vadr + int(m.mesh_vertnum[mesh])], np.float64)
    faces = np.asarray(m.mesh_face[fadr : fadr + fnum], np.int64)
    normals = np.asarray(m.mesh_normal[nadr : nadr + int(m.mesh_normalnum[mesh])], np.float64)
    corner_n = normals[np.asarray(m.mesh_facenormal[fadr : fadr + fnum], np.int64)]  # (T, 3, 3)
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(tri), size=n, p=area / area.sum()) if area.sum() > 0 else rng.integers(0, len(tri), n)
    a, b = rng.random((2, n, 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    w = np.concatenate([1 - a - b, a, b], axis=1)[:, :, None]  # barycentric weights (n, 3, 1)
    pos = (w * tri[pick]).sum(1)
    nrm = (w * corner_n[pick]).sum(1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return pos, nrm


def _farthest(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of k points spread by farthest-point sampling (all of them if there are <= k)."""
    if len(points) <= k:
        return np.arange(len(points))
    chosen = [0]
    dist = np.linalg.norm(points - points[0], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.asarray(chosen)


def _grid_candidates(pos, nrm, lo, hi, cells: int, k: int):
    """Per cell of a cells^3 grid over the box [lo, hi]: k surface samples spread over the cell
    grown by half a cell each side (the k nearest to its centre where none lie there)."""
    step = (hi - lo) / cells
    out_p = np.zeros((cells**3, k, 3), np.float32)
    out_n = np.zeros((cells**3, k, 3), np.float32)
    ok = np.zeros((cells**3, k), bool)
    idx = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    for c, ijk in enumerate(idx):
        c_lo, c_hi = lo + ijk * step - 0.5 * step, lo + (ijk + 1) * step + 0.5 * step
        sel = np.flatnonzero(np.all((pos >= c_lo) & (pos <= c_hi), axis=1))
        if len(sel) == 0:
            centre = lo + (ijk + 0.5) * step
            sel = np.argsort(np.linalg.norm(pos - centre, axis=1))[:k]
        pick = sel[_farthest(pos[sel], k)]
        out_p[c, : len(pick)], out_n[c, : len(pick)], ok[c, : len(pick)] = pos[pick], nrm[pick], True
    return out_p, out_n, ok


def build_shade_model(m: mujoco.MjModel, groups, grid_cells: int = 8, candidates: int = 16,
                      mesh_samples: int = 20000) -> ShadeModel:
    """Materials, normal models and lights for the polytopes of `groups` (RenderScene.groups).

    A mesh polytope's normals come from `mesh_samples` points on the mesh surface: its bounding
    box is cut into grid_cells^3 cells and each cell keeps `candidates` of them, so that a pixel
    blends the normals of a few nearby samples (the hull's own faces can tilt 15 degrees and
    more from the surface they stand in for: the Panda hand under its camera).
    """
    cols = {key: [] for key in ("rgb", "tex_mean", "specular", "shininess", "emission", "kind", "size",
                                "mesh_slot", "grid_lo", "grid_step")}
    grid_p, grid_n, grid_ok = [], [], []
    mesh_cache: dict[int, tuple] = {}
    rng = np.random.default_rng(0)
    for grp in groups:
        centers, halves = np.asarray(grp.center, np.float64), np.asarray(grp.half, np.float64)
        for i, g in enumerate(np.asarray(grp.geom)):
            g = int(g)
            rgb, mean, spec, shin, emis = _material(m, g)
            gtype = int(m.geom_type[g])
            size = np.asarray(m.geom_size[g], np.float32).copy()
            kind = {_CYLINDER: CYLINDER, _SPHERE: ELLIPSOID, _ELLIPSOID: ELLIPSOID, _CAPSULE: CAPSULE,
                    _MESH: MESH}.get(gtype, FACE)
            if gtype == _SPHERE:
                size[:] = size[0]
            slot, lo, step = -1, np.zeros(3), np.ones(3)
            if kind == MESH:
                if g not in mesh_cache:
                    mesh_cache[g] = _mesh_samples(m, g, mesh_samples, rng)
                pos, nrm = mesh_cache[g]
                lo, hi = centers[i] - halves[i], centers[i] + halves[i]
                step = (hi - lo) / grid_cells
                p, n, o = _grid_candidates(pos, nrm, lo, hi, grid_cells, candidates)
                slot = len(grid_p)
                grid_p.append(p), grid_n.append(n), grid_ok.append(o)
            for key, val in (("rgb", rgb), ("tex_mean", mean), ("specular", spec), ("shininess", shin),
                             ("emission", emis), ("kind", kind), ("size", size), ("mesh_slot", slot),
                             ("grid_lo", lo), ("grid_step", step)):
                cols[key].append(val)
    if not grid_p:  # no meshes: one unused cell keeps the shapes static
        grid_p = [np.zeros((grid_cells**3, candidates, 3), np.float32)]
        grid_n, grid_ok = [np.zeros_like(grid_p[0])], [np.zeros(grid_p[0].shape[:2], bool)]
    f32 = lambda key: jnp.asarray(np.stack(cols[key]).astype(np.float32))  # noqa: E731
    surfaces = Surfaces(
        rgb=f32("rgb"), tex_mean=f32("tex_mean"), specular=f32("specular"), shininess=f32("shininess"),
        emission=f32("emission"), kind=jnp.asarray(np.asarray(cols["kind"], np.int32)), size=f32("size"),
        mesh_slot=jnp.asarray(np.asarray(cols["mesh_slot"], np.int32)), grid_lo=f32("grid_lo"),
        grid_step=f32("grid_step"), samp_pos=jnp.asarray(np.stack(grid_p)), samp_nrm=jnp.asarray(np.stack(grid_n)),
        samp_w=jnp.asarray(np.stack(grid_ok).astype(np.float32)), grid_cells=grid_cells,
    )
    mirror, reflectance, offset = reflecting_geom(m, np.concatenate([np.asarray(grp.geom) for grp in groups]))
    return ShadeModel(surfaces=surfaces, lights=build_lights(m), textures=build_textures(m, groups),
                      mirror_geom=mirror, mirror_reflectance=reflectance, mirror_offset=offset)


def build_lights(m: mujoco.MjModel) -> Lights:
    """The model's active lights at their qpos0 world poses (the tasks' lights hang on the world
    body, so that pose holds in every state), and the headlight."""
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    on = [i for i in range(m.nlight) if bool(m.light_active[i])]
    directional = [float(int(m.light_type[i]) == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)) for i in on]
    spot = [int(m.light_type[i]) == int(mujoco.mjtLightType.mjLIGHT_SPOT) for i in on]
    arr = lambda x, shape: jnp.asarray(np.asarray(x, np.float32).reshape(shape))  # noqa: E731
    n = len(on)
    head = np.zeros((3, 3), np.float32)
    if m.vis.headlight.active:
        head = np.stack([m.vis.headlight.ambient, m.vis.headlight.diffuse, m.vis.headlight.specular]).astype(np.float32)
    dirs = np.asarray([d.light_xdir[i] for i in on], np.float64).reshape(n, 3)
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    return Lights(
        pos=arr([d.light_xpos[i] for i in on], (n, 3)),
        dir=arr(dirs, (n, 3)),
        directional=arr(directional, (n,)),
        ambient=arr([m.light_ambient[i] for i in on], (n, 3)),
        diffuse=arr([m.light_diffuse[i] for i in on], (n, 3)),
        specular=arr([m.light_specular[i] for i in on], (n, 3)),
        attenuation=arr([m.light_attenuation[i] for i in on], (n, 3)),
        cos_cutoff=arr([np.cos(np.deg2rad(m.light_cutoff[i])) if s else -1.0 for i, s in zip(on, spot)], (n,)),
        exponent=arr([m.light_exponent[i] if s else 0.0 for i, s in zip(on, spot)], (n,)),
        head=jnp.asarray(head),
    )


def _normalize(v, eps=1e-12):
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), eps)


def shading_normals(surf: Surfaces, gi, p_local, face_local, ray_local):
    """Geom-frame shading normals (..., 3) at hit points p_local on polytopes gi.

    Boxes and planes keep the face normal; cylinders' sides, spheres, ellipsoids and capsules
    take the true surface's normal; meshes blend the normals of the mesh samples kept for the
    grid cell of the hit point, by inverse fourth power of distance (close to the nearest one),
    among the samples that face the camera (ray_local: the view ray, geom frame): MuJoCo culls
    back faces, and the robot's shell meshes have inner walls a millimetre behind the outer.
    """
    kind = surf.kind[gi]
    size = surf.size[gi]
    radial = p_local * jnp.asarray([1.0, 1.0, 0.0])
    n_cyl = jnp.where((jnp.abs(face_local[..., 2]) < 0.5)[..., None], _normalize(radial), face_local)
    n_ell = _normalize(p_local / jnp.maximum(size, 1e-9) ** 2)
    axis_pt = jnp.clip(p_local[..., 2], -size[..., 1], size[..., 1])
    n_cap = _normalize(p_local - jnp.stack([jnp.zeros_like(axis_pt), jnp.zeros_like(axis_pt), axis_pt], -1))
    n_cells = surf.grid_cells
    ijk = jnp.clip(jnp.floor((p_local - surf.grid_lo[gi]) / surf.grid_step[gi]), 0, n_cells - 1).astype(jnp.int32)
    cell = (ijk[..., 0] * n_cells + ijk[..., 1]) * n_cells + ijk[..., 2]
    slot = jnp.maximum(surf.mesh_slot[gi], 0)
    sp = surf.samp_pos[slot, cell]  # (..., K, 3)
    d2 = jnp.sum((sp - p_local[..., None, :]) ** 2, -1)
    sn = surf.samp_nrm[slot, cell]
    facing = jnp.sum(sn * ray_local[..., None, :], -1) < 0
    w = jnp.where(facing, surf.samp_w[slot, cell], 0.0) / (d2 * d2 + 1e-20)
    n_mesh = jnp.sum(w[..., None] * sn, -2)
    n_mesh = jnp.where(jnp.sum(w, -1, keepdims=True) > 0, _normalize(n_mesh), face_local)
    k = kind[..., None]
    n = jnp.where(k == CYLINDER, n_cyl, face_local)
    n = jnp.where(k == ELLIPSOID, n_ell, n)
    n = jnp.where(k == CAPSULE, n_cap, n)
    n = jnp.where(k == MESH, n_mesh, n)
    return n


def light_surface(lights: Lights, surf: Surfaces, gi, p_world, n_world, eye, forward, tex=None,
                  model: LightingModel = LightingModel(), rgb_scale: float = 1.0):
    """OpenGL fixed-function lighting of hit points: rgb in [0, 1] (..., 3).

    p_world, n_world (..., 3); eye, forward (..., 3): the camera's position and unit view
    direction broadcast to the pixels; tex (..., 3) the texture colour there (default: the
    texture's mean). Per light: ambient x colour + max(n.L, 0) diffuse x colour
    + (n.L > 0) max(n.H, 0)^(128 shininess) specular x material specular, scaled by attenuation
    1 / (c + l d + q d^2) and the spot factor (cos angle)^exponent inside the cutoff (0 outside);
    plus emission x colour. The headlight is a directional light along the view (`forward`).
    rgb_scale scales the colour (and so the emission) but not the specular term, as MuJoCo's
    reflection pass does.
    """
    rgb = surf.rgb[gi] * rgb_scale
    spec_m = surf.specular[gi][..., None]
    expo = (model.shininess_scale * surf.shininess[gi])[..., None]
    view = _normalize(eye - p_world) if model.local_viewer else -forward

    def one(L, amb, dif, spc, scale):
        ndl = jnp.sum(n_world * L, -1, keepdims=True)
        h = _normalize(L + view)
        ndh = jnp.maximum(jnp.sum(n_world * h, -1, keepdims=True), 0.0)
        # 0^0 = 1 in OpenGL: a shininess of 0 lights the whole lit side.
        s = jnp.where(ndl > 0, jnp.where(expo > 0, ndh ** jnp.maximum(expo, 1e-6), 1.0), 0.0)
        base = scale * (amb + jnp.maximum(ndl, 0.0) * dif)
        return base, scale * s * spc

    diffuse_sum, spec_sum = one(-forward, lights.head[0], lights.head[1], lights.head[2], 1.0)
    for i in range(lights.pos.shape[0]):
        vec = lights.pos[i] - p_world
        dist = jnp.linalg.norm(vec, axis=-1, keepdims=True)
        att = lights.attenuation[i]
        point_l = vec / jnp.maximum(dist, 1e-9)
        cosang = jnp.sum(-point_l * lights.dir[i], -1, keepdims=True)
        spot = jnp.where(cosang >= lights.cos_cutoff[i], jnp.maximum(cosang, 0.0) ** lights.exponent[i], 0.0)
        point_scale = spot / jnp.maximum(att[0] + att[1] * dist + att[2] * dist * dist, 1e-9)
        directional = lights.directional[i] > 0.5
        L = jnp.where(directional, -lights.dir[i], point_l)
        scale = jnp.where(directional, 1.0, point_scale)
        b, s = one(L, lights.ambient[i], lights.diffuse[i], lights.specular[i], scale)
        diffuse_sum = diffuse_sum + b
        spec_sum = spec_sum + s
    tex = surf.tex_mean[gi] if tex is None else tex
    emis = surf.emission[gi][..., None]
    primary = (model.global_ambient + diffuse_sum + emis) * rgb
    secondary = spec_sum * spec_m
    if model.separate_specular:  # GL_SEPARATE_SPECULAR_COLOR: texture x clamped primary, + specular
        return jnp.clip(jnp.clip(primary, 0.0, 1.0) * tex + secondary, 0.0, 1.0)
    return jnp.clip(jnp.clip(primary + secondary, 0.0, 1.0) * tex, 0.0, 1.0)
