"""Batched RGB, depth and body segmentation from MuJoCo / MJX poses, in pure JAX.

Rays from each pixel centre are cast against the convex polytopes of
`gsrl_jax.sim.proxies`. In the camera frame every ray is r = (x, y, 1), so the ray parameter t
is the depth along the optical axis, and a plane n . p <= d of a polytope bounds it by
t (n . r) <= d: an entry bound where n . r < 0, an exit bound where n . r > 0. The ray hits
the polytope at t_in = max(entry bounds) when t_in <= min(exit bounds) and t_in lies beyond the
near clip. The nearest hit over polytopes gives depth, the body id and the colour; the normal
of the entry plane gives Lambert shading ("flat"), or, with RenderConfig(shading="mujoco"), the
hit point, its surface normal and texture go through MuJoCo's lighting (gsrl_jax.sim.shading,
gsrl_jax.sim.textures). A camera inside a polytope sees out of it, as MuJoCo's
back-face-culled OpenGL renderer does.

Culling ("tiles", the default). The image is cut into `tile` x `tile` pixel tiles. A tile's
rays lie in a pyramid of four planes through the camera; a polytope whose bounding box or
bounding sphere lies wholly outside one of them, or wholly before the near clip, cannot be hit
from that tile. The visible (camera, tile, polytope) pairs of each polytope group are compacted
into a fixed-size list and cast in steps of `step_tests` ray-plane tests inside a
`lax.while_loop`, which stops when the list is used up; hits land in their tiles by scatter-min.
Work thus follows the visible pairs (4-20% of cameras x tiles x polytopes per group in robosuite's
scenes), shapes stay static (the list has room for every pair, so nothing overflows), and the
largest intermediate is `step_tests` values per env, so no [envs x pixels x polytopes] array
exists. Under vmap the loop runs as long as the env with the most pairs needs. Ties in depth go
to the lowest polytope index, as in the scan below, so both culls give the same images.

"view" (the reference path): a `lax.scan` over chunks of polytopes keeps the running nearest
hit per pixel; polytopes whose bounding sphere lies outside the whole view are masked, which
skips no arithmetic, so the cost is (pixels x planes) per frame; the largest intermediate is
(cameras x pixels x `planes_per_step`) per env, and `pixel_chunk` can split the pixels.

Image orientation. Row 0 is the TOP of the image (the `gsrl_jax.types` convention), which is
what robomimic's policies and datasets see: robosuite 1.5 defaults to
`macros.IMAGE_CONVENTION = "opengl"`, whose camera observables keep OpenGL's bottom-to-top row
order (robot_env.py indexes rows with IMAGE_CONVENTION_MAPPING["opengl"] = 1, i.e. no flip), and
robomimic's EnvRobosuite.get_observation flips every rgb/depth observation with `[::-1]` ("by
default images from mujoco are flipped in height"). Pass `opengl_rows=True` to get robosuite's
raw bottom-to-top order instead.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gsrl_jax.camera import intrinsics_from_fovy, look_at, pixel_centers
from gsrl_jax.sim import proxies
from gsrl_jax.sim.meshes import MeshConfig, barycentric, build_mesh_clusters
from gsrl_jax.sim.proxies import ProxyConfig, RenderScene
from gsrl_jax.sim.shading import build_shade_model, light_surface, shading_normals
from gsrl_jax.sim.textures import sample as sample_texture
from gsrl_jax.types import Camera

# RENDER_VERSION / RENDERER (set below RenderConfig, from its default): bump when the pixels for
# the same state change (proxies, shading, culling), so that datasets and multi-view caches
# rendered by an older renderer are told apart (they store RENDERER). 2: greedy hull
# simplification, 192-plane hands, convex pieces, flat shading. 3: shading "mujoco".
# 4: meshes "triangles" (either shading). 5: shading "mujoco" with several samples, each shaded
# at the pixel centre (either mesh mode). 6: two transparent layers (transparent_layers=2).

# How far beyond the first transparent hit the second layer's cast starts (metres): past the
# first polytope's entry, well inside any geom's thickness.
_LAYER_GAP = 1e-5

# OpenCV camera axes in MuJoCo's camera frame (x right, y up, looking down -z).
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0]).astype(np.float32)


SHADINGS = ("flat", "mujoco")
MESH_MODES = ("proxies", "triangles")
# Sample points (x right, y down, pixel units from the pixel's top-left corner) of 4x MSAA: the
# standard rotated grid (0.375, 0.125), (0.875, 0.375), (0.125, 0.625), (0.625, 0.875), counted
# from the bottom-left as OpenGL counts, so y is mirrored for top-first rows. Measured on Lift
# at 32 px (3 states, shading "mujoco"): hand camera 2.89/255 and 28.1 dB with this set,
# 3.40 and 26.7 dB unmirrored, 3.76 and 25.8 dB with a 2 x 2 grid (agentview 5.9, 6.3, 5.8).
_MSAA4 = ((0.375, 0.875), (0.875, 0.625), (0.125, 0.375), (0.625, 0.125))


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Shading and chunking. The default shading ("flat") is a neutral, readable look whose
    constants come from nowhere; shading="mujoco" lights the model as robosuite's MuJoCo renderer
    does (gsrl_jax.sim.shading: model lights and headlight, materials, textures, 4x MSAA)."""

    light_dir: tuple[float, float, float] = (0.3, 0.2, 1.0)  # direction towards a fixed light (world)
    ambient: float = 0.35
    diffuse: float = 0.5  # times max(0, n . light)
    headlight: float = 0.25  # times |n . view|: faces turned from the light still read
    background_rgb: tuple[int, int, int] = (0, 0, 0)
    # "tiles": each pixel tile casts only against the polytopes whose bounds may meet its
    # pyramid of rays (exact: the same depth and labels as "view"). "view": every ray tests
    # every polytope, masked by whether the whole view may see it (the mask skips no arithmetic).
    cull: str = "tiles"
    # "tiles": tile side in pixels, a cost that never changes the pixels. None: 4 on a CPU, 8 on
    # an accelerator (`tile_size`). Lift, 2 cameras: on the CPU 4 beats 8 (32 px, 24 envs: flat
    # 4.4 against 5.1 ms a frame, mujoco:4:triangles@1 137 against 253; 84 px flat 11.8 against
    # 14.1); on an H200 at 84 px, B=1024, 8 beats 4 (flat alike, 61k frames/s; the triangles
    # 1,949 against 624 with mujoco:4, 16,456 against 7,607 flat). 16 was slower on the CPU.
    tile: int | None = None
    # "tiles": ray-plane tests per loop step and group; bounds memory, and the last step of a
    # group is padded to it (CPU, Lift 84x84: 2**17-2**18 alike, 2**21 2x slower).
    step_tests: int = 1 << 18
    planes_per_step: int = 192  # "view": planes per fused scan step (polytopes = this // planes each)
    pixel_chunk: int | None = None  # "view": pixels per map step (None: all pixels at once)
    opengl_rows: bool = False  # True: rows bottom-to-top, as robosuite's raw "opengl" images
    # "flat": the fixed look above (light_dir, ambient, diffuse, headlight; one colour per geom).
    # "mujoco": MuJoCo's own lighting of the model (gsrl_jax.sim.shading), what robosuite renders.
    shading: str = "flat"
    # Colour samples per pixel: 1 (the centre) or 4 (robosuite's 4x MSAA, `_MSAA4`); depth and
    # labels keep the centre sample either way. 4 costs four casts per frame. None: 4 with
    # shading "mujoco", 1 with "flat" (`num_samples`).
    samples: int | None = None
    # "proxies": meshes are their convex proxies (gsrl_jax.sim.proxies). "triangles": the opaque
    # visual meshes' own triangles with MuJoCo's smooth normals (gsrl_jax.sim.meshes), needing a
    # scene built with build_render_scene(..., meshes=True) and cull "tiles".
    meshes: str = "proxies"
    # meshes="triangles": metres each mesh's surface may move when it is decimated first
    # (gsrl_jax.sim.decimate); 0 keeps every triangle. The scene must be built with the same
    # value (build_render_scene(..., mesh_config=MeshConfig(max_error=...))).
    mesh_error: float = 0.0
    # Transparent geoms composited in front of the opaque hit: 1 (the nearest) or 2 (the two
    # nearest). mjr_render leaves transparent geoms out of the depth buffer and draws them all
    # twice, front to back and then back to front, so it composites every layer a ray crosses:
    # behind Transport's lid a bin wall, then the table, where one layer shows the bare table
    # (robot0's hand camera, 75 levels too bright there).
    transparent_layers: int = 1

    def __post_init__(self):
        if self.shading not in SHADINGS:
            raise ValueError(f"RenderConfig.shading must be one of {SHADINGS}, got {self.shading!r}")
        if self.cull not in ("tiles", "view"):
            raise ValueError(f"RenderConfig.cull must be 'tiles' or 'view', got {self.cull!r}")
        if self.meshes not in MESH_MODES:
            raise ValueError(f"RenderConfig.meshes must be one of {MESH_MODES}, got {self.meshes!r}")
        if self.meshes == "triangles" and self.cull != "tiles":
            raise ValueError('RenderConfig(meshes="triangles") casts through the "tiles" cull only, '
                             f"got cull={self.cull!r}")
        if not float(self.mesh_error) >= 0.0:
            raise ValueError(f"RenderConfig.mesh_error must be >= 0 (metres), got {self.mesh_error}")
        if self.mesh_error and self.meshes != "triangles":
            raise ValueError(f'RenderConfig.mesh_error decimates the meshes\' triangles: it needs meshes="triangles", '
                             f"got meshes={self.meshes!r}")
        if self.transparent_layers not in (1, 2):
            raise ValueError(f"RenderConfig.transparent_layers must be 1 or 2, got {self.transparent_layers}")
        if self.samples not in (None, 1, 4):
            raise ValueError(f"RenderConfig.samples must be None, 1 or 4, got {self.samples}")
        if self.tile is not None and int(self.tile) < 1:
            raise ValueError(f"RenderConfig.tile must be >= 1 or None, got {self.tile}")
        for name in ("step_tests", "planes_per_step"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"RenderConfig.{name} must be >= 1, got {getattr(self, name)}")


    @property
    def tile_size(self) -> int:
        """`tile`, or where it is None the faster side on the default backend (comment above)."""
        if self.tile is not None:
            return int(self.tile)
        return 4 if jax.default_backend() == "cpu" else 8

    @property
    def num_samples(self) -> int:
        if self.samples is not None:
            return int(self.samples)
        return 4 if self.shading == "mujoco" else 1


def renderer_id(config: "RenderConfig") -> tuple[int, str]:
    """(RENDER_VERSION, RENDERER) of the pixels a config makes; datasets and caches store them."""
    # v5: MuJoCo's lighting with several samples shades each sample's hit at the pixel centre.
    # v6: two transparent layers (looks with transparent_layers=2 only).
    centred = config.shading == "mujoco" and config.num_samples > 1
    samples = f"{config.num_samples} samples" + (" shaded at the pixel centre" if centred else "")
    layered = config.transparent_layers > 1
    layers = f", {config.transparent_layers} transparent layers" if layered else ""
    if config.meshes == "triangles":
        version = 6 if layered else 5 if centred else 4
        decimated = f", decimated within {_mm(config.mesh_error)} mm" if config.mesh_error else ""
        return version, (f"gsrl_jax.sim.render v{version} (ray-cast convex proxies and mesh triangles{decimated}, "
                         f"{config.shading} shading, {samples}{layers})")
    if config.shading == "flat" and config.num_samples == 1 and not layered:
        return 2, "gsrl_jax.sim.render v2 (ray-cast convex proxies)"
    version = 6 if layered else 5 if centred else 3
    return version, f"gsrl_jax.sim.render v{version} (ray-cast convex proxies, {config.shading} shading, {samples}{layers})"


def _mm(metres: float) -> str:
    return f"{1e3 * float(metres):g}"


# What the default RenderConfig renders, which is what the data pipeline uses unless a preset
# names another look.
RENDER_VERSION, RENDERER = renderer_id(RenderConfig())

# The fields that change a frame's pixels; the rest (culling, chunking) only change the cost.
LOOK_FIELDS = ("shading", "samples", "meshes", "light_dir", "ambient", "diffuse", "headlight",
               "background_rgb", "opengl_rows", "mesh_error", "transparent_layers")
# Fields a record leaves out at their default, so that the records of looks that existed before
# the field (and the run keys made of them) stay what they were.
_OMITTED_AT_DEFAULT = {"mesh_error": 0.0, "transparent_layers": 1}


def renderer_tag(config: "RenderConfig") -> str:
    """A short file-name tag of the pixels a config makes: "r2" for the default look, else the
    version with the shading, the colour samples and the mesh mode, e.g. "r5-mujoco4-triangles"
    (and the decimation, "r5-mujoco4-triangles1mm")."""
    version, _ = renderer_id(config)
    if version == RENDER_VERSION:  # renderer_id gives the default's version to the default look only
        return f"r{version}"
    decimated = f"{_mm(config.mesh_error)}mm" if config.mesh_error else ""
    layers = f"-{config.transparent_layers}layers" if config.transparent_layers > 1 else ""
    return f"r{version}-{config.shading}{config.num_samples}-{config.meshes}{decimated}{layers}"


def config_from_spec(spec: str) -> "RenderConfig":
    """A look written as "SHADING[:SAMPLES[:MESHES[:LAYERS]]]", e.g. "flat" (the default),
    "mujoco" (MuJoCo's lighting, 4 samples), "mujoco:1", "mujoco:4:triangles" (the meshes' own
    triangles), "mujoco:4:triangles@1" (decimated within 1 mm, RenderConfig.mesh_error) or
    "mujoco:4:triangles@1:2" (two transparent layers, RenderConfig.transparent_layers); an
    empty SAMPLES keeps the shading's own count. Raises ValueError naming the part RenderConfig
    refuses."""
    parts = spec.split(":")
    if not spec or len(parts) > 4:
        raise ValueError(f"render look {spec!r}: expected SHADING[:SAMPLES[:MESHES[:LAYERS]]], "
                         "e.g. 'mujoco:4:triangles'")
    layers = parts[3] if len(parts) > 3 else "1"
    if not layers.isdigit():
        raise ValueError(f"render look {spec!r}: LAYERS must be a number, got {layers!r}")
    samples = parts[1] if len(parts) > 1 else ""
    if samples and not samples.isdigit():
        raise ValueError(f"render look {spec!r}: SAMPLES must be a number, got {samples!r}")
    meshes, _, error_mm = (parts[2] if len(parts) > 2 else "proxies").partition("@")
    try:
        error = float(error_mm) * 1e-3 if error_mm else 0.0
    except ValueError:
        raise ValueError(f"render look {spec!r}: the decimation after '@' must be millimetres, got {error_mm!r}") from None
    return RenderConfig(shading=parts[0], samples=int(samples) if samples else None, meshes=meshes, mesh_error=error,
                        transparent_layers=int(layers))


def look_record(config: "RenderConfig") -> dict:
    """The config's look fields as JSON-ready values (datasets store them, so that whatever
    renders a file's states again draws them the same way)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in
            ((k, getattr(config, k)) for k in LOOK_FIELDS)
            if k not in _OMITTED_AT_DEFAULT or v != _OMITTED_AT_DEFAULT[k]}


def config_from_look(record: dict | None) -> "RenderConfig":
    """The RenderConfig whose look a `look_record` describes (None: the default). Raises
    ValueError for a field RenderConfig does not have or a value it refuses."""
    if not record:
        return RenderConfig()
    unknown = sorted(set(record) - set(LOOK_FIELDS))
    if unknown:
        raise ValueError(f"render look record has fields RenderConfig's look does not: {unknown}")
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in record.items()}
    return RenderConfig(**values)


def scene_mesh_config(config: RenderConfig, base: MeshConfig = MeshConfig()) -> MeshConfig:
    """The MeshConfig whose scene a RenderConfig renders: `base` with the look's decimation."""
    return dataclasses.replace(base, max_error=float(config.mesh_error))


def build_render_scene(mj_model: mujoco.MjModel, config: ProxyConfig = ProxyConfig(),
                       shading: str | None = None, meshes: bool = False,
                       mesh_config: MeshConfig = MeshConfig()) -> RenderScene:
    """`gsrl_jax.sim.proxies.build_render_scene`, plus the shade model (materials, normals, lights,
    textures) when `shading` (default: RenderConfig()'s) is "mujoco": that part takes minutes on a
    CPU (mesh surface sampling), so "flat" scenes do without it; plus, with `meshes`, the visual
    meshes' triangles for RenderConfig(meshes="triangles") (`with_mesh_triangles`)."""
    scene = proxies.build_render_scene(mj_model, config, mesh_only_group=meshes)
    if (shading or RenderConfig().shading) == "mujoco":
        scene = scene.replace(shade=build_shade_model(mj_model, scene.groups))
    if meshes:
        scene = with_mesh_triangles(scene, mj_model, mesh_config)
    return scene


def with_mesh_triangles(scene: RenderScene, mj_model: mujoco.MjModel,
                        mesh_config: MeshConfig = MeshConfig()) -> RenderScene:
    """The scene with its opaque visual meshes' triangle clusters (`gsrl_jax.sim.meshes`); seconds.
    Meshes the proxies leave out are drawn only if the scene has their `mesh_only` group."""
    return scene.replace(meshes=build_mesh_clusters(mj_model, scene.groups, mesh_config))


@struct.dataclass
class Poses:
    """The fields of mjx.Data the renderer reads (an mjx.Data works in its place)."""

    geom_xpos: jax.Array  # (ngeom, 3)
    geom_xmat: jax.Array  # (ngeom, 3, 3) or (ngeom, 9)
    cam_xpos: jax.Array  # (ncam, 3)
    cam_xmat: jax.Array  # (ncam, 3, 3) or (ncam, 9)


def poses_from_mjdata(data: mujoco.MjData) -> Poses:
    """Copy the poses of a MuJoCo C MjData (after mj_forward / mj_kinematics) into a Poses."""
    return Poses(
        geom_xpos=jnp.asarray(data.geom_xpos, jnp.float32),
        geom_xmat=jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3),
        cam_xpos=jnp.asarray(data.cam_xpos, jnp.float32),
        cam_xmat=jnp.asarray(data.cam_xmat, jnp.float32).reshape(-1, 3, 3),
    )


def camera_id(model, camera: int | str) -> int:
    """Model camera id of a name or id; `model` is an MjModel, mjx.Model or RenderScene."""
    ncam = len(model.camera_names) if isinstance(model, RenderScene) else int(model.ncam)
    if isinstance(camera, (int, np.integer)):
        if not 0 <= int(camera) < ncam:
            raise ValueError(f"camera id {camera} out of range: the model has {ncam} cameras")
        return int(camera)
    if isinstance(model, RenderScene):
        names = model.camera_names
    elif isinstance(model, mujoco.MjModel):
        names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in range(ncam))
    else:  # mjx.Model: names are a bytes blob addressed by name_camadr
        blob = bytes(model.names)
        names = tuple(blob[int(a) :].split(b"\0", 1)[0].decode() for a in model.name_camadr)
    if camera not in names:
        raise ValueError(f"camera {camera!r} is not in the model; expected one of {names}")
    return names.index(camera)


def camera_from_pose(cam_xpos, cam_xmat, fovy_deg, height: int, width: int) -> Camera:
    """Camera from MuJoCo's world pose of a camera (columns of cam_xmat: x right, y up, z back)."""
    rot_mj = jnp.asarray(cam_xmat, jnp.float32).reshape(3, 3)
    rot = jnp.asarray(_MJ_TO_CV) @ rot_mj.T  # rows: OpenCV camera axes in world coordinates
    w2c = jnp.eye(4, dtype=jnp.float32).at[:3, :3].set(rot)
    w2c = w2c.at[:3, 3].set(-rot @ jnp.asarray(cam_xpos, jnp.float32))
    K = intrinsics_from_fovy(jnp.asarray(fovy_deg, jnp.float32), height, width)
    return Camera(K=K, world_to_cam=w2c, height=height, width=width)


def camera_params(model, data, camera: int | str, height: int = 84, width: int = 84) -> Camera:
    """Intrinsics (from cam_fovy) and OpenCV extrinsics (from cam_xpos / cam_xmat) of a model camera."""
    cid = camera_id(model, camera)
    return camera_from_pose(data.cam_xpos[cid], data.cam_xmat[cid], model.cam_fovy[cid], height, width)


def arc_cameras(
    center,
    radius: float,
    height: float,
    n: int,
    azimuth_range_deg: tuple[float, float] = (-60.0, 60.0),
    image_height: int = 84,
    image_width: int = 84,
    fovy_deg: float = 45.0,
) -> Camera:
    """n cameras on a horizontal arc of `radius` around `center`, `height` above it, looking at it.

    Azimuth 0 is the +x side of the centre, where robosuite's agentview and frontview cameras
    stand (facing the robot); robosuite's cameras use fovy 45 degrees.
    """
    if n < 1:
        raise ValueError(f"arc_cameras needs n >= 1 cameras, got {n}")
    center = jnp.asarray(center, jnp.float32)
    lo, hi = azimuth_range_deg
    az = jnp.deg2rad(jnp.linspace(lo, hi, n) if n > 1 else jnp.array([(lo + hi) / 2.0]))
    eyes = center + jnp.stack([radius * jnp.cos(az), radius * jnp.sin(az), jnp.full_like(az, height)], -1)
    w2c = jax.vmap(lambda e: look_at(e, center))(eyes).astype(jnp.float32)
    K = jnp.broadcast_to(intrinsics_from_fovy(fovy_deg, image_height, image_width), (n, 3, 3)).astype(jnp.float32)
    return Camera(K=K, world_to_cam=w2c, height=image_height, width=image_width)


def _world_planes(scene: RenderScene, data):
    """Per group: world-frame planes (G, F, 4) from the geom poses in `data`."""
    out = []
    for grp in scene.groups:
        rot = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)[grp.geom]  # (G, 3, 3)
        pos = jnp.asarray(data.geom_xpos, jnp.float32)[grp.geom]  # (G, 3)
        n = jnp.einsum("gij,gfj->gfi", rot, grp.planes[..., :3])
        d = grp.planes[..., 3] + jnp.einsum("gfi,gi->gf", n, pos)
        center = pos + jnp.einsum("gij,gj->gi", rot, grp.center)
        out.append((n, d, center, rot, grp))
    return out


def _nearest_hits(n_c, d_c, visible, rays, near, planes_per_step):
    """Scan polytopes, keep the nearest hit per pixel.

    n_c (C, G, F, 3), d_c (C, G, F) camera-frame planes; visible (C, G) bound-culling mask;
    rays (C, P, 2); near the near clip, a scalar or (C, P, 1). Returns depth (C, P) (inf where
    nothing is hit), polytope index (C, P) and entry-face index (C, P).

    A scan step takes `planes_per_step // F` polytopes; within it the per-plane arithmetic feeds
    reductions over the plane axis, which XLA fuses on GPU (the pixel x plane values stay in
    registers). An explicitly unrolled per-plane loop was tried: 5-20x slower to compile on CPU
    and no faster there.
    """
    C, G, F, _ = n_c.shape
    geom_chunk = max(1, min(G, planes_per_step // F))
    pad = (-G) % geom_chunk
    if pad:
        n_c = jnp.concatenate([n_c, jnp.zeros((C, pad, F, 3), n_c.dtype)], axis=1)
        d_c = jnp.concatenate([d_c, jnp.ones((C, pad, F), d_c.dtype)], axis=1)
        visible = jnp.concatenate([visible, jnp.zeros((C, pad), bool)], axis=1)
    steps = (G + pad) // geom_chunk
    # Scan over the leading axis: (steps, C, chunk, ...)
    xs = (
        jnp.moveaxis(n_c.reshape(C, steps, geom_chunk, F, 3), 1, 0),
        jnp.moveaxis(d_c.reshape(C, steps, geom_chunk, F), 1, 0),
        jnp.moveaxis(visible.reshape(C, steps, geom_chunk), 1, 0),
        jnp.arange(steps * geom_chunk, dtype=jnp.int32).reshape(steps, geom_chunk),
    )
    x = rays[..., 0][:, :, None, None]  # (C, P, 1, 1)
    y = rays[..., 1][:, :, None, None]

    def step(carry, chunk):
        best_t, best_g, best_f = carry
        n, d, vis, ids = chunk  # (C, k, F, 3), (C, k, F), (C, k), (k,)
        den = n[:, None, ..., 0] * x + n[:, None, ..., 1] * y + n[:, None, ..., 2]  # (C, P, k, F)
        t = d[:, None] / den
        entry = jnp.where(den < 0, t, -jnp.inf)
        exit_ = jnp.where(den > 0, t, jnp.inf)
        # A plane parallel to the ray with the ray outside it rules the polytope out.
        outside = (den == 0) & (d[:, None] < 0)
        t_in = jnp.max(entry, axis=-1)  # (C, P, k)
        f_in = jnp.argmax(entry, axis=-1).astype(jnp.int32)
        t_out = jnp.min(exit_, axis=-1)
        hit = (t_in <= t_out) & (t_in > near) & ~jnp.any(outside, axis=-1) & vis[:, None, :]
        t_hit = jnp.where(hit, t_in, jnp.inf)
        k_best = jnp.argmin(t_hit, axis=-1)  # (C, P)
        t_k = jnp.min(t_hit, axis=-1)
        f_k = jnp.take_along_axis(f_in, k_best[..., None], axis=-1)[..., 0]
        closer = t_k < best_t
        return (
            jnp.where(closer, t_k, best_t),
            jnp.where(closer, ids[k_best], best_g),
            jnp.where(closer, f_k, best_f),
        ), None

    P = rays.shape[1]
    init = (
        jnp.full((C, P), jnp.inf, jnp.float32),
        jnp.full((C, P), -1, jnp.int32),
        jnp.zeros((C, P), jnp.int32),
    )
    (t, g, f), _ = jax.lax.scan(step, init, xs)
    return t, g, f


def _merge(best, new):
    """Nearest of two (t, g, f) hit sets; ties keep `best` (the earlier group)."""
    if best is None:
        return new
    closer = new[0] < best[0]
    return tuple(jnp.where(closer, a, b) for a, b in zip(new, best))


def _no_hits(shape):
    return jnp.full(shape, jnp.inf), jnp.full(shape, -1, jnp.int32), jnp.zeros(shape, jnp.int32)


def _view_visible(c_cam, radius, half_angle, near):
    """(C, G) mask: the bounding sphere meets the cone of all the view's rays, past the near clip."""
    dist = jnp.linalg.norm(c_cam, axis=-1)
    # A sphere meets a cone iff its centre's angle off the axis, less the cone's half-angle, is
    # at most asin(r / dist).
    off_axis = jnp.arccos(jnp.clip(c_cam[..., 2] / jnp.maximum(dist, 1e-9), -1.0, 1.0))
    reach = jnp.arcsin(jnp.clip(radius / jnp.maximum(dist, 1e-9), 0.0, 1.0))
    return ((dist <= radius) | (off_axis - half_angle[:, None] <= reach)) & (c_cam[..., 2] + radius > near)


def _cast_view(scene, n_all, rays, config, offsets, near=None, opaque_only=False, transparent_only=False):
    """The "view" cull: every ray against every polytope of the view, in scanned chunks.
    near, opaque_only, transparent_only: as in `_cast_tiles`."""
    C, P = rays.shape[:2]
    half_angle = jnp.arctan(jnp.max(jnp.linalg.norm(rays, axis=-1), axis=-1))  # (C,)
    near_px = jnp.full((C, P), scene.near_depth) if near is None else jnp.maximum(near, scene.near_depth)

    def cast_set(rays_part, near_part, transparent):
        best = None
        for i, ((n_c, d_c, c_cam, _, _), grp) in enumerate(zip(n_all, scene.groups)):
            if grp.transparent != transparent or grp.mesh_only:
                continue
            vis = _view_visible(c_cam, grp.radius[None], half_angle, scene.near_depth)
            t, g, f = _nearest_hits(n_c, d_c, vis, rays_part, near_part[..., None], config.planes_per_step)
            best = _merge(best, (t, jnp.where(g >= 0, g + offsets[i], -1), f))
        return _no_hits(rays_part.shape[:2]) if best is None else best

    def cast(part):
        rays_part, near_part = part
        opaque = _no_hits(rays_part.shape[:2]) if transparent_only else cast_set(rays_part, near_part, False)
        return opaque + (_no_hits(rays_part.shape[:2]) if opaque_only else cast_set(rays_part, near_part, True))

    chunk = config.pixel_chunk
    if chunk is None or chunk >= P:
        return cast((rays, near_px))
    pad = (-P) % chunk
    rays_p = jnp.concatenate([rays, jnp.zeros((C, pad, 2), rays.dtype)], 1)
    near_p = jnp.concatenate([near_px, jnp.full((C, pad), scene.near_depth)], 1)
    parts = (jnp.moveaxis(rays_p.reshape(C, -1, chunk, 2), 1, 0), jnp.moveaxis(near_p.reshape(C, -1, chunk), 1, 0))
    hits = jax.lax.map(cast, parts)
    return tuple(jnp.moveaxis(a, 0, 1).reshape(C, -1)[:, :P] for a in hits)


def _tile_layout(H: int, W: int, tile: int):
    """Static pixel indices (T, Q) of each tile (edge pixels repeated to fill the border tiles)."""
    th, tw = -(-H // tile), -(-W // tile)
    rows = np.minimum(np.arange(th * tile), H - 1)
    cols = np.minimum(np.arange(tw * tile), W - 1)
    flat = rows[:, None] * W + cols[None, :]  # (th*tile, tw*tile) flat pixel index
    return flat.reshape(th, tile, tw, tile).transpose(0, 2, 1, 3).reshape(th * tw, tile * tile)


# Widening of each tile's ray bounds (x, y at depth 1): float32 rounding is ~1e-7 there.
_RAY_MARGIN = 1e-5


def _tile_visible(c_cam, box_axes, half, radius, lo, hi, near):
    """(C, T, G) mask: polytope g may be hit by a ray of tile t (conservative).

    A tile's rays (x, y, 1) lie in the pyramid lo <= (x, y) <= hi, the intersection of four
    half-spaces n . p >= 0 through the camera, n = +-(e_u - b e_z) for u in {x, y} and b its
    bound. The polytope lies in its bounding box and in its bounding sphere, so its largest
    n . p is at most the centre's value plus the smaller of their support radii; if that is
    negative for any side, no ray of the tile meets it. Its depth must also pass the near clip
    somewhere. Written elementwise so that XLA fuses it into the reductions.
    """
    az = box_axes[:, None, :, 2, :]  # (C, 1, G, 3) z components of the box axes
    cz = c_cam[:, None, :, 2]  # (C, 1, G)
    ok = None
    for u in (0, 1):
        au = box_axes[:, None, :, u, :]
        cu = c_cam[:, None, :, u]
        for sign, bound in ((1.0, lo[..., u]), (-1.0, hi[..., u])):
            b = bound[..., None]  # (C, T, 1)
            box = jnp.sum(jnp.abs(au - b[..., None] * az) * half, axis=-1)
            ball = jnp.sqrt(1.0 + b * b) * radius
            side = sign * (cu - b * cz) + jnp.minimum(box, ball) >= 0
            ok = side if ok is None else ok & side
    z_far = c_cam[..., 2] + jnp.minimum(jnp.sum(jnp.abs(box_axes[:, :, 2, :]) * half, -1), radius)
    if jnp.ndim(near) == 0:
        return ok & (z_far > near)[:, None]
    return ok & (z_far[:, None, :] > near[..., None])  # near (C, T): each tile's nearest allowed depth


def _pairs_per_step(C: int, T: int, Q: int, G: int, F: int, step_tests: int) -> int:
    return max(1, min(C * T * G, step_tests // (Q * F)))


def _pair_nearest_hits(n_c, d_c, vis, rays_t, near, step_tests):
    """Nearest hit per pixel, testing each tile's pixels against its visible polytopes only.

    n_c (C, G, F, 3), d_c (C, G, F) camera-frame planes; vis (C, T, G) from `_tile_visible`;
    rays_t (C, T, Q, 2) the tiles' pixels; near the near clip, a scalar or per pixel (C, T, Q). The
    visible (camera, tile, polytope) pairs are compacted into a fixed-size list (`jnp.nonzero` with
    size C*T*G) and a while loop casts S = step_tests // (Q F) pairs per step until the list is used
    up, so the work follows the number of visible pairs, not tiles x polytopes; under vmap the loop
    runs for the env with the most pairs. Per step the largest value set is S x Q x F (fused into
    the reductions where XLA can), and hits land in the tiles by scatter-min. Among equally near
    hits the lowest polytope index wins, as in `_nearest_hits`' ordered scan, so both give the same
    result.
    Returns depth (C, T, Q) (inf: no hit), group-local polytope index (-1: none), entry face.
    """
    C, G, F, _ = n_c.shape
    T, Q = rays_t.shape[1:3]
    n_f = n_c.reshape(C * G, F, 3)
    d_f = d_c.reshape(C * G, F)

    def cast(local, poly, r, near_q):
        n = n_f[poly][:, None]  # (S, 1, F, 3)
        d = d_f[poly][:, None]  # (S, 1, F)
        den = n[..., 0] * r[..., 0:1] + n[..., 1] * r[..., 1:2] + n[..., 2]  # (S, Q, F)
        t = d / den
        entry = jnp.where(den < 0, t, -jnp.inf)
        exit_ = jnp.where(den > 0, t, jnp.inf)
        outside = (den == 0) & (d < 0)
        t_in = jnp.max(entry, axis=-1)  # (S, Q)
        f_in = jnp.argmax(entry, axis=-1).astype(jnp.int32)
        t_out = jnp.min(exit_, axis=-1)
        hit = (t_in <= t_out) & (t_in > near_q) & ~jnp.any(outside, axis=-1)
        return t_in, f_in, hit

    return _pairs_loop(vis, rays_t, near, _pairs_per_step(C, T, Q, G, F, step_tests), cast)


def _pairs_loop(vis, rays_t, near, S, cast):
    """The compacted pair loop of `_pair_nearest_hits` around an intersection kernel.

    vis (C, T, G) visible (camera, tile, primitive) pairs; cast(local (S,), poly (S,) camera * G +
    local, rays (S, Q, 2), near (S, Q) or scalar) -> (t (S, Q), face (S, Q) int32, hit (S, Q)).
    Returns the nearest hits (C, T, Q): depth (inf: none), primitive index (-1: none), face.
    """
    C, T, G = vis.shape
    Q = rays_t.shape[2]
    total = C * T * G
    count = jnp.sum(vis, dtype=jnp.int32)
    (pairs,) = jnp.nonzero(vis.reshape(-1), size=total + (-total) % S, fill_value=0)
    pairs = pairs.astype(jnp.int32)
    rays_f = rays_t.reshape(C * T, Q, 2)
    near_f = None if jnp.ndim(near) == 0 else near.reshape(C * T, Q)

    def body(state):
        s, best_t, best_g, best_f = state
        pair = jax.lax.dynamic_slice_in_dim(pairs, s * S, S)  # (S,) flat (camera, tile, primitive)
        valid = s * S + jnp.arange(S) < count
        tile = pair // G  # camera * T + tile
        local = pair % G
        poly = (pair // (T * G)) * G + local  # camera * G + primitive
        near_q = near if near_f is None else near_f[tile]
        t_in, f_in, hit = cast(local, poly, rays_f[tile], near_q)
        hit = hit & valid[:, None]
        t_hit = jnp.where(hit, t_in, jnp.inf)
        # Nearest per pixel among this step's pairs, then the lowest index among ties, then its face.
        step_t = jnp.full((C * T, Q), jnp.inf).at[tile].min(t_hit)
        tie = hit & (t_hit == step_t[tile])
        step_g = jnp.full((C * T, Q), G, jnp.int32).at[tile].min(jnp.where(tie, local[:, None], G))
        own = tie & (local[:, None] == step_g[tile])
        step_f = jnp.zeros((C * T, Q), jnp.int32).at[tile].max(jnp.where(own, f_in, 0))
        step_t, step_g, step_f = (a.reshape(C, T, Q) for a in (step_t, step_g, step_f))
        closer = (step_g < G) & ((step_t < best_t) | ((step_t == best_t) & (step_g < best_g)))
        return (
            s + 1,
            jnp.where(closer, step_t, best_t),
            jnp.where(closer, step_g, best_g),
            jnp.where(closer, step_f, best_f),
        )

    init = (jnp.int32(0),) + _no_hits((C, T, Q))
    _, t, g, f = jax.lax.while_loop(lambda st: st[0] * S < count, body, init)
    return t, g, f


def _pair_triangle_hits(mc, axes, origin, vis, rays_t, near, step_tests):
    """Nearest front-facing triangle hit per pixel over the visible (camera, tile, cluster) pairs.

    mc the scene's MeshClusters (N clusters of K triangles); axes (C, N, 3, 3) camera-from-geom
    rotations of the clusters; origin (C, N, 3) the camera's position in each cluster's geom
    frame; vis (C, T, N); rays_t, near as in `_pair_nearest_hits`. A pixel's ray is
    r = (x, y, 1) in the camera frame, so in the geom frame its direction is axes^T r and each of
    Moller-Trumbore's ray-dependent terms (`gsrl_jax.sim.meshes.ray_triangle`) is r . (axes w) for a
    vector w of the triangle and the origin: three dot products per ray and triangle, and the ray
    parameter is the depth along the optical axis. Returns depth (C, T, Q), cluster index (-1:
    none) and the triangle's index in its cluster.
    """
    C, N = axes.shape[:2]
    T, Q = rays_t.shape[1:3]
    K = mc.tri.shape[1]
    axes_f = axes.reshape(C * N, 3, 3)
    origin_f = origin.reshape(C * N, 3)

    def cast(local, poly, r, near_q):
        tri = mc.tri[local]  # (S, K, 3, 3)
        v0, e1, e2 = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
        tvec = origin_f[poly][:, None] - v0  # (S, K, 3)
        qvec = jnp.cross(tvec, e1)
        t_num = jnp.sum(e2 * qvec, -1)  # (S, K)
        a = axes_f[poly]  # (S, 3, 3)
        # Camera-frame coefficient vectors of det = r . (e2 x e1), u det = r . (e2 x tvec),
        # v det = r . qvec.
        w_det, w_u, w_v = (jnp.einsum("sij,skj->ski", a, w)
                           for w in (jnp.cross(e2, e1), jnp.cross(e2, tvec), qvec))

        def dot(w):  # (S, Q, K)
            return (r[..., 0:1] * w[:, None, :, 0] + r[..., 1:2] * w[:, None, :, 1]) + w[:, None, :, 2]

        det, u, v = dot(w_det), dot(w_u), dot(w_v)
        near_k = near_q if jnp.ndim(near_q) == 0 else near_q[..., None]
        hit = (det > 0) & (u >= 0) & (v >= 0) & (u + v <= det) & (t_num[:, None] > near_k * det)
        t = jnp.where(hit, t_num[:, None] / jnp.where(det > 0, det, 1.0), jnp.inf)
        k_best = jnp.argmin(t, axis=-1).astype(jnp.int32)
        t_k = jnp.min(t, axis=-1)
        return t_k, k_best, jnp.isfinite(t_k)

    S = max(1, min(C * T * N, step_tests // (Q * K)))
    return _pairs_loop(vis, rays_t, near, S, cast)


def _mesh_geometry(mc, data, rot, trans):
    """Per camera and cluster: camera-from-geom rotations (C, N, 3, 3), the camera's position in
    the geom frame (C, N, 3) and the bounding-box centre in the camera frame (C, N, 3)."""
    R = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)[mc.geom]  # (N, 3, 3)
    x = jnp.asarray(data.geom_xpos, jnp.float32)[mc.geom]
    axes = jnp.einsum("cij,njk->cnik", rot, R)
    eye = -jnp.einsum("cji,cj->ci", rot, trans)  # rot is orthogonal (a mirror's too)
    origin = jnp.einsum("nji,cnj->cni", R, eye[:, None] - x[None])
    c_cam = jnp.einsum("cij,nj->cni", rot, x + jnp.einsum("nij,nj->ni", R, mc.center)) + trans[:, None]
    return axes, origin, c_cam


def _tiles(rays, H: int, W: int, tile: int):
    """Static tile layout (T, Q), the tiles' rays (C, T, Q, 2) and their bounds lo, hi (C, T, 2)."""
    layout = _tile_layout(H, W, tile)
    rays_t = rays[:, layout]
    # Ray bounds at depth 1, widened to cover float32 rounding of the side planes.
    return layout, rays_t, jnp.min(rays_t, axis=2) - _RAY_MARGIN, jnp.max(rays_t, axis=2) + _RAY_MARGIN


def _cast_tiles(scene, n_all, rays, H, W, config, offsets, near=None, opaque_only=False, meshes=None,
                transparent_only=False):
    """The "tiles" cull: each tile casts against the polytopes its pyramid of rays may meet.

    near: None (the scene's near clip) or per pixel (C, P), nothing at or before it is hit (a
    tile culls the polytopes wholly nearer than its pixels' smallest). opaque_only: the
    transparent layer's hits come back empty; transparent_only: the opaque ones do (the second
    transparent layer's cast). meshes: None, or `_mesh_geometry`'s output for
    scene.meshes: the polytopes of those meshes are left out and their triangles cast instead;
    a triangle hit's face is -1 - its index in scene.meshes.tri flattened to (N * K, 3, 3)."""
    C, P = rays.shape[:2]
    layout, rays_t, lo, hi = _tiles(rays, H, W, config.tile_size)
    if near is None:
        near_px = near_tile = scene.near_depth
    else:
        near_px = jnp.maximum(near[:, layout], scene.near_depth)  # (C, T, Q)
        near_tile = jnp.min(near_px, axis=-1)

    def cast_set(transparent):
        best = None
        for i, ((n_c, d_c, c_cam, box_axes, _), grp) in enumerate(zip(n_all, scene.groups)):
            if grp.transparent != transparent or grp.mesh_only:
                continue
            vis = _tile_visible(c_cam, box_axes, grp.half, grp.radius, lo, hi, near_tile)
            if meshes is not None:
                vis = vis & ~scene.meshes.replaced[offsets[i] : offsets[i + 1]]
            t, g, f = _pair_nearest_hits(n_c, d_c, vis, rays_t, near_px, config.step_tests)
            best = _merge(best, (t, jnp.where(g >= 0, g + offsets[i], -1), f))
        if meshes is not None and not transparent:
            mc = scene.meshes
            axes, origin, c_mesh = meshes
            vis = _tile_visible(c_mesh, axes, mc.half, mc.radius, lo, hi, near_tile)
            t, g, k = _pair_triangle_hits(mc, axes, origin, vis, rays_t, near_px, config.step_tests)
            gi = jnp.maximum(g, 0)
            best = _merge(best, (t, jnp.where(g >= 0, mc.poly[gi], -1),
                                 jnp.where(g >= 0, -1 - (gi * mc.tri.shape[1] + k), 0)))
        return _no_hits(rays_t.shape[:3]) if best is None else best

    if opaque_only and transparent_only:
        raise ValueError("_cast_tiles: opaque_only and transparent_only exclude each other")
    opaque = _no_hits(rays_t.shape[:3]) if transparent_only else cast_set(False)
    hits = opaque + (_no_hits(rays_t.shape[:3]) if opaque_only else cast_set(True))
    # Back to (C, P): each pixel's first place in the tiles (border repeats dropped).
    first = np.full(P, -1)
    flat = layout.reshape(-1)
    first[flat[::-1]] = np.arange(flat.size)[::-1]
    return tuple(a.reshape(C, -1)[:, first] for a in hits)


def _cast(scene, n_all, rays, H, W, config, offsets, near=None, meshes=None, opaque_only=False, transparent_only=False):
    """The cast `config.cull` names: `_cast_tiles`, or `_cast_view` (which draws no triangles:
    RenderConfig refuses meshes="triangles" with it)."""
    if config.cull == "tiles":
        return _cast_tiles(scene, n_all, rays, H, W, config, offsets, near, opaque_only=opaque_only, meshes=meshes,
                           transparent_only=transparent_only)
    return _cast_view(scene, n_all, rays, config, offsets, near, opaque_only=opaque_only,
                      transparent_only=transparent_only)


def _camera_geometry(scene: RenderScene, data, cams: Camera):
    """Pixel rays (C, P, 2) at depth 1, world-to-camera rotations (C, 3, 3), and per group the
    camera-frame planes n (C, G, F, 3), d (C, G, F), bound centres (C, G, 3), box axes
    (C, G, 3, 3) and world-frame normals padded to the largest plane count."""
    H, W = cams.height, cams.width
    uv = pixel_centers(H, W, jnp.float32).reshape(-1, 2)  # (P, 2)
    k_inv = jnp.linalg.inv(cams.K.astype(jnp.float32))  # (C, 3, 3)
    homog = jnp.concatenate([uv, jnp.ones_like(uv[:, :1])], -1)
    dirs = jnp.einsum("cij,pj->cpi", k_inv, homog)
    rays = dirs[..., :2] / dirs[..., 2:]  # (C, P, 2) camera-frame (x, y) at depth 1
    rot = cams.world_to_cam[:, :3, :3].astype(jnp.float32)
    trans = cams.world_to_cam[:, :3, 3].astype(jnp.float32)
    groups = _world_planes(scene, data)
    fmax = max(g[0].shape[1] for g in groups)
    n_all = []
    for n_w, d_w, center, geom_rot, grp in groups:
        n_c = jnp.einsum("cij,gfj->cgfi", rot, n_w)  # (C, G, F, 3)
        d_c = d_w[None] + jnp.einsum("cgfi,ci->cgf", n_c, trans)
        c_cam = jnp.einsum("cij,gj->cgi", rot, center) + trans[:, None]  # bound centres, camera frame
        box_axes = jnp.einsum("cij,gjk->cgik", rot, geom_rot)  # columns: box axes, camera frame
        pad_f = fmax - n_c.shape[2]
        if pad_f:  # same plane count everywhere for the final normal gather only
            n_pad = jnp.concatenate([n_w, jnp.zeros(n_w.shape[:1] + (pad_f, 3), n_w.dtype)], 1)
        else:
            n_pad = n_w
        n_all.append((n_c, d_c, c_cam, box_axes, n_pad))
    return rays, rot, n_all


def render_views(scene: RenderScene, data, cams: Camera, config: RenderConfig = RenderConfig()):
    """Render a batch of C cameras of one state.

    `cams` is a Camera whose K is (C, 3, 3) and world_to_cam (C, 4, 4). Returns
    rgb uint8 (C, H, W, 3), depth float32 metres along the optical axis (C, H, W)
    (`scene.background_depth` where nothing is hit) and segmentation int32 (C, H, W), the
    MuJoCo body id of the visible geom or -1. vmap it over a batch of `data`.

    With `config.samples` = 4 the colour is the mean of four casts at the sample points of 4x
    multisampling (`_MSAA4`), as robosuite's offscreen buffer resolves it. Depth and labels stay
    one sample at the pixel centre; a caller that keeps only rgb does not pay for that cast (XLA
    drops it).
    """
    if cams.K.ndim != 3:
        raise ValueError(f"render_views expects a batch of cameras with K of shape (C, 3, 3), got {cams.K.shape}")
    if config.num_samples == 1:
        color, depth, seg = _render_views(scene, data, cams, config)
    else:
        color = 0.0
        K0 = cams.K.astype(jnp.float32)
        for ox, oy in _MSAA4:
            # The pixel centre's ray moves to the sample: shift the principal point the other way.
            K = K0.at[:, 0, 2].add(0.5 - ox).at[:, 1, 2].add(0.5 - oy)
            shifted = Camera(K=K, world_to_cam=cams.world_to_cam, height=cams.height, width=cams.width)
            # Multisampling shades once per pixel and primitive, at the pixel centre: the sample
            # finds the primitive, the centre's ray (this shift back) gives the shading point.
            centre = jnp.stack([(0.5 - ox) / K0[:, 0, 0], (0.5 - oy) / K0[:, 1, 1]], -1)
            color = color + _render_views(scene, data, shifted, config, centre)[0] / len(_MSAA4)
        _, depth, seg = _render_views(scene, data, cams, config)
    rgb = jnp.round(color * 255.0).astype(jnp.uint8)
    if config.opengl_rows:
        rgb, depth, seg = rgb[:, ::-1], depth[:, ::-1], seg[:, ::-1]
    return rgb, depth, seg


def _render_views(scene: RenderScene, data, cams: Camera, config: RenderConfig, centre_shift=None):
    """render_views at one sample per pixel, colour as float in [0, 1], rows top-first.
    centre_shift (C, 2): with shading "mujoco", a hit is shaded where the ray through
    (x, y) + centre_shift (camera frame, z = 1) meets the plane of the face the ray (x, y) hit,
    as a multisampled pixel is shaded at its centre (None: at the hit itself)."""
    H, W = cams.height, cams.width
    C = cams.K.shape[0]
    rays, rot, n_all = _camera_geometry(scene, data, cams)
    rgb_all = [grp.rgb for grp in scene.groups]
    body_all = [grp.body for grp in scene.groups]
    offsets = [int(o) for o in np.cumsum([0] + [int(grp.geom.shape[0]) for grp in scene.groups])]
    triangles = config.meshes == "triangles"
    if triangles and scene.meshes is None:
        raise ValueError('RenderConfig(meshes="triangles") needs a scene built with '
                         'gsrl_jax.sim.render.build_render_scene(model, meshes=True) (or with_mesh_triangles)')
    if triangles and scene.meshes.max_error != float(config.mesh_error):
        raise ValueError(f"RenderConfig.mesh_error={config.mesh_error} but the scene's meshes were decimated with "
                         f"MeshConfig.max_error={scene.meshes.max_error}: build the scene with "
                         f"build_render_scene(..., mesh_config=scene_mesh_config(config))")
    trans = cams.world_to_cam[:, :3, 3].astype(jnp.float32)
    mesh_geo = _mesh_geometry(scene.meshes, data, rot, trans) if triangles else None
    t, g, f, t_tr, g_tr, f_tr = _cast(scene, n_all, rays, H, W, config, offsets, meshes=mesh_geo)

    normals_w = jnp.concatenate([a[-1] for a in n_all], 0)  # (Gtot, Fmax, 3)
    geom_tab = jnp.concatenate([grp.geom for grp in scene.groups], 0)
    geom_xmat = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)
    geom_xpos = jnp.asarray(data.geom_xpos, jnp.float32)

    def triangle(f):
        """Hit triangle (rows v0, e1, e2) and corner normals, geom frame, of faces f < 0."""
        ti = jnp.maximum(-1 - f, 0)
        return (scene.meshes.tri.reshape(-1, 3, 3)[ti], scene.meshes.normals.reshape(-1, 3, 3)[ti])

    def triangle_uv(f):
        """Corner texture coordinates (..., 3, 2) and texture units per metre (...,) of the hit
        triangles; zeros where f is no triangle."""
        ti = jnp.maximum(-1 - f, 0)
        ok = f < 0
        uv = jnp.where(ok[..., None, None], scene.meshes.uv.reshape(-1, 3, 2)[ti], 0.0)
        return uv, jnp.where(ok, scene.meshes.uv_density.reshape(-1)[ti], 0.0)

    def face_normal(g, f):
        """World-frame outward normal of the hit face: a polytope's plane, or a triangle's."""
        gi = jnp.maximum(g, 0)
        if not triangles:
            return normals_w[gi, f]
        tri, _ = triangle(f)
        n_l = jnp.cross(tri[..., 1, :], tri[..., 2, :])
        n_l = n_l / jnp.maximum(jnp.linalg.norm(n_l, axis=-1, keepdims=True), 1e-20)
        n_t = jnp.einsum("cpij,cpj->cpi", geom_xmat[geom_tab[gi]], n_l)
        return jnp.where((f < 0)[..., None], n_t, normals_w[gi, jnp.maximum(f, 0)])
    rgb_tab = jnp.concatenate(rgb_all, 0)
    body_tab = jnp.concatenate(body_all, 0)
    alpha_tab = jnp.concatenate([grp.alpha for grp in scene.groups], 0)
    light = jnp.asarray(config.light_dir, jnp.float32)
    light = light / jnp.linalg.norm(light)
    view_w = jnp.einsum("cji,cpj->cpi", rot, jnp.concatenate([rays, jnp.ones_like(rays[..., :1])], -1))
    view_w = view_w / jnp.linalg.norm(view_w, axis=-1, keepdims=True)

    def shaded_flat(g, f):
        gi = jnp.maximum(g, 0)
        normal = face_normal(g, f)  # (C, P, 3) world-frame outward normal of the entry face
        shade = (
            config.ambient
            + config.diffuse * jnp.maximum(normal @ light, 0.0)
            + config.headlight * jnp.abs(jnp.sum(normal * view_w, -1))
        )
        return jnp.clip(rgb_tab[gi] * shade[..., None], 0.0, 1.0)

    if config.shading == "mujoco":
        if scene.shade is None:
            raise ValueError('RenderConfig(shading="mujoco") needs a scene built with '
                             'gsrl_jax.sim.render.build_render_scene(model, shading="mujoco")')
        eye = -jnp.einsum("cji,cj->ci", rot, cams.world_to_cam[:, :3, 3].astype(jnp.float32))  # (C, 3)
        forward = rot[:, 2, :]  # OpenCV +z, world frame
        focal = cams.K[:, 0, 0].astype(jnp.float32)

        def shade_view(g, f, t, rot_v, eye_v, rgb_scale=1.0):
            """MuJoCo's lighting of the hits (g, f, t) of rays cast from a camera at eye_v with
            world-to-camera rotation rot_v (the view's own, or its mirror image); the headlight
            stays along the view's `forward`."""
            gi = jnp.maximum(g, 0)
            ray_w = jnp.einsum("cji,cpj->cpi", rot_v, jnp.concatenate([rays, jnp.ones_like(rays[..., :1])], -1))
            depth_t = jnp.where(jnp.isfinite(t), t, 0.0)
            p_w = eye_v[:, None] + depth_t[..., None] * ray_w
            n_face = face_normal(g, f)
            if centre_shift is not None:
                ray_c = jnp.einsum("cji,cpj->cpi", rot_v, jnp.concatenate(
                    [rays + centre_shift[:, None, :], jnp.ones_like(rays[..., :1])], -1))
                den = jnp.sum(n_face * ray_c, -1)
                t_c = jnp.sum(n_face * (p_w - eye_v[:, None]), -1) / jnp.where(jnp.abs(den) < 1e-9, 1e-9, den)
                # A plane seen edge-on puts the centre's crossing far off; there the sample's own
                # hit stands in (a quarter of a pixel away).
                usable = (t_c > 0.5 * depth_t) & (t_c < 2.0 * depth_t)
                depth_t = jnp.where(usable, t_c, depth_t)
                ray_w = jnp.where(usable[..., None], ray_c, ray_w)
                p_w = eye_v[:, None] + depth_t[..., None] * ray_w
            geom = geom_tab[gi]
            R = geom_xmat[geom]  # (C, P, 3, 3)
            x = geom_xpos[geom]
            p_l = jnp.einsum("cpji,cpj->cpi", R, p_w - x)
            face_l = jnp.einsum("cpji,cpj->cpi", R, n_face)
            n_l = shading_normals(scene.shade.surfaces, gi, p_l, face_l, jnp.einsum("cpji,cpj->cpi", R, ray_w))
            n_w = jnp.einsum("cpij,cpj->cpi", R, n_l)
            # Metres of surface per pixel step, for the texture's mip level: OpenGL's level uses
            # the longer of the surface steps of one pixel right and one pixel down, (t / f)
            # (e - ray (n.e) / (n.ray)) for the camera axis e on the face plane n.
            n_ray = jnp.sum(n_face * ray_w, -1, keepdims=True)
            n_ray = jnp.where(jnp.abs(n_ray) < 1e-3, jnp.where(n_ray < 0, -1e-3, 1e-3), n_ray)

            def pixel_step(axis):
                e = rot_v[:, axis][:, None]  # (C, 1, 3) camera axis, world frame
                return jnp.linalg.norm(e - ray_w * jnp.sum(n_face * e, -1, keepdims=True) / n_ray, axis=-1)

            footprint = depth_t / focal[:, None] * jnp.maximum(pixel_step(0), pixel_step(1))
            uv = uv_density = None
            if triangles:
                tri, corner_n = triangle(f)
                bary = barycentric(tri, p_l)  # (C, P, 3)
                tri_uv, uv_density = triangle_uv(f)
                uv = jnp.einsum("cpj,cpjk->cpk", bary, tri_uv)
            tex = sample_texture(scene.shade.textures, gi, p_l, footprint, scene.shade.surfaces.tex_mean[gi],
                                 uv, uv_density)
            lit = light_surface(scene.shade.lights, scene.shade.surfaces, gi, p_w, n_w,
                                eye_v[:, None], forward[:, None], tex, rgb_scale=rgb_scale)
            if not triangles:
                return lit
            # A triangle is lit at its corners, with their normals, and the colour interpolated
            # over it (OpenGL's fixed-function Gouraud shading; the texture modulates per pixel).
            # Measured on Lift at 84 px (4 states): the hand camera 1.10/255 and 31.0 dB this way,
            # 1.29/255 and 29.9 dB lit per pixel with the interpolated normal.
            corners = tri[..., 0:1, :] + jnp.concatenate([jnp.zeros_like(tri[..., :1, :]), tri[..., 1:, :]], -2)
            gouraud = 0.0
            for j in range(3):
                pj = jnp.einsum("cpij,cpj->cpi", R, corners[..., j, :]) + x
                nj = jnp.einsum("cpij,cpj->cpi", R, corner_n[..., j, :])
                gouraud = gouraud + bary[..., j : j + 1] * light_surface(
                    scene.shade.lights, scene.shade.surfaces, gi, pj, nj, eye_v[:, None], forward[:, None],
                    jnp.ones_like(tex), rgb_scale=rgb_scale)
            return jnp.where((f < 0)[..., None], jnp.clip(gouraud * tex, 0.0, 1.0), lit)

        def shaded(g, f, t):  # noqa: F811  (MuJoCo's lighting replaces the flat look)
            return shade_view(g, f, t, rot, eye)
    else:
        def shaded(g, f, t):
            return shaded_flat(g, f)

    hit = g >= 0
    background = jnp.asarray(config.background_rgb, jnp.float32) / 255.0
    color = jnp.where(hit[..., None], shaded(g, f, t), background)
    if config.shading == "mujoco" and scene.shade.mirror_geom >= 0:
        color = _add_reflection(scene, data, cams, config, rays, rot, eye, offsets, g, f, color,
                                face_normal, geom_tab, shade_view)
    # The transparent layers in front of the opaque hit: alpha-blend them, and label the nearest.
    front = (g_tr >= 0) & (t_tr < t)
    a = jnp.where(front, alpha_tab[jnp.maximum(g_tr, 0)], 0.0)[..., None]
    if config.transparent_layers == 1:
        if config.shading == "mujoco":
            # mjr_render draws the transparent geoms twice, front to back and then back to
            # front, each time blended with alpha a: one layer shows with alpha 1 - (1 - a)^2.
            a = 1.0 - (1.0 - a) ** 2
        color = a * shaded(g_tr, f_tr, t_tr) + (1.0 - a) * color
    else:
        # The next transparent hit beyond the first (a polytope entered at t_tr is not entered
        # again beyond it), and in front of the opaque one.
        beyond = jnp.where(front, t_tr + _LAYER_GAP, jnp.inf)
        t_2, g_2, f_2 = _cast(scene, n_all, rays, H, W, config, offsets, beyond, meshes=mesh_geo,
                              transparent_only=True)[3:]
        a_2 = jnp.where((g_2 >= 0) & (t_2 < t), alpha_tab[jnp.maximum(g_2, 0)], 0.0)[..., None]
        near_rgb, far_rgb = shaded(g_tr, f_tr, t_tr), shaded(g_2, f_2, t_2)
        # mjr_render's order (measured on two coloured layers, tests/test_render_transparent_layers.py):
        # near, far, then far, near again. The flat look blends once, back to front.
        order = ((near_rgb, a), (far_rgb, a_2), (far_rgb, a_2), (near_rgb, a)) if config.shading == "mujoco" \
            else ((far_rgb, a_2), (near_rgb, a))
        for layer_rgb, layer_a in order:
            color = layer_a * layer_rgb + (1.0 - layer_a) * color
    depth = jnp.where(hit, t, scene.background_depth).astype(jnp.float32).reshape(C, H, W)
    label = jnp.where(front, g_tr, g)
    seg = jnp.where(label >= 0, body_tab[jnp.maximum(label, 0)], -1).astype(jnp.int32).reshape(C, H, W)
    return color.reshape(C, H, W, 3), depth, seg


def _add_reflection(scene, data, cams, config, rays, rot, eye, offsets, g, f, color, face_normal, geom_tab,
                    shade_view):
    """MuJoCo's reflection in the mirror geom (`gsrl_jax.sim.shading.reflecting_geom`): where a
    pixel shows the mirror's plane, the scene seen from the camera's mirror image, beyond the
    plane, lit with rgb times the reflectance, is added to the pixel's colour (then clamped)."""
    shade = scene.shade
    mg = shade.mirror_geom
    R_m = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)[mg]
    n_m = R_m[:, 2]  # the mirror plane's normal: the geom's z axis
    p_m = jnp.asarray(data.geom_xpos, jnp.float32)[mg] + shade.mirror_offset * n_m
    height = jnp.sum((eye - p_m) * n_m, -1)  # (C,) camera above the plane; behind it, no reflection
    eye_m = eye - 2.0 * height[:, None] * n_m
    # A point's coordinates in the mirrored camera are its mirror image's in the real one, so a
    # pixel's mirrored ray crosses the plane where its real ray does, at the same depth.
    rot_m = rot - 2.0 * jnp.einsum("cij,j->ci", rot, n_m)[..., None] * n_m
    trans_m = -jnp.einsum("cij,cj->ci", rot_m, eye_m)
    w2c_m = cams.world_to_cam.astype(jnp.float32).at[:, :3, :3].set(rot_m).at[:, :3, 3].set(trans_m)
    cams_m = Camera(K=cams.K, world_to_cam=w2c_m, height=cams.height, width=cams.width)
    _, _, n_all_m = _camera_geometry(scene, data, cams_m)
    gi = jnp.maximum(g, 0)
    ray_w = jnp.einsum("cji,cpj->cpi", rot, jnp.concatenate([rays, jnp.ones_like(rays[..., :1])], -1))
    den = jnp.sum(ray_w * n_m, -1)
    t_plane = -height[:, None] / jnp.where(jnp.abs(den) < 1e-9, -1e-9, den)
    on = ((g >= 0) & (geom_tab[gi] == mg) & (jnp.sum(face_normal(g, f) * n_m, -1) > 0.99)
          & (height[:, None] > 0) & (t_plane > 0))
    near = jnp.where(on, t_plane, jnp.inf)
    mesh_geo = _mesh_geometry(scene.meshes, data, rot_m, trans_m) if config.meshes == "triangles" else None
    t_r, g_r, f_r = _cast(scene, n_all_m, rays, cams.height, cams.width, config, offsets, near, meshes=mesh_geo,
                          opaque_only=True)[:3]
    refl = shade_view(g_r, f_r, t_r, rot_m, eye_m, rgb_scale=shade.mirror_reflectance)
    refl = jnp.where((on & (g_r >= 0))[..., None], refl, 0.0)
    return jnp.clip(color + refl, 0.0, 1.0)


def render_cameras(
    scene: RenderScene,
    data,
    cameras: Sequence[int | str],
    height: int = 84,
    width: int = 84,
    config: RenderConfig = RenderConfig(),
):
    """Render the model cameras `cameras` (static names or ids) of one state; vmap over envs.

    Returns rgb uint8 (C, H, W, 3), depth float32 metres (C, H, W), segmentation int32
    (C, H, W) body id or -1; see `render_views`.
    """
    if isinstance(cameras, (str, int)):
        raise TypeError(f"cameras must be a sequence of camera names or ids, got {cameras!r}")
    ids = [camera_id(scene, c) for c in cameras]
    cams = [camera_from_pose(data.cam_xpos[i], data.cam_xmat[i], scene.cam_fovy[i], height, width) for i in ids]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *cams)
    return render_views(scene, data, batch, config)


def cull_stats(scene: RenderScene, data, cams: Camera, config: RenderConfig = RenderConfig()) -> dict:
    """Work of the "tiles" cull for one state, per polytope group (vmappable over `data`).

    Returns {"planes", "polytopes", "pairs_per_step": static ints per group; "pairs": visible
    (camera, tile, polytope) pairs; "steps": loop steps; "all_pairs": cameras x tiles x
    polytopes, what the "view" cull tests}.
    """
    rays, _, n_all = _camera_geometry(scene, data, cams)
    _, rays_t, lo, hi = _tiles(rays, cams.height, cams.width, config.tile_size)
    C, T, Q = rays_t.shape[:3]
    out = {"planes": [], "polytopes": [], "pairs_per_step": [], "pairs": [], "steps": [], "all_pairs": []}
    for (n_c, _, c_cam, box_axes, _), grp in zip(n_all, scene.groups):
        G, F = n_c.shape[1:3]
        S = _pairs_per_step(C, T, Q, G, F, config.step_tests)
        count = jnp.sum(_tile_visible(c_cam, box_axes, grp.half, grp.radius, lo, hi, scene.near_depth))
        for key, val in (("planes", F), ("polytopes", G), ("pairs_per_step", S), ("pairs", count),
                         ("steps", -(-count // S)), ("all_pairs", C * T * G)):
            out[key].append(val)
    return out
