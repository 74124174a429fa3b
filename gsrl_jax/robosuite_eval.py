"""Scoring a policy in robosuite 1.5.1 itself, from the same initial states as the MJX evaluation.

A policy trained on the MJX port (any learner of `gsrl_jax.rl`, any modality, the frozen Gaussian
encoder included) acts in robosuite's own environment: robosuite's physics (MuJoCo C, robosuite's
solver settings and collisions), its OSC controller, its cameras rendered by MuJoCo's OpenGL
renderer (EGL or OSMesa, `MUJOCO_GL`) and its success check.

What is shared with the MJX evaluation (`gsrl_jax.evaluate`, experiments/pipeline.py) rather than
made again here:
  - initial states: the port's `env.reset` at each rollout's reset key, split from the evaluation
    key as `evaluate.make_rollout` splits it (`rollout_keys`); robosuite's sim is set to that
    state (`set_sim_state`);
  - the per-step keys of the modality transform and of the policy (`step_keys`);
  - camera matrices: `observe.camera_obs` of the port's model (robosuite's own cameras, unpatched)
    at robosuite's camera poses;
  - depth in metres along the optical axis (robosuite's `get_real_depth_map` of its depth
    buffer), rows top-first as robomimic flips them, the image size the run trained at;
  - the modality transform (`modalities.make_transform`, its workspace crop, the encoder) and
    the learner's own `policy_step` (its image crop lives in the learner config).

Rollouts run in worker processes (multiprocessing, spawn); each builds its robosuite env and its
policy once, compiles the policy on the first observation, then runs the episodes it is given.
A rollout ends at its first success, as robomimic's do; success is task success at any step.
"""

from __future__ import annotations

import dataclasses
import functools
import multiprocessing
import os
import time
import types
from pathlib import Path
from typing import Any, Callable, Sequence

import gsrl_jax  # noqa: F401  (sets the CPU XLA flags before jax starts, in workers too)
import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.data import modalities
from gsrl_jax.data.observe import camera_obs
from gsrl_jax.data.robomimic_io import camera_keys


# ------------------------------------------------------------------------------------ keys
def rollout_keys(key: jax.Array, num_rollouts: int) -> tuple[jax.Array, jax.Array]:
    """(reset keys (N, 2), step keys (N, 2)) of the N envs of one `evaluate.make_rollout` call
    with evaluation key `key` (tests/test_robosuite_eval.py checks the two agree)."""
    env_keys = jax.random.split(key, num_rollouts)
    reset, step = jax.vmap(lambda k: jax.random.split(k))(env_keys).swapaxes(0, 1)
    return reset, step


def step_keys(step_key: jax.Array, t: int) -> tuple[jax.Array, jax.Array]:
    """(observation key, policy key) of control step `t`, as `evaluate.make_rollout` draws them."""
    keys = jax.random.split(jax.random.fold_in(step_key, t), 2)
    return keys[0], keys[1]


_step_keys_jit = jax.jit(step_keys)


def initial_states(env, key: jax.Array, num_rollouts: int) -> tuple[np.ndarray, np.ndarray]:
    """The MJX evaluation's initial states as robosuite flat states [time, qpos, qvel] (N, S),
    float64, and the rollouts' step keys (N, 2) uint32."""
    reset, step = rollout_keys(key, num_rollouts)
    flats = jax.jit(jax.vmap(lambda k: env.flat_state(env.reset(k))))(reset)
    return np.asarray(flats, np.float64), np.asarray(step)


# ------------------------------------------------------------------------------------ robosuite env
IMAGE_SOURCES = ("robosuite", "port")


@dataclasses.dataclass(frozen=True)
class BackendConfig:
    """What the robosuite side needs to know about the run (all picklable, sent to workers)."""

    task: str
    image_size: int  # the run's camera resolution (pipeline.obs_image_size)
    depth: bool  # render depth (points, voxels, real-depth Gaussians)
    horizon: int  # control steps per rollout (the MJX evaluation's)
    camera_names: tuple[str, ...] | None = None  # None: the task's cameras
    model_seed: int = 0  # make_robosuite_env's seed: the model the port was built from
    # persistent XLA compilation cache for the workers (None: none); the policy compiles once
    # per worker otherwise
    compilation_cache_dir: str | None = None
    # Who draws the policy's camera images (and depth): "robosuite", its own OpenGL renderer, or
    # "port", the port's renderer from robosuite's state at each step, in the look `port_look`
    # (a render.config_from_spec string). With "port" robosuite supplies the physics only, so the
    # port's and robosuite's success rates then differ by the physics alone.
    images: str = "robosuite"
    port_look: str = "flat"

    def __post_init__(self):
        if self.image_size < 1 or self.horizon < 1:
            raise ValueError(f"image_size and horizon must be >= 1, got {self.image_size}, {self.horizon}")
        if self.images not in IMAGE_SOURCES:
            raise ValueError(f"images must be one of {IMAGE_SOURCES}, got {self.images!r}")


def make_env(config: BackendConfig, port_env):
    """robosuite's environment for the task, checked against the port's model. Its cameras render
    only where robosuite draws the policy's images: with the port's images its frames would be
    drawn at every step and thrown away."""
    from gsrl_jax.sim import build

    cams = list(config.camera_names or port_env.camera_names)
    own_images = config.images == "robosuite"
    rs = build.make_robosuite_env(
        config.task, seed=config.model_seed, has_offscreen_renderer=own_images, use_camera_obs=own_images,
        camera_names=cams, camera_heights=config.image_size, camera_widths=config.image_size,
        camera_depths=config.depth)
    check_same_model(rs, port_env)
    return rs


def check_same_model(rs, port_env) -> None:
    """Raise RuntimeError unless robosuite's model is the one the port was built from: the same
    state layout, body poses and (non-converted) geom sizes, e.g. Lift's cube, whose size robosuite
    draws when it builds the model."""
    m, p = rs.sim.model._model, port_env.mj_model
    if (m.nq, m.nv, m.nbody, m.ngeom, m.ncam) != (p.nq, p.nv, p.nbody, p.ngeom, p.ncam):
        raise RuntimeError(f"{port_env.task}: robosuite's model (nq, nv, nbody, ngeom, ncam) = "
                           f"{(m.nq, m.nv, m.nbody, m.ngeom, m.ncam)} differs from the port's "
                           f"{(p.nq, p.nv, p.nbody, p.ngeom, p.ncam)}")
    same_type = m.geom_type == p.geom_type  # the port turns some cylinders into boxes
    checks = {"body_pos": (m.body_pos, p.body_pos), "body_quat": (m.body_quat, p.body_quat),
              "geom_size": (m.geom_size[same_type], p.geom_size[same_type]),
              "cam_fovy": (m.cam_fovy, p.cam_fovy), "cam_pos": (m.cam_pos, p.cam_pos)}
    for name, (a, b) in checks.items():
        if not np.allclose(a, b, atol=1e-6):
            worst = float(np.abs(a - b).max())
            raise RuntimeError(f"{port_env.task}: robosuite's model differs from the port's in {name} "
                               f"(max difference {worst:.3g}); build robosuite with the seed the port "
                               "was built from (BackendConfig.model_seed) or rebuild the port's model")


def set_sim_state(rs, flat_state: np.ndarray) -> dict:
    """Put robosuite in `flat_state` as the port's `state_from_flat` reads it, and return its fresh
    observations: after `rs.reset()` (which resets the controllers and the gripper command to
    zero), the sim takes the state, and each arm's OSC takes the state's joints as its nullspace
    posture target and its pose as its goal, as robosuite's own reset leaves them."""
    rs.reset()
    flat = np.asarray(flat_state, np.float64)
    if flat.shape != (1 + rs.sim.model.nq + rs.sim.model.nv,):
        raise ValueError(f"flat state of shape {flat.shape}, robosuite expects "
                         f"({1 + rs.sim.model.nq + rs.sim.model.nv},)")
    rs.sim.set_state_from_flattened(flat)
    rs.sim.forward()
    for robot in rs.robots:
        for name, controller in robot.part_controllers.items():
            if "gripper" not in name:
                controller.update_initial_joints(rs.sim.data.qpos[controller.qpos_index])
    # twice: robosuite's relative-pose observables read the previous update's object pose
    rs._get_observations(force_update=True)
    return rs._get_observations(force_update=True)


class Observer:
    """robosuite observations -> the robomimic observation dict the MJX observer makes
    (`observe.make_observer`): every low-dim observable (float32), and per camera rgb (H, W, 3)
    uint8 and depth (H, W) float32 metres with row 0 at the top, intrinsics and OpenCV extrinsics."""

    def __init__(self, rs, port_env, camera_names: Sequence[str], size: int, depth: bool, port_render=None):
        """`port_render` (a RenderConfig): the images and depth are the port's renders of robosuite's
        state instead of robosuite's own."""
        from robosuite import macros
        from robosuite.utils.camera_utils import get_real_depth_map

        self.rs, self.cams, self.depth = rs, tuple(camera_names), depth
        self._port = None
        if port_render is not None:
            from gsrl_jax.data.observe import make_observer

            self._port = jax.jit(make_observer(port_env, self.cams, size, size, depth=depth, render=port_render))
        # robosuite's "opengl" convention keeps OpenGL's bottom-to-top rows; robomimic flips them
        self.flip = macros.IMAGE_CONVENTION == "opengl"
        self._real_depth = functools.partial(get_real_depth_map, rs.sim)
        self._cameras = jax.jit(lambda xpos, xmat: camera_obs(
            port_env, types.SimpleNamespace(cam_xpos=xpos, cam_xmat=xmat), self.cams, size, size))

    def __call__(self, obs: dict) -> dict:
        out = {k: np.asarray(v, np.float32) for k, v in obs.items()
               if isinstance(v, np.ndarray) and v.ndim <= 1 and not k.endswith(("_image", "_depth"))}
        if "object-state" in out:  # robomimic's EnvRobosuite names it "object", as the port does
            out["object"] = out["object-state"]
        rows = slice(None, None, -1) if self.flip else slice(None)
        if self._port is not None:
            drawn = self._port(jnp.asarray(self.rs.sim.get_state().flatten(), jnp.float32))
        for cam in self.cams:
            keys = camera_keys(cam)
            if self._port is not None:
                out[keys["image"]] = np.asarray(drawn[keys["image"]])
                if self.depth:
                    out[keys["depth"]] = np.asarray(drawn[keys["depth"]], np.float32)
                continue
            out[keys["image"]] = np.ascontiguousarray(obs[f"{cam}_image"][rows])
            if self.depth:
                out[keys["depth"]] = np.ascontiguousarray(
                    self._real_depth(obs[f"{cam}_depth"])[rows][..., 0], dtype=np.float32)
        data = self.rs.sim.data._data  # the poses the images were rendered at
        out.update({k: np.asarray(v) for k, v in self._cameras(
            jnp.asarray(data.cam_xpos, jnp.float32), jnp.asarray(data.cam_xmat, jnp.float32)).items()})
        return out


# ------------------------------------------------------------------------------------ policies
# A policy built in a worker: start(obs, step_key) -> carry;
# act(carry, obs, t, obs_key, policy_key) -> (action (A,) numpy, carry).
@dataclasses.dataclass(frozen=True)
class LearnerPolicySpec:
    """A trained learner as its run left it: rebuilt from its config and restored from orbax."""

    algo: str  # bcq | iql | iris (gsrl_jax.rl.<algo>)
    learner_config: Any
    # (key, shape, dtype) the learner was built with: the policy's input and any training-only
    # targets (rl.object_targets), which no backend observes
    obs_spec: tuple[tuple[str, tuple[int, ...], str], ...]
    action_dim: int
    checkpoint_dir: str
    step: int
    modality: modalities.ModalityConfig
    encoder_dir: str | None = None  # the frozen encoder (gsrl_jax.encoder.train.save_encoder) for Gaussians
    encoder_is_hand: tuple[bool, ...] | None = None

    def build(self, port_env) -> "LearnerPolicy":
        return LearnerPolicy(*load_learner(self), modalities.required_obs_keys(self.modality))


def policy_transform(modality: modalities.ModalityConfig, encoder_dir: str | None = None,
                     encoder_is_hand: Sequence[bool] | None = None):
    """The modality transform of a run, with its frozen encoder loaded for Gaussians."""
    encode_fn = None
    if modality.modality == "gaussians":
        if encoder_dir is None:
            raise ValueError("a Gaussians policy needs encoder_dir (the frozen encoder)")
        from gsrl_jax.encoder.model import encode
        from gsrl_jax.encoder.train import load_encoder

        is_hand = None if encoder_is_hand is None else tuple(encoder_is_hand)
        encode_fn = functools.partial(encode, load_encoder(encoder_dir), is_hand=is_hand)
    return modalities.make_transform(modality, encode_fn)


def restore_learner(algo_name: str, learner_config, obs_spec, action_dim: int, checkpoint_dir: str, step: int):
    """(learner module, learner state restored from checkpoint `step`); the template is built by
    the learner's own init from the config and observation spec it was trained with."""
    from gsrl_jax.rl import checkpoint
    from gsrl_jax.rl.registry import learner

    algo = learner(algo_name)
    spec = {k: jax.ShapeDtypeStruct(tuple(s), jnp.dtype(d)) for k, s, d in obs_spec}
    template = algo.init(jax.random.PRNGKey(0), spec, action_dim, learner_config)
    return algo, checkpoint.restore(checkpoint_dir, template, step)


def load_learner(spec: LearnerPolicySpec):
    """(learner module, restored learner state, modality transform) of a LearnerPolicySpec."""
    algo, state = restore_learner(spec.algo, spec.learner_config, spec.obs_spec, spec.action_dim,
                                  spec.checkpoint_dir, spec.step)
    return algo, state, policy_transform(spec.modality, spec.encoder_dir, spec.encoder_is_hand)


def obs_spec_of(tree: dict) -> tuple[tuple[str, tuple[int, ...], str], ...]:
    """(key, shape, dtype) rows of an observation dict or of its ShapeDtypeStructs."""
    return tuple((k, tuple(int(d) for d in v.shape), jnp.dtype(v.dtype).name) for k, v in sorted(tree.items()))


class LearnerPolicy:
    def __init__(self, algo, state, transform, reads: Sequence[str]):
        self.state, self.reads = state, tuple(reads)
        self.carry0, self._carry0 = algo.initial_policy_state(state), None

        def act(learner_state, obs, carry, obs_key, policy_key):
            return algo.policy_step(learner_state, transform(obs, obs_key), carry, policy_key)

        self._act = jax.jit(act)

    def start(self, obs: dict, step_key) -> Any:
        if self._carry0 is None:
            # the initial carry as the later steps pass it, the output of a jitted call: the same
            # types, and committed to the device (jit compiles again for arguments that differ
            # in either), so every step runs one compiled program
            k = jnp.zeros((2,), jnp.uint32)
            _, out = jax.eval_shape(self._act, self.state, self._inputs(obs), self.carry0, k, k)
            device = jax.local_devices()[0]
            self._carry0 = jax.tree.map(lambda x, a: jax.device_put(np.asarray(x).astype(a.dtype), device),
                                        self.carry0, out)
        return self._carry0

    def _inputs(self, obs: dict) -> dict:
        # only the keys the transform reads: the same jit signature every step
        return {k: obs[k] for k in self.reads}

    def act(self, carry, obs: dict, t: int, obs_key, policy_key):
        action, carry = self._act(self.state, self._inputs(obs), carry, obs_key, policy_key)
        return np.asarray(action, np.float64), carry


@dataclasses.dataclass(frozen=True)
class ExpertPolicySpec:
    """The task's scripted expert (gsrl_jax.data.experts) on the low-dim observations: a policy
    that needs no training, to check a backend."""

    task: str

    def build(self, port_env) -> "ExpertPolicy":
        from gsrl_jax.data.experts import make_expert

        return ExpertPolicy(make_expert(self.task))


class ExpertPolicy:
    def __init__(self, expert):
        self._init, self._act = jax.jit(expert.init), jax.jit(expert.act)

    @staticmethod
    def _low_dim(obs):
        return {k: v for k, v in obs.items() if v.ndim <= 1 and not k.endswith(("_intrinsics", "_extrinsics"))}

    def start(self, obs, step_key):
        # a key no control step uses (steps fold in 0 .. horizon - 1)
        return self._init(jax.random.fold_in(step_key, 2**31 - 1), self._low_dim(obs))

    def act(self, carry, obs, t, obs_key, policy_key):
        action, carry = self._act(carry, self._low_dim(obs), policy_key)
        return np.asarray(action, np.float64), carry


@dataclasses.dataclass(frozen=True)
class ReplayPolicySpec:
    """Actions replayed open loop, one row per control step (the last row held after the end)."""

    actions: np.ndarray  # (T, A)

    def build(self, port_env) -> "ReplayPolicy":
        return ReplayPolicy(np.asarray(self.actions, np.float64))


class ReplayPolicy:
    def __init__(self, actions):
        self.actions = actions

    def start(self, obs, step_key):
        return None

    def act(self, carry, obs, t, obs_key, policy_key):
        return self.actions[min(t, len(self.actions) - 1)], carry


# ------------------------------------------------------------------------------------ episodes
def run_episode(rs, observer: Observer, policy, flat_state: np.ndarray, step_key: np.ndarray,
                horizon: int) -> dict:
    """One rollout from `flat_state`: success at any step (the episode ends there), its control
    step count, and the wall seconds (robosuite physics + rendering + policy)."""
    t0 = time.perf_counter()
    step_key = jnp.asarray(step_key, jnp.uint32)
    obs = observer(set_sim_state(rs, flat_state))
    carry = policy.start(obs, step_key)
    success, length = False, horizon
    for t in range(horizon):
        obs_key, policy_key = _step_keys_jit(step_key, t)
        action, carry = policy.act(carry, obs, t, obs_key, policy_key)
        raw, _, _, _ = rs.step(np.clip(action, -1.0, 1.0))
        if rs._check_success():
            success, length = True, t + 1
            break
        obs = observer(raw)
    return {"success": success, "episode_length": length, "seconds": time.perf_counter() - t0}


class Runner:
    """A robosuite env, its observer and one policy, built once (per worker process)."""

    def __init__(self, config: BackendConfig, policy_spec):
        from gsrl_jax.sim.env import EnvConfig, make_env as make_port_env

        t0 = time.perf_counter()
        self.config = config
        port_env = make_port_env(config.task, EnvConfig(horizon=config.horizon))
        cams = tuple(config.camera_names or port_env.camera_names)
        self.rs = make_env(config, port_env)
        port_render = None
        if config.images == "port":
            from gsrl_jax.sim.render import config_from_spec

            port_render = config_from_spec(config.port_look)
        self.observer = Observer(self.rs, port_env, cams, config.image_size, config.depth, port_render)
        self.policy = policy_spec.build(port_env)
        self.port_env = port_env
        self.setup_s = time.perf_counter() - t0
        self.warmup_s = None

    def warm_up(self, flat_state: np.ndarray, step_key: np.ndarray) -> None:
        """Compile the policy on a real observation, so rollout seconds exclude the compile."""
        t0 = time.perf_counter()
        obs = self.observer(set_sim_state(self.rs, flat_state))
        key = jnp.asarray(step_key, jnp.uint32)
        carry = self.policy.start(obs, key)
        self.policy.act(carry, obs, 0, *_step_keys_jit(key, 0))
        self.warmup_s = time.perf_counter() - t0

    def run(self, flat_state, step_key) -> dict:
        if self.warmup_s is None:
            self.warm_up(flat_state, step_key)
        return run_episode(self.rs, self.observer, self.policy, flat_state, step_key, self.config.horizon)

    def close(self):
        self.rs.close()


_RUNNER: Runner | None = None
_INIT_ERROR: str | None = None


def _worker_init(config: BackendConfig, policy_spec) -> None:
    # a failing initializer would make multiprocessing.Pool start new workers forever: the error
    # is kept and raised by the worker's first job, which hands it to the parent
    global _RUNNER, _INIT_ERROR
    try:
        if config.compilation_cache_dir:
            jax.config.update("jax_compilation_cache_dir", config.compilation_cache_dir)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
        _RUNNER = Runner(config, policy_spec)
    except Exception:
        import traceback

        _INIT_ERROR = traceback.format_exc()


def _worker_run(job) -> dict:
    if _INIT_ERROR is not None:
        raise RuntimeError(f"a robosuite worker failed to start:\n{_INIT_ERROR}")
    index, flat_state, step_key = job
    out = _RUNNER.run(flat_state, step_key)
    return {"index": index, **out, "worker": os.getpid(), "worker_setup_s": _RUNNER.setup_s,
            "worker_warmup_s": _RUNNER.warmup_s}


def run_rollouts(config: BackendConfig, policy_spec, flat_states: np.ndarray, step_keys_: np.ndarray,
                 workers: int = 2, progress: Callable[[dict], None] | None = None) -> list[dict]:
    """Run one rollout per initial state in robosuite; rows in rollout order. `workers` >= 1
    spawns that many processes (each builds its env and policy once); 0 runs in this process."""
    flat_states, step_keys_ = np.asarray(flat_states), np.asarray(step_keys_)
    if flat_states.ndim != 2 or len(flat_states) != len(step_keys_) or len(flat_states) == 0:
        raise ValueError(f"need N >= 1 flat states (N, S) and step keys (N, 2), got {flat_states.shape} "
                         f"and {step_keys_.shape}")
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    jobs = [(i, flat_states[i], step_keys_[i]) for i in range(len(flat_states))]
    rows = []
    os.environ.setdefault("MUJOCO_GL", "egl")  # robosuite's offscreen renderer, in the workers too
    if workers == 0:
        _worker_init(config, policy_spec)
        if _INIT_ERROR is not None:
            raise RuntimeError(f"the robosuite runner failed to start:\n{_INIT_ERROR}")
        try:
            for job in jobs:
                rows.append(_worker_run(job))
                if progress:
                    progress(rows[-1])
        finally:
            _RUNNER.close()
        return rows
    ctx = multiprocessing.get_context("spawn")  # fork would copy this process's jax threads
    with ctx.Pool(min(workers, len(jobs)), initializer=_worker_init, initargs=(config, policy_spec)) as pool:
        for row in pool.imap_unordered(_worker_run, jobs):
            rows.append(row)
            if progress:
                progress(row)
    return sorted(rows, key=lambda r: r["index"])


# ------------------------------------------------------------------------------------ MJX side
def make_mjx_observe(env, mod_config: modalities.ModalityConfig, transform, size: int, render=None):
    """observe(env_state, key) of the MJX evaluation: the port's observer at `size` px (depth only
    where the modality reads it) in the look `render` (a RenderConfig; None: the default), then
    the modality transform, as train_and_evaluate builds it."""
    from gsrl_jax.data.observe import make_observer
    from gsrl_jax.sim.render import RenderConfig

    cams = tuple(mod_config.camera_names)
    observer = make_observer(env, cams, size, size, depth=needs_depth(mod_config), render=render or RenderConfig())

    def observe(env_state, k):
        return transform(observer(env.flat_state(env_state)), k)

    return observe


def needs_depth(mod_config: modalities.ModalityConfig) -> bool:
    return bool(set(modalities.required_obs_keys(mod_config))
                & {camera_keys(c)["depth"] for c in mod_config.camera_names})


# ------------------------------------------------------------------------------------ report
def agreement(mjx_success: Sequence[bool], robosuite_success: Sequence[bool]) -> dict:
    """Per-rollout agreement of two backends' successes on the same initial states and keys."""
    a, b = np.asarray(mjx_success, bool), np.asarray(robosuite_success, bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"success vectors of shapes {a.shape} and {b.shape}; expected two of (N,)")
    return {
        "table": [{"rollout": i, "mjx_success": bool(x), "robosuite_success": bool(y)} for i, (x, y) in enumerate(zip(a, b))],
        "agree": int((a == b).sum()), "agreement_rate": float((a == b).mean()),
        "both": int((a & b).sum()), "neither": int((~a & ~b).sum()),
        "mjx_only": int((a & ~b).sum()), "robosuite_only": int((~a & b).sum()),
    }


def format_table(agree: dict) -> str:
    lines = ["rollout  mjx  robosuite"]
    lines += [f"{r['rollout']:7d}  {int(r['mjx_success']):3d}  {int(r['robosuite_success']):9d}" for r in agree["table"]]
    lines.append(f"agree {agree['agree']}/{len(agree['table'])} (both {agree['both']}, neither {agree['neither']}, "
                 f"mjx only {agree['mjx_only']}, robosuite only {agree['robosuite_only']})")
    return "\n".join(lines)


def summarize(rows: list[dict]) -> dict:
    success = np.array([r["success"] for r in rows], bool)
    seconds = np.array([r["seconds"] for r in rows], float)
    steps = np.array([r["episode_length"] for r in rows], float)
    return {"success_rate": float(success.mean()), "num_rollouts": int(success.size),
            "successes": int(success.sum()), "mean_episode_length": float(steps.mean()),
            "seconds_per_rollout": float(seconds.mean()), "seconds_per_step": float(seconds.sum() / steps.sum()),
            "workers": sorted({r.get("worker") for r in rows if r.get("worker") is not None}).__len__(),
            "worker_setup_s": sorted({round(r["worker_setup_s"], 2) for r in rows if "worker_setup_s" in r}),
            "worker_warmup_s": sorted({round(r["worker_warmup_s"], 2) for r in rows if r.get("worker_warmup_s")})}


def robosuite_versions() -> dict:
    from importlib.metadata import version

    return {"robosuite": version("robosuite"), "mujoco": version("mujoco"),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL")}


def default_compilation_cache() -> str | None:
    value = jax.config.jax_compilation_cache_dir
    return str(Path(value)) if value else None
