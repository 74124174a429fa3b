"""Observations of MJX states in robomimic's keys, with images re-rendered from the states.

robomimic's `dataset_states_to_obs` resets the simulator to each stored state and reads the
observables; here `state_from_flat` plays that role and the batched ray-cast renderer
(`gsrl_jax.sim.render`) gives each camera's rgb (uint8, row 0 at the top, as robomimic's
flipped images) and depth (metres along the optical axis). Each camera's intrinsics and OpenCV
world-to-camera extrinsics are stored per step, since the eye-in-hand camera moves.

`cameras_from_states` gives those matrices alone (no rendering), through the same
`camera_obs` the observer uses: the reader computes them for robomimic files that lack them.
"""

from __future__ import annotations

import functools
import json
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.data.robomimic_io import camera_keys
from gsrl_jax.sim.render import RenderConfig


def low_dim_obs(obs: dict) -> dict:
    """The env's observation dict minus anything image-like (kept for the dataset)."""
    return {k: v for k, v in obs.items() if jnp.ndim(v) <= 1}


def camera_obs(env, data, camera_names: Sequence[str], height: int, width: int) -> dict:
    """<cam>_intrinsics (3, 3) and <cam>_extrinsics (4, 4) float32 of each camera, from the
    camera poses in `data` (mj_camlight's cam_xpos / cam_xmat) and the model's cam_fovy."""
    from gsrl_jax.sim.render import camera_params

    out = {}
    for cam in camera_names:
        keys = camera_keys(cam)
        params = camera_params(env.mj_model, data, cam, height, width)
        out[keys["intrinsics"]] = params.K.astype(jnp.float32)
        out[keys["extrinsics"]] = params.world_to_cam.astype(jnp.float32)
    return out


_SCENES: dict = {}


def render_scene(env, render: RenderConfig = RenderConfig()):
    """The env model's render scene for `render`'s look, built once per (task, model size,
    shading, meshes, decimation) in this process: MuJoCo's lighting tables take minutes to build on a CPU, and
    a run renders its demos, training views, re-placed objects and evaluations with one look, from
    envs of one task (the re-placed views are built by an env of their own)."""
    from gsrl_jax.sim.render import build_render_scene, scene_mesh_config

    m = env.mj_model
    key = (env.task, m.ngeom, m.nmesh, m.nmat, m.ntex, m.nlight, render.shading, render.meshes, render.mesh_error)
    if key not in _SCENES:
        _SCENES[key] = build_render_scene(m, shading=render.shading, meshes=render.meshes == "triangles",
                                          mesh_config=scene_mesh_config(render))
    return _SCENES[key]


def recorded_render_config(data_attrs) -> RenderConfig | None:
    """The RenderConfig whose look drew a dataset's images, from the `render_look` attribute the
    generator writes among a file's data attributes; None where the file records none
    (robomimic's own files, or older ones)."""
    from gsrl_jax.sim.render import config_from_look

    raw = data_attrs.get("render_look")
    return config_from_look(json.loads(raw)) if raw else None


def dataset_render_config(path) -> RenderConfig:
    """The look a dataset's images were drawn with (`recorded_render_config`), the default where
    the file records none. Whatever renders a file's states again (training views, re-placed
    objects) draws them this way."""
    from gsrl_jax.data.robomimic_io import RobomimicDataset

    with RobomimicDataset(path) as ds:
        return recorded_render_config(ds.data_attrs) or RenderConfig()


def make_observer(env, camera_names: Sequence[str] | None = None, height: int = 84,
                  width: int = 84, depth: bool = True,
                  render: RenderConfig = RenderConfig()) -> Callable[[jax.Array], dict]:
    """fn(flat_state) -> robomimic obs dict of one state, its images drawn with `render`; jit
    and vmap it over states."""
    from gsrl_jax.sim.render import render_cameras

    cams = tuple(camera_names or env.camera_names)
    scene = render_scene(env, render)

    def observe(flat_state: jax.Array) -> dict:
        state = env.state_from_flat(flat_state)  # its Data carries the camera poses (camlight)
        out = dict(low_dim_obs(state.obs))
        if cams:
            data = state.data
            rgb, dep, _ = render_cameras(scene, data, cams, height, width, render)
            for i, cam in enumerate(cams):
                keys = camera_keys(cam)
                out[keys["image"]] = rgb[i]
                if depth:
                    out[keys["depth"]] = dep[i]
            out.update(camera_obs(env, data, cams, height, width))
        return out

    return observe


_JIT_CACHE: dict = {}


def batched_observer(env, camera_names: Sequence[str] | None = None, height: int = 84,
                     width: int = 84, depth: bool = True, render: RenderConfig = RenderConfig()) -> Callable:
    """jit(vmap(make_observer(...))), built once per (env, cameras, size, look) in this process."""
    key = ("observe", id(env), tuple(camera_names or env.camera_names), height, width, depth, render)
    if key not in _JIT_CACHE:
        _JIT_CACHE[key] = (env, jax.jit(jax.vmap(make_observer(env, camera_names, height, width, depth, render))))
    return _JIT_CACHE[key][1]


@functools.lru_cache(maxsize=None)
def port_env(task: str):
    """One MJX env per task in this process: the camera model for files that lack matrices."""
    from gsrl_jax.sim.env import make_env

    return make_env(task)


def cameras_from_states(env, states: np.ndarray, camera_names: Sequence[str], height: int,
                        width: int, chunk: int = 64) -> dict:
    """(T, S) flat states -> {<cam>_intrinsics (T, 3, 3), <cam>_extrinsics (T, 4, 4)} float32,
    as the observer computes them for images of height x width. Raises ValueError for a state
    width or camera the env's model does not have."""
    from gsrl_jax.sim.render import camera_id

    cams = tuple(camera_names)
    for cam in cams:
        camera_id(env.mj_model, cam)
    states = np.asarray(states)
    width_needed = 1 + env.mj_model.nq + env.mj_model.nv
    if states.ndim != 2 or states.shape[1] != width_needed:
        raise ValueError(f"{env.task}: states of shape {states.shape}, expected (T, 1 + nq + nv = {width_needed})")
    key = ("cameras", id(env), cams, height, width)
    if key not in _JIT_CACHE:
        fn = jax.vmap(lambda flat: camera_obs(env, env.state_from_flat(flat).data, cams, height, width))
        _JIT_CACHE[key] = (env, jax.jit(fn))
    if not len(states):
        return {k: np.zeros((0,) + s, np.float32) for c in cams
                for k, s in ((camera_keys(c)["intrinsics"], (3, 3)), (camera_keys(c)["extrinsics"], (4, 4)))}
    # float32, as the observer's callers pass states, so both see the same poses
    return observe_states(_JIT_CACHE[key][1], states.astype(np.float32), min(chunk, len(states)))


def jitted_step(env) -> Callable:
    """jit(env.step), one per env in this process (replays, final next_obs)."""
    key = ("step", id(env))
    if key not in _JIT_CACHE:
        _JIT_CACHE[key] = (env, jax.jit(env.step))
    return _JIT_CACHE[key][1]


def replay(env, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step the stored actions from the stored first state: (flat states (T+1, S), success (T,))."""
    step = jitted_step(env)
    state = env.state_from_flat(jnp.asarray(states[0]))
    flats, success = [np.asarray(env.flat_state(state))], []
    for action in actions:
        state = step(state, jnp.asarray(action, jnp.float32))
        flats.append(np.asarray(env.flat_state(state)))
        success.append(bool(state.success))
    return np.stack(flats), np.array(success)


def states_to_obs(src, dst, camera_names: Sequence[str] | None = None, image_size: int = 84,
                  depth: bool = True, env=None, chunk: int = 16, progress: bool = True,
                  render: RenderConfig = RenderConfig()) -> dict:
    """robomimic's dataset_states_to_obs through the MJX port: re-render every demo's
    observations from its `states` (obs[t] from states[t], next_obs[t] from states[t + 1], the
    last by stepping the last action) with `render`'s look, keeping actions, rewards, dones,
    masks and any stored observation keys the port does not produce."""
    from gsrl_jax.sim.render import look_record, renderer_id
    from tqdm import tqdm

    from gsrl_jax.data.robomimic_io import TASK_OF_ENV, DatasetError, DatasetWriter, RobomimicDataset

    with RobomimicDataset(src, env=env) as ds:
        task = TASK_OF_ENV.get(ds.env_name)
        if task is None:
            raise DatasetError(f"{src}: env_name {ds.env_name!r} is not one of {sorted(TASK_OF_ENV)}")
        if env is not None and env.task != task:
            raise DatasetError(f"{src}: a file of another task: env_name {ds.env_name!r} (task {task!r}), "
                               f"but the env given is {env.task!r}")
        ds.check_task(task)
        if env is None:
            env = port_env(task)
        cams = tuple(camera_names or env.camera_names)
        observe = batched_observer(env, cams, image_size, image_size, depth, render)
        step = jitted_step(env)
        env_args = dict(ds.env_args)
        env_args["env_kwargs"] = {**ds.env_kwargs, "camera_names": list(cams),
                                  "camera_heights": image_size, "camera_widths": image_size}
        with DatasetWriter(dst, env_args, masks=ds.masks or None,
                           attrs={"renderer": renderer_id(render)[1], "render_look": json.dumps(look_record(render)),
                                  "source": str(src)}) as writer:
            for name in tqdm(ds.demo_names(), desc="states -> obs", disable=not progress):
                info = ds.demos[name]
                # stored keys only: the frames below replace any camera matrices the reader computes
                stored = [k for k in set(info.obs_keys) | set(info.next_obs_keys)
                          if f"obs/{k}" not in info.derived and f"next_obs/{k}" not in info.derived]
                demo = ds.read_demo(name, stored)
                for key in ("states", "rewards", "dones"):
                    if key not in demo:
                        raise DatasetError(f"{src}: data/{name}: missing '{key}' (needed to re-render)")
                states = np.asarray(demo["states"])
                last = step(env.state_from_flat(jnp.asarray(states[-1])),
                            jnp.asarray(demo["actions"][-1], jnp.float32))
                all_states = np.concatenate([states, np.asarray(env.flat_state(last))[None]])
                frames = observe_states(observe, all_states.astype(np.float32), chunk)
                obs = {**demo["obs"], **{k: v[:-1] for k, v in frames.items()}}
                next_obs = {**demo["next_obs"], **{k: v[1:] for k, v in frames.items()}}
                writer.add_demo({**demo, "obs": obs, "next_obs": next_obs}, name=name)
    return {"path": str(dst), "task": task, "cameras": cams}


def observe_states(observe_batch: Callable, states: np.ndarray, chunk: int) -> dict:
    """Apply a jitted vmapped observer to (T, S) states in fixed-size chunks (static shapes)."""
    outs = []
    for start in range(0, len(states), chunk):
        part = states[start:start + chunk]
        pad = chunk - len(part)
        if pad:
            part = np.concatenate([part, np.repeat(part[-1:], pad, axis=0)])
        res = jax.device_get(observe_batch(jnp.asarray(part)))
        outs.append({k: np.asarray(v)[: chunk - pad] for k, v in res.items()})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
