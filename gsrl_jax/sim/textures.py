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
Other geoms (meshes, cylinders, spheres) keep their texture's mean colour (Surfaces.tex_mean).

Lookups are bilinear in a mip pyramid (each level the 2x2 mean of the one above, the finest
level the image area-averaged to at most `base` texels a side), between the two levels around
log2(texels per pixel) where a pixel's footprint is depth / (focal length x |cos incidence|), as
OpenGL's trilinear filtering picks the level from the longer side of the footprint.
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
# Per-polytope mapping mode.
NONE, PLANAR, CUBE = 0, 1, 2


@struct.dataclass
class Textures:
    """Mip pyramids of the textures the polytopes sample, and how each polytope maps them."""

    levels: tuple  # per level l: (T, 6, s_l, s_l, 3) float32 face images (2D textures: 6 copies)
    slot: jax.Array  # (G,) int32 texture row (0 where mode is NONE)
    mode: jax.Array  # (G,) int32 NONE, PLANAR or CUBE
    scale: jax.Array  # (G, 3) PLANAR: (r_u, r_v, 0); CUBE: 1 / size or 1 (texuniform)
    texels: jax.Array  # (G,) texels per metre at the finest level, for the level choice


def _area_resize(img: np.ndarray, s: int) -> np.ndarray:
    """Box-filter an (H, W, 3) image to (s, s, 3) (area averaging over each target texel)."""
    h, w = img.shape[:2]
    ys = np.minimum((np.arange(h) * s) // h, s - 1)
    xs = np.minimum((np.arange(w) * s) // w, s - 1)
    out = np.zeros((s, s, 3))
    cnt = np.zeros((s, s, 1))
    np.add.at(out, (ys[:, None], xs[None, :]), img)
    np.add.at(cnt, (ys[:, None], xs[None, :]), 1.0)
    return out / np.maximum(cnt, 1.0)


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


def _faces(m: mujoco.MjModel, tex: int, base: int) -> np.ndarray:
    """(6, base', base', 3) float images of a texture's faces in [0, 1]."""
    w, h = int(m.tex_width[tex]), int(m.tex_height[tex])
    data = texture_image(m, tex)
    if int(m.tex_type[tex]) == _TEX_CUBE and h == 6 * w:
        faces = [data[i * w : (i + 1) * w] for i in range(6)]
    else:
        faces = [data] * 6
    s = min(base, max(w, 1))
    s = 1 << int(np.floor(np.log2(s)))
    return np.stack([_area_resize(f, s) for f in faces])


def build_textures(m: mujoco.MjModel, groups, base: int = 128) -> Textures:
    slots: dict[int, int] = {}
    images = []
    cols = {"slot": [], "mode": [], "scale": [], "texels": []}
    for grp in groups:
        for g in np.asarray(grp.geom):
            g = int(g)
            mat = int(m.geom_matid[g])
            tex = -1
            if mat >= 0 and np.allclose(m.geom_rgba[g], _DEFAULT_GEOM_RGBA):
                tex = int(np.asarray(m.mat_texid).reshape(m.nmat, -1)[mat, _TEXROLE_RGB])
            gtype = int(m.geom_type[g])
            mode, scale, texels = NONE, np.zeros(3), 1.0
            if tex >= 0 and gtype in (_PLANE, _BOX) and int(m.tex_type[tex]) in (_TEX_2D, _TEX_CUBE):
                size = np.asarray(m.geom_size[g], np.float64).copy()
                if gtype == _PLANE:
                    size[:2] = np.where(size[:2] > 0, size[:2], 50.0)  # an infinite plane: the proxy's half-size
                uniform = bool(m.mat_texuniform[mat])
                if tex not in slots:
                    slots[tex] = len(images)
                    images.append(_faces(m, tex, base))
                if int(m.tex_type[tex]) == _TEX_2D:
                    rep = np.asarray(m.mat_texrepeat[mat], np.float64)
                    r = rep if uniform else rep / np.maximum(size[:2], 1e-9)
                    mode, scale = PLANAR, np.array([r[0], r[1], 0.0])
                    texels = 0.5 * float(np.max(r))
                else:
                    mode = CUBE
                    scale = np.ones(3) if uniform else 1.0 / np.maximum(size, 1e-9)
                    texels = 0.5 * float(np.max(scale[:2] if gtype == _PLANE else scale))
            cols["slot"].append(slots.get(tex, 0) if mode != NONE else 0)
            cols["mode"].append(mode)
            cols["scale"].append(scale)
            cols["texels"].append(texels)
    if not images:
        images = [np.ones((6, 1, 1, 3))]
    res = max(im.shape[1] for im in images)
    # Every texture at the largest resolution (smaller ones repeated), so levels stack.
    stack = np.stack([np.repeat(np.repeat(im, res // im.shape[1], 1), res // im.shape[2], 2) for im in images])
    levels = [stack]
    while levels[-1].shape[2] > 1:
        a = levels[-1]
        levels.append(0.25 * (a[:, :, 0::2, 0::2] + a[:, :, 1::2, 0::2] + a[:, :, 0::2, 1::2] + a[:, :, 1::2, 1::2]))
    return Textures(
        levels=tuple(jnp.asarray(lv, jnp.float32) for lv in levels),
        slot=jnp.asarray(np.asarray(cols["slot"], np.int32)),
        mode=jnp.asarray(np.asarray(cols["mode"], np.int32)),
        scale=jnp.asarray(np.stack(cols["scale"]).astype(np.float32)),
        texels=jnp.asarray(np.asarray(cols["texels"], np.float32) * res),  # level 0 holds res texels a side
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


def sample(tex: Textures, gi, p_local, footprint, fallback):
    """Texture colour (..., 3) at geom-frame points p_local of polytopes gi; `footprint` (...,)
    metres of surface per pixel; `fallback` (..., 3) where the polytope maps no texture."""
    mode = tex.mode[gi]
    scale = tex.scale[gi]
    slot = tex.slot[gi]
    planar_s = jnp.mod(0.5 + 0.5 * scale[..., 0] * p_local[..., 0], 1.0)
    planar_t = jnp.mod(0.5 - 0.5 * scale[..., 1] * p_local[..., 1], 1.0)
    face, cube_s, cube_t = _cube_face(p_local * scale)
    planar = mode == PLANAR
    s = jnp.where(planar, planar_s, cube_s)
    t = jnp.where(planar, planar_t, cube_t)
    face = jnp.where(planar, 4, face)
    lod = jnp.clip(jnp.log2(jnp.maximum(footprint * tex.texels[gi], 1e-6)), 0.0, len(tex.levels) - 1.0)
    color = jnp.zeros(s.shape + (3,), jnp.float32)
    for i, level in enumerate(tex.levels):
        w = jnp.maximum(1.0 - jnp.abs(lod - i), 0.0)[..., None]  # linear between the two nearest levels
        color = color + w * _bilinear(level, slot, face, s, t, planar)
    return jnp.where((mode == NONE)[..., None], fallback, color)
