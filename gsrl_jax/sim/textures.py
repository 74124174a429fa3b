"""MuJoCo's texture mapping of box and plane geoms, with mipmapped lookups (shading="mujoco").

The mapping, measured against `mujoco.Renderer` (mujoco 3.9.0) with a texture whose colour
encodes its own coordinates, in geom-frame coordinates (x, y, z) and geom size (sx, sy, sz):
- a "2d" texture on a plane or a box: u = 1/2 + r_u x / 2, v = 1/2 - r_v y / 2 (v counts image
  rows from the top), repeated, where r = texrepeat / size with texuniform="false" and
  r = texrepeat with texuniform="true" (one image per 2/texrepeat metres);
- a "cube" texture on a box with texuniform="false": the direction (x/sx, y/sy, z/sz) looks up an
  OpenGL cube map whose six faces hold the image (a single image file is used for every face;
  an image six times as tall as wide holds the faces +x, -x, +y, -y, +z, -z from the top), so
  each box face shows one whole face image; texuniform="true" looks up (x, y, z) unscaled.
- a "2d" texture on a mesh with texture coordinates, drawn by its triangles
  (RenderConfig(meshes="triangles")): (u, v) interpolated over the triangle, repeated, with v
  counting image rows from the top; texrepeat does not apply (a quad textured at texrepeat 1
  and 2 renders the same pixels in MuJoCo) (`UV`).
Other geoms (mesh proxies, cylinders, spheres) keep their texture's mean colour (Surfaces.tex_mean).

Lookups are bilinear in a mip pyramid, between the two levels around log2(texels per pixel),
as OpenGL's trilinear filtering picks the level from the longer of the surface steps of one
pixel right and one pixel down (`footprint`, gsrl_jax.sim.render), with a cube face's texel
density taken along its own two axes. The levels are the ones the GL
driver makes (`gl_mip_chain`): MuJoCo uploads each texture at its own size and calls
glGenerateMipmap, and Mesa's llvmpipe (what MUJOCO_GL=egl / osmesa run on a machine without a
GPU) makes each level by one bilinear tap per texel from the level above, at (i + 1/2) n / m - 1/2
for n texels down to m = floor(n / 2). For a power-of-two side that is the 2x2 mean; for an odd
side (robosuite's floor tiles are 255 texels, the plaster 880 -> 55 -> 27) the taps drift towards
the centre, so the coarse levels are samples near the image's middle, not its mean: the floor's
1x1 level is 1.00 / 0.98 / 0.95 (its mean is 0.55 / 0.49 / 0.44), and a floor seen at a distance
comes out up to 8% brighter than its mean (measured on Can's agentview and on flat test planes,
mujoco 3.9.0, Mesa 22.3.6). The port's level j (res / 2^j texels a side, all textures stacked at
one res) takes the driver's level of the nearest texel density, area-resampled to that size; on
a flat test plane under 60 degree incidence the port's rows then stay within 1% of MuJoCo's
(up to 9% brighter with 2x2-mean levels). A GPU driver that filters its mips properly would
render these textures darker in the distance than this port does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

_PLANE, _BOX = 0, 6  # mjtGeom
_TEX_2D, _TEX_CUBE = 0, 1  # mjtTexture
_TEXROLE_RGB = 1
_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_MESH = 7
# Per-polytope mapping mode.
NONE, PLANAR, CUBE, UV = 0, 1, 2, 3


@struct.dataclass
class Textures:
    """Mip pyramids of the textures the polytopes sample, and how each polytope maps them."""

    levels: tuple  # per level l: (T, 6, s_l, s_l, 3) float32 face images (2D textures: 6 copies)
    slot: jax.Array  # (G,) int32 texture row (0 where mode is NONE)
    mode: jax.Array  # (G,) int32 NONE, PLANAR or CUBE
    scale: jax.Array  # (G, 3) PLANAR: (r_u, r_v, 0); CUBE: 1 / size or 1 (texuniform); UV: unused
    texels: jax.Array  # (G, 3) texels per metre at the finest level along each geom axis, for the level choice


def texture_image(m: mujoco.MjModel, tex: int) -> np.ndarray:
    """(H, W, 3) float64 colours in [0, 1] of a texture as MuJoCo's renderer samples them: a
    texture whose colorspace is sRGB (mjCOLORSPACE_SRGB: robosuite's floor tiles) is decoded to
    linear (OpenGL sRGB texture format), the rest are used as stored."""
    w, h, nch = int(m.tex_width[tex]), int(m.tex_height[tex]), int(m.tex_nchannel[tex])
    adr = int(m.tex_adr[tex])
    data = np.asarray(m.tex_data[adr : adr + w * h * nch]).reshape(h, w, nch)[..., :3].astype(np.float64) / 255.0
    if nch < 3:
        data = np.repeat(data[..., :1], 3, axis=-1)
    if int(m.tex_colorspace[tex]) == int(mujoco.mjtColorSpace.mjCOLORSPACE_SRGB):
        data = np.where(data <= 0.04045, data / 12.92, ((data + 0.055) / 1.055) ** 2.4)
    return data


def material_texture(m: mujoco.MjModel, geom: int) -> int:
    """The colour texture a geom's material gives it, or -1: MuJoCo shows a material's texture
    where the geom's own rgba is left at its default."""
    mat = int(m.geom_matid[geom])
    if mat < 0 or not np.allclose(m.geom_rgba[geom], _DEFAULT_GEOM_RGBA):
        return -1
    return int(np.asarray(m.mat_texid).reshape(m.nmat, -1)[mat, _TEXROLE_RGB])


def uv_texture(m: mujoco.MjModel, geom: int) -> int:
    """The 2D colour texture a mesh geom maps by its texture coordinates, or -1."""
    if int(m.geom_type[geom]) != _MESH or int(m.mesh_texcoordadr[int(m.geom_dataid[geom])]) < 0:
        return -1
    tex = material_texture(m, geom)
    return tex if tex >= 0 and int(m.tex_type[tex]) == _TEX_2D else -1


def _gl_downsample(img: np.ndarray) -> np.ndarray:
    """The next mip level of an (H, W, 3) image as Mesa's glGenerateMipmap makes it: one bilinear
    tap per texel at (i + 1/2) n / m - 1/2, m = max(floor(n / 2), 1) per side."""

    def taps(n):
        m = max(n // 2, 1)
        x = (np.arange(m) + 0.5) * n / m - 0.5
        x0 = np.clip(np.floor(x).astype(np.int64), 0, n - 1)
        return x0, np.minimum(x0 + 1, n - 1), (x - np.floor(x))

    y0, y1, fy = taps(img.shape[0])
    x0, x1, fx = taps(img.shape[1])
    rows = img[y0] * (1 - fy)[:, None, None] + img[y1] * fy[:, None, None]
    return rows[:, x0] * (1 - fx)[None, :, None] + rows[:, x1] * fx[None, :, None]


def gl_mip_chain(img: np.ndarray) -> list[np.ndarray]:
    """Every mip level of an (H, W, 3) image, finest first, down to 1 x 1 (see the module doc)."""
    levels = [img]
    while max(levels[-1].shape[:2]) > 1:
        levels.append(_gl_downsample(levels[-1]))
    return levels


def _overlap_weights(n: int, s: int) -> np.ndarray:
    """(s, n) weights of n source texels in each of s target texels over the same span: the
    fraction of the target texel each source texel covers (rows sum to 1)."""
    edges = np.arange(s + 1) * (n / s)
    lo, hi = edges[:-1, None], edges[1:, None]
    src = np.arange(n)[None, :]
    return np.clip(np.minimum(hi, src + 1) - np.maximum(lo, src), 0.0, None) / (n / s)


def _resample(img: np.ndarray, s: int) -> np.ndarray:
    """An (H, W, 3) image at (s, s), each target texel the area-weighted mean of the source
    texels it covers: a level of 15 texels standing in for one of 16 keeps its mean (taking the
    nearest texel would count the middle one twice, and the middle of a coarse level is what
    its drift makes brightest)."""
    wy = _overlap_weights(img.shape[0], s)
    wx = _overlap_weights(img.shape[1], s)
    rows = np.tensordot(wy, img, axes=(1, 0))  # (s, W, 3)
    return np.transpose(np.tensordot(wx, rows, axes=(1, 1)), (1, 0, 2))


def _face_images(m: mujoco.MjModel, tex: int) -> list[np.ndarray]:
    """The six face images (H, W, 3) of a texture in [0, 1] (a 2D texture: six copies)."""
    w, h = int(m.tex_width[tex]), int(m.tex_height[tex])
    data = texture_image(m, tex)
    if int(m.tex_type[tex]) == _TEX_CUBE and h == 6 * w:
        return [data[i * w : (i + 1) * w] for i in range(6)]
    return [data] * 6


def _levels(m: mujoco.MjModel, tex: int, res: int) -> list[np.ndarray]:
    """(6, res / 2^j, res / 2^j, 3) per port level j: the driver's level whose texel density is
    nearest to res / 2^j texels a side."""
    faces = _face_images(m, tex)
    chains = [gl_mip_chain(f) for f in faces]
    n0 = max(faces[0].shape[:2])
    out = []
    for j in range(int(np.log2(res)) + 1):
        s = res >> j
        k = int(np.clip(np.round(np.log2(n0 / s)), 0, len(chains[0]) - 1))
        out.append(np.stack([_resample(c[k], s) for c in chains]))
    return out


def build_textures(m: mujoco.MjModel, groups, base: int = 128) -> Textures:
    slots: dict[int, int] = {}
    images = []
    cols = {"slot": [], "mode": [], "scale": [], "texels": []}
    for grp in groups:
        for g in np.asarray(grp.geom):
            g = int(g)
            mat = int(m.geom_matid[g])
            tex = material_texture(m, g)
            gtype = int(m.geom_type[g])
            mode, scale, texels = NONE, np.zeros(3), np.ones(3)
            if tex >= 0 and uv_texture(m, g) == tex:
                if tex not in slots:
                    slots[tex] = len(images)
                    images.append(tex)
                # texels: level-0 texels per texture unit (times the triangle's units per metre)
                mode, scale, texels = UV, np.zeros(3), np.ones(3)
            elif tex >= 0 and gtype in (_PLANE, _BOX) and int(m.tex_type[tex]) in (_TEX_2D, _TEX_CUBE):
                size = np.asarray(m.geom_size[g], np.float64).copy()
                if gtype == _PLANE:
                    size[:2] = np.where(size[:2] > 0, size[:2], 50.0)  # an infinite plane: the proxy's half-size
                uniform = bool(m.mat_texuniform[mat])
                if tex not in slots:
                    slots[tex] = len(images)
                    images.append(tex)
                if int(m.tex_type[tex]) == _TEX_2D:
                    rep = np.asarray(m.mat_texrepeat[mat], np.float64)
                    r = rep if uniform else rep / np.maximum(size[:2], 1e-9)
                    mode, scale = PLANAR, np.array([r[0], r[1], 0.0])
                    texels = np.full(3, 0.5 * float(np.max(r)))
                else:
                    mode = CUBE
                    scale = np.ones(3) if uniform else 1.0 / np.maximum(size, 1e-9)
                    # A cube face spans its two in-plane axes: a thin box's thickness sets no
                    # density on its broad faces.
                    texels = 0.5 * scale
            cols["slot"].append(slots.get(tex, 0) if mode != NONE else 0)
            cols["mode"].append(mode)
            cols["scale"].append(scale)
            cols["texels"].append(texels)
    if images:
        # One resolution for all, so that levels stack: the largest power of two <= `base` that
        # some texture's width reaches.
        res = max(1 << int(np.floor(np.log2(min(base, max(int(m.tex_width[t]), 1))))) for t in images)
        per_tex = [_levels(m, t, res) for t in images]
        levels = [np.stack([lv[j] for lv in per_tex]) for j in range(len(per_tex[0]))]
    else:
        res = 1
        levels = [np.ones((1, 6, 1, 1, 3))]
    return Textures(
        levels=tuple(jnp.asarray(lv, jnp.float32) for lv in levels),
        slot=jnp.asarray(np.asarray(cols["slot"], np.int32)),
        mode=jnp.asarray(np.asarray(cols["mode"], np.int32)),
        scale=jnp.asarray(np.stack(cols["scale"]).astype(np.float32)),
        texels=jnp.asarray(np.stack(cols["texels"]).astype(np.float32) * res),  # level 0 holds res texels a side
    )


def _cube_face(q):
    """OpenGL cube-map face (0..5: +x, -x, +y, -y, +z, -z) and (s, t) in [0, 1] of directions q."""
    ax, ay, az = jnp.abs(q[..., 0]), jnp.abs(q[..., 1]), jnp.abs(q[..., 2])
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    use_x = (ax >= ay) & (ax >= az)
    use_y = ~use_x & (ay >= az)
    face = jnp.where(use_x, jnp.where(x > 0, 0, 1), jnp.where(use_y, jnp.where(y > 0, 2, 3), jnp.where(z > 0, 4, 5)))
    # (sc, tc, ma) per face, OpenGL's table.
    sc = jnp.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-z, z, x, x, x], -x)
    tc = jnp.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-y, -y, z, -z, -y], -y)
    ma = jnp.maximum(jnp.where(use_x, ax, jnp.where(use_y, ay, az)), 1e-12)
    return face, 0.5 * (sc / ma + 1.0), 0.5 * (tc / ma + 1.0)


def _bilinear(level, slot, face, s, t, wrap):
    """Bilinear lookup of (s, t) in [0, 1) (t: rows from the top) in one level (T, 6, n, n, 3);
    wrap (...,) bool: repeat (2D textures) or clamp to the edge (cube-map faces)."""
    n = level.shape[2]
    x = s * n - 0.5
    y = t * n - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)

    def idx(i):
        return jnp.where(wrap, jnp.mod(i, n), jnp.clip(i, 0, n - 1))

    def tap(yy, xx):
        return level[slot, face, idx(yy), idx(xx)]

    top = tap(y0, x0) * (1 - fx) + tap(y0, x0 + 1) * fx
    bot = tap(y0 + 1, x0) * (1 - fx) + tap(y0 + 1, x0 + 1) * fx
    return top * (1 - fy) + bot * fy


def sample(tex: Textures, gi, p_local, footprint, fallback, uv=None, uv_density=None):
    """Texture colour (..., 3) at geom-frame points p_local of polytopes gi; `footprint` (...,)
    metres of surface per pixel; `fallback` (..., 3) where the polytope maps no texture. uv
    (..., 2) and uv_density (...,): texture coordinates and texture units per metre of the
    mesh triangles hit (density 0 where the hit is no textured triangle); without them a UV
    geom shows the fallback."""
    mode = tex.mode[gi]
    if uv is None:
        mode = jnp.where(mode == UV, NONE, mode)
    else:
        mode = jnp.where((mode == UV) & ~(uv_density > 0), NONE, mode)
    scale = tex.scale[gi]
    slot = tex.slot[gi]
    planar_s = jnp.mod(0.5 + 0.5 * scale[..., 0] * p_local[..., 0], 1.0)
    planar_t = jnp.mod(0.5 - 0.5 * scale[..., 1] * p_local[..., 1], 1.0)
    face, cube_s, cube_t = _cube_face(p_local * scale)
    planar = mode == PLANAR
    s = jnp.where(planar, planar_s, cube_s)
    t = jnp.where(planar, planar_t, cube_t)
    if uv is not None:
        by_uv = mode == UV
        s = jnp.where(by_uv, jnp.mod(uv[..., 0], 1.0), s)
        t = jnp.where(by_uv, jnp.mod(uv[..., 1], 1.0), t)
        planar = planar | by_uv  # repeated, one image
    face = jnp.where(planar, 4, face)
    # Texels per metre: a cube face's two in-plane axes (face // 2 is the axis it faces).
    axis_texels = tex.texels[gi]
    normal_axis = (face // 2)[..., None] == jnp.arange(3)
    texels = jnp.where(planar, axis_texels[..., 0], jnp.max(jnp.where(normal_axis, 0.0, axis_texels), -1))
    if uv is not None:
        texels = jnp.where(mode == UV, axis_texels[..., 0] * uv_density, texels)
    lod = jnp.clip(jnp.log2(jnp.maximum(footprint * texels, 1e-6)), 0.0, len(tex.levels) - 1.0)
    color = jnp.zeros(s.shape + (3,), jnp.float32)
    for i, level in enumerate(tex.levels):
        w = jnp.maximum(1.0 - jnp.abs(lod - i), 0.0)[..., None]  # linear between the two nearest levels
        color = color + w * _bilinear(level, slot, face, s, t, planar)
    return jnp.where((mode == NONE)[..., None], fallback, color)
