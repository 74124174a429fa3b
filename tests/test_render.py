"""gsrl_jax.sim.render against robosuite's own OpenGL renderer and a float64 reference.

Every task's references are rendered by robosuite (MUJOCO_GL=egl) before any of our renders run
in the fixture: in this process an EGL context read back after our jitted CPU renders was
seen returning garbage, so the references come first and are checked for sanity.
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gsrl_jax.camera import project, unproject_depth
from gsrl_jax.sim.proxies import ProxyConfig, build_render_scene, simplified_hull_planes
from gsrl_jax.sim.specs import TASK_SPECS
from gsrl_jax.sim.render import (
    RenderConfig,
    arc_cameras,
    camera_params,
    poses_from_mjdata,
    render_cameras,
    render_views,
)

robosuite = pytest.importorskip("robosuite")
from robosuite.controllers import load_composite_controller_config  # noqa: E402

ARTIFACTS = pathlib.Path(__file__).resolve().parents[1] / "test_artifacts"
SIZE = 84
# robosuite env name -> (robots, robomimic's cameras), from the task registry.
TASKS = {
    spec.env_name: ("Panda" if spec.num_robots == 1 else ["Panda"] * spec.num_robots, spec.camera_names)
    for spec in TASK_SPECS.values()
}


def _make_env(task):
    robots, _ = TASKS[task]
    kwargs = dict(env_configuration="opposed") if task == "TwoArmTransport" else {}
    env = robosuite.make(
        task,
        robots=robots,
        controller_configs=load_composite_controller_config(controller="BASIC", robot="Panda"),
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=False,
        **kwargs,
    )
    env.reset()
    return env


def _perturb_arms(m, d, rng, scale=0.25):
    """Move every robot joint a little so the arms take a pose robosuite's reset does not."""
    for j in range(m.njnt):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or ""
        if name.startswith("robot") and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            d.qpos[m.jnt_qposadr[j]] += rng.uniform(-scale, scale)
    mujoco.mj_forward(m, d)


def _reference(env, cameras, size):
    """robosuite's rgb, linear depth (m) and body segmentation, rows top-first (robomimic)."""
    m = env.sim.model._model
    ctx = env.sim._render_context_offscreen
    ctx.vopt.sitegroup[:] = 0  # sites are not geoms; robosuite shrinks them for segmentation too
    # robosuite renders with 4x MSAA (vis.quality.offsamples = 4), and the depth it reads back is
    # that of one sample, 0.375 px off the pixel centre (measured: 1/depth on the table is the
    # pixel-centre value 0.375 rows lower). Single-sample rendering puts depth at pixel centres.
    m.vis.quality.offsamples = 0
    ctx.con.free()
    ctx._set_mujoco_context_and_buffers()
    ext = m.stat.extent
    near, far = m.vis.map.znear * ext, m.vis.map.zfar * ext
    out = []
    for cam in cameras:
        rgb, z = env.sim.render(camera_name=cam, width=size, height=size, depth=True)
        seg = env.sim.render(camera_name=cam, width=size, height=size, segmentation=True)
        rgb, z, seg = rgb[::-1].copy(), z[::-1].copy(), seg[::-1].copy()
        # OpenGL depth buffer -> metres (robosuite.utils.camera_utils.get_real_depth_map).
        depth = near / (1.0 - z * (1.0 - near / far))
        assert np.all(np.isfinite(depth)) and depth.min() >= near * 0.99, f"bad robosuite depth for {cam}"
        is_geom = seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM)
        body = np.where(is_geom, m.geom_bodyid[np.clip(seg[..., 1], 0, None)], -1)
        out.append((rgb, depth.astype(np.float32), body.astype(np.int32)))
    return out


_CACHE: dict = {}


def _case(task):
    """(model, data, scene, references, ours) per task, built once per session."""
    if task not in _CACHE:
        env = _make_env(task)
        m, d = env.sim.model._model, env.sim.data._data
        _perturb_arms(m, d, np.random.default_rng(0))
        cameras = TASKS[task][1]
        refs = _reference(env, cameras, SIZE)
        scene = build_render_scene(m)
        poses = poses_from_mjdata(d)
        ours = jax.jit(lambda p: render_cameras(scene, p, cameras, SIZE, SIZE))(poses)
        ours = tuple(np.asarray(a) for a in ours)
        _CACHE[task] = (m, d, scene, poses, refs, ours)
    return _CACHE[task]


def _palette(seg, n):
    colors = np.random.default_rng(1).integers(40, 255, (n + 1, 3)).astype(np.uint8)
    colors[0] = 0
    return colors[seg + 1]


def _save_side_by_side(task, m, refs, ours):
    import imageio.v2 as imageio

    ARTIFACTS.mkdir(exist_ok=True)
    rows = []
    for c, (rgb_r, dep_r, seg_r) in enumerate(refs):
        gray = lambda z: (np.clip(z / 2.5, 0, 1) * 255).astype(np.uint8)[..., None].repeat(3, -1)  # noqa: E731
        err = np.clip(np.abs(ours[1][c] - dep_r) / 0.02, 0, 1)  # 2 cm -> white
        row = [rgb_r, ours[0][c], gray(dep_r), gray(ours[1][c]), (err * 255).astype(np.uint8)[..., None].repeat(3, -1),
               _palette(seg_r, m.nbody), _palette(ours[2][c], m.nbody)]
        rows.append(np.concatenate(row, 1))
    img = np.concatenate(rows, 0).repeat(3, 0).repeat(3, 1)
    imageio.imwrite(ARTIFACTS / f"render_{task}.png", img)


@pytest.mark.parametrize("task", list(TASKS))
def test_fidelity_against_robosuite(task):
    """Depth and body segmentation agree with robosuite's OpenGL renderer, per camera."""
    m, _, _, _, refs, ours = _case(task)
    _save_side_by_side(task, m, refs, ours)
    for c, (cam, (_, dep_r, seg_r)) in enumerate(zip(TASKS[task][1], refs)):
        dep, seg = ours[1][c], ours[2][c]
        # Bodies other than the world body: robot, mount, grippers, objects, table.
        both = (seg_r > 0) & (seg > 0)
        either = (seg_r > 0) | (seg > 0)
        assert both.sum() > 0.2 * SIZE * SIZE, f"{task}/{cam}: too few foreground pixels ({both.sum()})"
        med = float(np.median(np.abs(dep - dep_r)[both]))
        agree = float((seg == seg_r)[either].mean())
        assert med <= 5e-3, f"{task}/{cam}: median depth error {med * 1e3:.2f} mm > 5 mm"
        assert agree >= 0.95, f"{task}/{cam}: body segmentation agrees on {agree:.3f} < 0.95 of pixels"


def _signed_distance_f64(points, scene, poses, geoms):
    """Largest plane violation max_f(n . x - d) of each point for each listed polytope (float64)."""
    out = []
    for grp in scene.groups:
        for k, g in enumerate(np.asarray(grp.geom)):
            if g not in geoms:
                continue
            planes = np.asarray(grp.planes, np.float64)[k]
            rot = np.asarray(poses.geom_xmat, np.float64).reshape(-1, 3, 3)[g]
            pos = np.asarray(poses.geom_xpos, np.float64)[g]
            local = (points - pos) @ rot  # world -> geom frame
            keep = np.linalg.norm(planes[:, :3], axis=1) > 0
            out.append(np.max(local @ planes[keep, :3].T - planes[keep, 3], axis=1))
    return np.stack(out, axis=1)


def test_unprojected_depth_lands_on_rendered_surfaces():
    """Depth unprojected with camera_params lies on a surface of the segmented body (1 mm)."""
    m, _, scene, poses, _, ours = _case("Lift")
    for c, cam in enumerate(TASKS["Lift"][1]):
        camera = camera_params(m, poses, cam, SIZE, SIZE)
        pts = np.asarray(unproject_depth(jnp.asarray(ours[1][c]), camera), np.float64).reshape(-1, 3)
        seg = ours[2][c].reshape(-1)
        for body in np.unique(seg[seg >= 0]):
            sel = seg == body
            geoms = set(np.nonzero(m.geom_bodyid == body)[0].tolist())
            dist = np.abs(_signed_distance_f64(pts[sel], scene, poses, geoms)).min(axis=1)
            assert np.quantile(dist, 0.99) < 1e-3, f"{cam}: body {body} points {np.quantile(dist, 0.99):.2e} m off"


def test_camera_params_projects_like_mujoco():
    """The cube centre projects where a float64 pinhole built from MuJoCo's camera puts it."""
    m, d, _, poses, _, ours = _case("Lift")
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
    cube = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "cube_main")
    p = np.asarray(d.xpos[cube], np.float64)
    rot = np.asarray(d.cam_xmat[cid], np.float64).reshape(3, 3)  # columns: camera x, y, z(back)
    local = rot.T @ (p - d.cam_xpos[cid])
    f = 0.5 * SIZE / np.tan(np.deg2rad(m.cam_fovy[cid]) / 2)
    u_ref = SIZE / 2 + f * local[0] / -local[2]
    v_ref = SIZE / 2 - f * local[1] / -local[2]  # MuJoCo's y is up, image rows go down
    uv, depth = project(jnp.asarray(p, jnp.float32), camera_params(m, poses, "agentview", SIZE, SIZE))
    np.testing.assert_allclose(np.asarray(uv), [u_ref, v_ref], atol=1e-3)
    np.testing.assert_allclose(float(depth), -local[2], rtol=1e-5)
    # ... and the rendered cube pixels sit around it.
    rows, cols = np.nonzero(ours[2][0] == cube)
    assert len(rows) > 4
    assert abs(cols.mean() + 0.5 - u_ref) < 1.5 and abs(rows.mean() + 0.5 - v_ref) < 1.5


def _reference_cast_f64(scene, poses, camera):
    """Brute-force float64 ray casting of every polytope, pixel by pixel plane loops vectorised."""
    H, W = camera.height, camera.width
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    K = np.asarray(camera.K, np.float64)
    w2c = np.asarray(camera.world_to_cam, np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    best = {False: np.full(len(rays), np.inf), True: np.full(len(rays), np.inf)}
    label = {False: np.full(len(rays), -1), True: np.full(len(rays), -1)}
    for grp in scene.groups:
        for k, g in enumerate(np.asarray(grp.geom)):
            planes = np.asarray(grp.planes, np.float64)[k]
            rot = np.asarray(poses.geom_xmat, np.float64).reshape(-1, 3, 3)[g]
            pos = np.asarray(poses.geom_xpos, np.float64)[g]
            n_w = planes[:, :3] @ rot.T
            d_w = planes[:, 3] + n_w @ pos
            n_c = n_w @ w2c[:3, :3].T
            d_c = d_w + n_c @ w2c[:3, 3]
            den = rays @ n_c.T
            with np.errstate(divide="ignore", invalid="ignore"):
                t = d_c / den
            t_in = np.where(den < 0, t, -np.inf).max(1)
            t_out = np.where(den > 0, t, np.inf).min(1)
            blocked = ((den == 0) & (d_c < 0)).any(1)
            hit = (t_in <= t_out) & (t_in > scene.near_depth) & ~blocked
            tr = grp.transparent
            closer = hit & (t_in < best[tr])
            best[tr] = np.where(closer, t_in, best[tr])
            label[tr] = np.where(closer, int(np.asarray(grp.body)[k]), label[tr])
    # Transparent geoms are labelled where in front but never enter depth.
    body = np.where(best[True] < best[False], label[True], label[False])
    return best[False].reshape(H, W), body.reshape(H, W)


def test_kernel_matches_float64_reference():
    """Both culls' float32 kernels equal a brute-force float64 cast ("view" with pixel chunks,
    "tiles" with tiles that do not divide the image and a few pairs per loop step)."""
    m, _, scene, poses, _, _ = _case("Lift")
    cams = [camera_params(m, poses, c, 24, 32) for c in TASKS["Lift"][1]]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *cams)
    for cfg in (RenderConfig(cull="view", planes_per_step=60, pixel_chunk=100),
                RenderConfig(cull="tiles", tile=7, step_tests=20_000)):
        _, depth, seg = jax.jit(lambda p: render_views(scene, p, batch, cfg))(poses)
        for c, cam in enumerate(cams):
            ref_depth, ref_body = _reference_cast_f64(scene, poses, cam)
            hit = np.isfinite(ref_depth)
            np.testing.assert_allclose(np.asarray(depth[c])[hit], ref_depth[hit], rtol=1e-4, atol=1e-5)
            assert np.all(np.asarray(depth[c])[~hit] == scene.background_depth)
            assert (np.asarray(seg[c]) == ref_body).mean() > 0.995


def _random_views(m, poses, n, size, seed):
    """n cameras at random places around the workspace looking at random points on it."""
    rng = np.random.default_rng(seed)
    table = np.array([0.0, 0.0, 0.85])
    eyes = table + rng.uniform([-1.2, -1.2, -0.3], [1.2, 1.2, 1.0], (n, 3))
    targets = table + rng.uniform(-0.3, 0.3, (n, 3))
    from gsrl_jax.camera import intrinsics_from_fovy, look_at
    from gsrl_jax.types import Camera

    w2c = jnp.stack([look_at(jnp.asarray(e, jnp.float32), jnp.asarray(t, jnp.float32)) for e, t in zip(eyes, targets)])
    fovy = rng.uniform(30, 100, n)
    K = jnp.stack([intrinsics_from_fovy(float(f), size[0], size[1]) for f in fovy]).astype(jnp.float32)
    return Camera(K=K, world_to_cam=w2c.astype(jnp.float32), height=size[0], width=size[1])


@pytest.mark.parametrize("task", ["Lift", "TwoArmTransport"])
def test_tile_cull_equals_view_cull(task):
    """The "tiles" cull renders what the "view" cull (every ray, every polytope) renders.

    The task's own cameras plus random wide and narrow views; tile sizes that do not divide the
    image; a small step budget so that the pair loop takes several steps and tiles' pairs are
    split across steps. Transport adds transparent geoms (bin walls) and the close-up hands.
    """
    from gsrl_jax.sim.render import cull_stats

    m, _, scene, poses, _, _ = _case(task)
    own = [camera_params(m, poses, c, 30, 36) for c in TASKS[task][1]]
    own = jax.tree.map(lambda *a: jnp.stack(a), *own)
    views = _random_views(m, poses, 3, (30, 36), seed=len(task))
    view_cfg = RenderConfig(cull="view")
    for cams in (own, views):
        ref = [np.asarray(a) for a in jax.jit(lambda p, c: render_views(scene, p, c, view_cfg))(poses, cams)]
        assert (ref[2] >= 0).mean() > 0.3  # the views see the scene
        for cfg in (RenderConfig(), RenderConfig(tile=7, step_tests=30_000)):
            out = [np.asarray(a) for a in jax.jit(lambda p, c, cfg=cfg: render_views(scene, p, c, cfg))(poses, cams)]
            np.testing.assert_allclose(out[1], ref[1], rtol=1e-6, atol=0)
            np.testing.assert_array_equal(out[2], ref[2])
            assert np.abs(out[0].astype(int) - ref[0]).max() <= 1
    # The cull does real work: far fewer pairs than cameras x tiles x polytopes, and the small
    # budget makes the loop run several steps for some group.
    small = RenderConfig(tile=7, step_tests=30_000)
    stats = jax.jit(lambda p: cull_stats(scene, p, own, small))(poses)
    pairs, every = int(sum(stats["pairs"])), int(sum(stats["all_pairs"]))
    assert 0 < pairs < 0.5 * every, (pairs, every)
    assert max(int(s) for s in stats["steps"]) > 1


_SINGLE: dict = {}


def _single_lift(scene):
    """One jitted 20x28 render of Lift's two cameras, shared by tests (one compile)."""
    if "fn" not in _SINGLE:
        _SINGLE["fn"] = jax.jit(lambda p: render_cameras(scene, p, ("agentview", "robot0_eye_in_hand"), 20, 28))
    return _SINGLE["fn"]


def test_batched_equals_per_env_and_static_shapes():
    m, d, scene, _, _, _ = _case("Lift")
    rng = np.random.default_rng(3)
    states = []
    for _ in range(3):
        dd = mujoco.MjData(m)
        dd.qpos[:] = d.qpos
        _perturb_arms(m, dd, rng)
        states.append(poses_from_mjdata(dd))
    batch = jax.tree.map(lambda *a: jnp.stack(a), *states)
    cams = ("agentview", "robot0_eye_in_hand")
    fn = jax.jit(jax.vmap(lambda p: render_cameras(scene, p, cams, 20, 28)))
    rgb, depth, seg = fn(batch)
    assert rgb.shape == (3, 2, 20, 28, 3) and rgb.dtype == jnp.uint8
    assert depth.shape == (3, 2, 20, 28) and depth.dtype == jnp.float32
    assert seg.shape == (3, 2, 20, 28) and seg.dtype == jnp.int32
    single = _single_lift(scene)
    for i, s in enumerate(states):
        one = [np.asarray(a) for a in single(s)]
        # vmap may fuse differently: allow float rounding, and ties at silhouettes.
        close = np.abs(one[1] - np.asarray(depth[i])) <= 1e-5 * np.abs(one[1])
        assert close.mean() >= 0.998, f"env {i}: {(~close).sum()} depths differ"
        assert np.abs(one[0].astype(int) - np.asarray(rgb[i])).max() <= 1
        assert (one[2] == np.asarray(seg[i])).mean() >= 0.998
    assert not np.array_equal(np.asarray(depth[0]), np.asarray(depth[1]))  # the states differ
    # Shapes do not depend on the state: tracing sees only static shapes.
    shapes = jax.eval_shape(lambda p: render_cameras(scene, p, cams, 20, 28), states[0])
    assert [s.shape for s in shapes] == [(2, 20, 28, 3), (2, 20, 28), (2, 20, 28)]


def test_opengl_rows_flag_and_arc_cameras():
    m, _, scene, poses, _, _ = _case("Lift")
    cams = ("agentview", "robot0_eye_in_hand")
    up = _single_lift(scene)(poses)
    flipped = jax.jit(lambda p: render_cameras(scene, p, cams, 20, 28, RenderConfig(opengl_rows=True)))(poses)
    for a, b in zip(up, flipped):
        np.testing.assert_array_equal(np.asarray(a)[:, ::-1], np.asarray(b))
    center = jnp.array([0.0, 0.0, 0.85])
    arc = arc_cameras(center, radius=1.0, height=0.5, n=5, image_height=24, image_width=24)
    assert arc.K.shape == (5, 3, 3) and arc.world_to_cam.shape == (5, 4, 4)
    for i in range(5):
        cam_i = jax.tree.map(lambda a: a[i], arc)
        uv, _ = project(center, cam_i)
        np.testing.assert_allclose(np.asarray(uv), [12.0, 12.0], atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(np.asarray(cam_i.position - center)), np.sqrt(1.25), rtol=1e-5)
    _, depth, seg = jax.jit(lambda p, a: render_views(scene, p, a))(poses, arc)
    assert depth.shape == (5, 24, 24)
    assert (np.asarray(seg) > 0).mean() > 0.3  # the table and robot fill the arc views


def test_proxy_hulls_are_capped_and_inside_the_points_hull():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * [0.05, 0.02, 0.1]
    planes, verts = simplified_hull_planes(pts, max_planes=30)
    assert len(planes) <= 30
    assert np.allclose(np.linalg.norm(planes[:, :3], axis=1), 1.0)
    full, _ = simplified_hull_planes(pts, max_planes=10_000)
    assert np.all(verts @ full[:, :3].T - full[:, 3] <= 1e-9)
    # The simplified hull is spanned by a subset of the hull's vertices: it lies inside the full hull.
    probe = rng.normal(size=(20000, 3)) * [0.05, 0.02, 0.1]
    inside_simple = np.all(probe @ planes[:, :3].T - planes[:, 3] <= 0, axis=1)
    assert inside_simple.sum() > 1000
    assert np.all(probe[inside_simple] @ full[:, :3].T - full[:, 3] <= 1e-9)
    cfg = ProxyConfig(max_planes=20, closeup_max_planes=40)
    m, *_ = _case("Lift")
    scene = build_render_scene(m, cfg)
    assert max(g.planes.shape[1] for g in scene.groups) <= max(20, cfg.cylinder_sides + 2, 40)
    # Only the hand under the eye-in-hand camera is close-up and gets the larger budget.
    closeup = [
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(g))
        for grp in scene.groups
        if grp.planes.shape[1] == 40
        for g in np.asarray(grp.geom)
    ]
    assert closeup == ["gripper0_right_hand_visual"], closeup


def test_analytic_box_scene_with_mjx_data():
    """A box seen straight down: exact depth, body labels, background; mjx.Data works as input."""
    from mujoco import mjx

    xml = """
    <mujoco><worldbody>
      <camera name="top" pos="0 0 1" fovy="60"/>
      <body name="block" pos="0.05 0 0"><geom type="box" size="0.1 0.2 0.1" rgba="1 0 0 1"/></body>
      <body name="ball" pos="-0.3 0 0.2"><geom type="sphere" size="0.05" rgba="0 1 0 1"/></body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    scene = build_render_scene(m, ProxyConfig(geom_groups=(0,)))
    fn = jax.jit(lambda p: render_cameras(scene, p, ("top",), 32, 32))
    rgb, depth, seg = (np.asarray(a)[0] for a in fn(mjx.put_data(m, d)))
    same = fn(poses_from_mjdata(d))
    np.testing.assert_array_equal(np.asarray(same[1])[0], depth)
    # Pixel centre (u, v) sees world point ((u - 16) / f, -(v - 16) / f) * depth (OpenCV y down = world -y).
    f = 16 / np.tan(np.deg2rad(30))
    v, u = np.meshgrid(np.arange(32) + 0.5, np.arange(32) + 0.5, indexing="ij")
    x_top, y_top = (u - 16) / f * 0.9, -(v - 16) / f * 0.9
    on_top = (np.abs(x_top - 0.05) < 0.1 - 1e-3) & (np.abs(y_top) < 0.2 - 1e-3)
    np.testing.assert_allclose(depth[on_top], 0.9, atol=1e-5)
    block = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "block")
    ball = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ball")
    assert np.all(seg[on_top] == block)
    assert (seg == ball).sum() > 3 and np.all(depth[seg == ball] >= 0.75 - 1e-3)  # sphere top at z 0.25
    assert np.all(depth[seg == -1] == scene.background_depth) and (seg == -1).sum() > 100
    assert np.all(rgb[on_top][:, 0] > 100) and np.all(rgb[on_top][:, 1:] == 0)
