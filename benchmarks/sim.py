"""Benchmark and cross-check gsrl_jax.sim (the MJX robosuite tasks) against robosuite.

Speed (default mode), per task:
  * env-steps/s of jit(vmap(env.step)) scanned over --steps control steps, B in --batch-sizes
    (one env-step = one 20 Hz control step = 25 physics substeps incl. OSC), and compile time;
  * physics only: the same substeps (the env's step1/step2) with a fixed ctrl (no controller, no obs);
  * --physics-variants no_constraint,no_contact,no_hand: physics with the solver, then collision too,
    off; or with only the palm meshes out of collision;
  * --cones pyramidal: the same with the friction cone swapped (TASK@CONE rows; also crosscheck);
  * robosuite single-env steps/s on the CPU (same control step), when robosuite is importable;
  * --cameras agentview,robot0_eye_in_hand --image-size 84: also the env step with every
    camera's RGB-D rendered for every env inside the same scan and jit, as evaluate.make_rollout
    renders its observations ("env_cameras" rows), and that render alone at the same B from fixed
    states ("render" rows), so that the step's share and the render's share can be told apart.

Demo replay (--replay N), per task: the scripted expert runs closed-loop in robosuite until
success (as a robomimic demo is recorded); its actions are replayed open-loop in the port from
the same flat initial state. Reported: whether the port reproduces success, and the object
position error at the demo's last step.

Rest (--rest STEPS), per task: B envs under zero action after landing; how far each object
moves and turns in STEPS control steps (MuJoCo C: not at all).

Cross-check (--crosscheck), per task: robosuite runs a closed-loop scripted reach-grasp-lift
from its own reset; the port replays the same actions from the same flat state. Reported per
control step: eef and object position divergence (m) and success agreement.

    python benchmarks/sim.py --quick --out /tmp/sim_quick.json              # CPU smoke test
    python benchmarks/sim.py --quick --cameras agentview,robot0_eye_in_hand --cameras-only --out /tmp/sim_cam.json
    python benchmarks/sim.py --quick --crosscheck --out /tmp/sim_cc.json    # CPU, 10 steps
    python benchmarks/sim.py --out results/bench_sim.json                   # GPU speed
    python benchmarks/sim.py --crosscheck --out results/crosscheck_sim.json # divergence

The models come from the cache (gsrl_jax.io_utils.cache_dir("models"), $GSRL_JAX_CACHE);
building them needs robosuite once. Results are rewritten after every measurement.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import os
import platform
import time


import gsrl_jax  # noqa: E402,F401  (sets XLA flags before jax starts a backend)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from gsrl_jax.data.observe import make_observer  # noqa: E402
from gsrl_jax.data.robomimic_io import camera_keys  # noqa: E402
from gsrl_jax.sim import build  # noqa: E402
from gsrl_jax.sim.env import EnvConfig, make_env, step1, step2  # noqa: E402
from gsrl_jax.sim.specs import TASKS  # noqa: E402
from gsrl_jax.sim.render import RENDERER, RenderConfig  # noqa: E402
from harness import mean_call_seconds, timed_call, write_results  # noqa: E402

# The object whose divergence is reported, per task (robosuite observation key).
OBJECT_KEY = {"lift": "cube_pos", "can": "Can_pos", "square": "SquareNut_pos", "transport": "payload_pos"}
# Transport's script moves the lid and the trash, not the hammer: report those too (the max).
EXTRA_OBJECT_KEYS = {"transport": ("lid_handle_pos", "trash_pos")}


# ----------------------------------------------------------------------------- speed
@functools.lru_cache(maxsize=None)
def _batched_reset(env):
    # One jit per env: a fresh jit(vmap(env.reset)) per measurement would compile it again each time.
    return jax.jit(jax.vmap(env.reset))


def _reset_states(env, batch: int, seed: int = 0):
    return _batched_reset(env)(jax.random.split(jax.random.PRNGKey(seed), batch))


def _timed_rollout(env, batch: int, steps: int, seed: int, render_stats=None):
    """Compile and time `steps` random control steps of `batch` envs from reset in one scan and
    jit; with `render_stats` each step first renders the state its action is taken in (a
    policy's observation) and returns its image statistics. -> (compile_s, run_s, final, stats)."""
    states = _reset_states(env, batch, seed)
    actions = jax.random.uniform(jax.random.PRNGKey(seed + 1), (steps, batch, env.action_dim), minval=-1, maxval=1)

    @jax.jit
    def rollout(states, actions):
        def body(s, a):
            stats = None if render_stats is None else render_stats(s)
            s = jax.vmap(env.step)(s, a)
            return s, (s.success, stats)
        return jax.lax.scan(body, states, actions)

    t0 = time.perf_counter()
    compiled = rollout.lower(states, actions).compile()
    compile_s = time.perf_counter() - t0
    timed_call(compiled, states, actions)  # warm-up run
    (final, (_, stats)), run_s = timed_call(compiled, states, actions)
    return compile_s, run_s, final, stats


def bench_env(env, batch: int, steps: int, seed: int = 0) -> dict:
    compile_s, run_s, final, _ = _timed_rollout(env, batch, steps, seed)
    return {
        "batch": batch,
        "steps": steps,
        "compile_s": compile_s,
        "run_s": run_s,
        "env_steps_per_s": batch * steps / run_s,
        "unstable_fraction": float(np.asarray(final.info["unstable"]).mean()),
    }


@functools.lru_cache(maxsize=None)  # one render scene per (env, cameras, size)
def _camera_renderer(env, cameras: tuple, size: int):
    """fn(batched State) -> (C, 4) float32 per camera: rgb mean and std (0-255), depth mean and
    std (m) over the batch's images. The observer sees the state as the evaluation's does
    (env.flat_state -> state_from_flat -> render RGB + depth, the default RenderConfig); the
    statistics read every pixel, so XLA keeps the whole render, and they show whether the images
    hold anything (a constant image has std 0)."""
    observe = make_observer(env, cameras, size, size, depth=True)

    def stats(states):
        obs = jax.vmap(observe)(jax.vmap(env.flat_state)(states))
        rows = []
        for cam in cameras:
            keys = camera_keys(cam)
            rgb, depth = obs[keys["image"]].astype(jnp.float32), obs[keys["depth"]]
            rows.append(jnp.stack([rgb.mean(), rgb.std(), depth.mean(), depth.std()]))
        return jnp.stack(rows)

    return stats


def _image_summary(stats: np.ndarray, cameras) -> tuple[dict, bool]:
    """Per-camera means over the timed calls of `stats` (..., C, 4), and whether every camera's
    images vary (finite, std > 0 in rgb and depth)."""
    stats = np.asarray(stats, np.float64).reshape(-1, len(cameras), 4)
    images = {cam: dict(zip(("rgb_mean", "rgb_std", "depth_mean_m", "depth_std_m"), stats[:, i].mean(0).tolist()))
              for i, cam in enumerate(cameras)}
    vary = bool(np.isfinite(stats).all() and (stats[..., 1] > 0).all() and (stats[..., 3] > 0).all())
    return images, vary


def _camera_fields(cameras, size: int) -> dict:
    return {"cameras": list(cameras), "image_size": size, "depth": True,
            "shading": RenderConfig().shading, "renderer": RENDERER}


def bench_env_cameras(env, batch: int, steps: int, cameras, size: int, seed: int = 0) -> dict:
    """bench_env with every camera rendered (RGB + depth, size x size) for every env at every
    control step, in the same scan body and jit: a policy's observation, then the env step."""
    render_stats = _camera_renderer(env, tuple(cameras), size)
    compile_s, run_s, final, stats = _timed_rollout(env, batch, steps, seed, render_stats)
    images, vary = _image_summary(stats, cameras)
    return {
        "batch": batch,
        "steps": steps,
        **_camera_fields(cameras, size),
        "compile_s": compile_s,
        "run_s": run_s,
        "env_steps_per_s": batch * steps / run_s,
        "ms_per_step": 1000 * run_s / steps,
        "unstable_fraction": float(np.asarray(final.info["unstable"]).mean()),
        "images": images,
        "images_vary": vary,
    }


def bench_render(env, batch: int, calls: int, cameras, size: int, seed: int = 0) -> dict:
    """The render of bench_env_cameras alone (state_from_flat + every camera), B fixed states
    from reset, one jitted call per observation step, the mean over `calls` calls."""
    render_stats = jax.jit(_camera_renderer(env, tuple(cameras), size))
    states = _reset_states(env, batch, seed)
    t0 = time.perf_counter()
    compiled = render_stats.lower(states).compile()
    compile_s = time.perf_counter() - t0
    call_s = mean_call_seconds(compiled, states, repeats=calls)
    images, vary = _image_summary(compiled(states), cameras)
    return {
        "batch": batch,
        "calls": calls,
        **_camera_fields(cameras, size),
        "compile_s": compile_s,
        "ms_per_call": 1000 * call_s,
        "env_observations_per_s": batch / call_s,
        "camera_frames_per_s": batch * len(cameras) / call_s,
        "images": images,
        "images_vary": vary,
    }


# Physics-only variants that switch parts of MuJoCo's pipeline off, to say where a step's time
# goes: "no_constraint" keeps collision detection but skips the solver (its share = full - this);
# "no_contact" also skips collision (kinematics, dynamics and integration are what is left);
# "no_hand" takes only the grippers' palm meshes out of collision. Their hulls have 102 vertices
# (the fingers' 18), and on the CPU they took about 80% of collision time (BENCHMARKS, palm meshes). The Lift expert's
# palm does touch the cube, so this is a measurement, not a proposed model.
def _disabled(bits: int):
    def change(mj_model):
        mj_model.opt.disableflags |= int(bits)
    return change


def _palms_out_of_collision(mj_model):
    for i in range(mj_model.ngeom):
        if (mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, i) or "").endswith("_hand_collision"):
            mj_model.geom_contype[i] = mj_model.geom_conaffinity[i] = 0


PHYSICS_VARIANTS = {
    "no_constraint": _disabled(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT),
    "no_contact": _disabled(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT),
    "no_hand": _palms_out_of_collision,
}


def _model_with(env, change):
    mj_model = copy.deepcopy(env.mj_model)
    change(mj_model)
    return mjx.put_model(mj_model)


def bench_physics(env, batch: int, steps: int, variant: str | None = None) -> dict:
    """The env's physics substep only (mj_step without sensors, as env.step runs it; robosuite's
    wrist force-torque sensors would add an rne_postconstraint), fixed ctrl, n_substeps per
    env-step: the physics' share of the cost."""
    m = env.mjx_model if variant is None else _model_with(env, PHYSICS_VARIANTS[variant])
    data = _reset_states(env, batch).data
    if variant is not None:  # the constraint arrays' sizes depend on the model: fresh Data, same state
        blank = mjx.make_data(m)
        data = jax.vmap(lambda d: blank.replace(qpos=d.qpos, qvel=d.qvel, ctrl=d.ctrl, act=d.act))(data)

    @jax.jit
    def rollout(d):
        def body(d, _):
            return jax.vmap(lambda x: step2(m, step1(m, x)))(d), None
        return jax.lax.scan(body, d, None, length=steps * env.n_substeps)[0]

    t0 = time.perf_counter()
    compiled = rollout.lower(data).compile()
    compile_s = time.perf_counter() - t0
    timed_call(compiled, data)
    _, run_s = timed_call(compiled, data)
    return {"batch": batch, "steps": steps, "variant": variant or "full", "compile_s": compile_s, "run_s": run_s,
            "env_steps_per_s": batch * steps / run_s}


def bench_robosuite(task: str, steps: int) -> dict:
    try:
        rs = build.make_robosuite_env(task)
    except ImportError as e:  # robosuite not installed on this machine
        return {"skipped": f"robosuite unavailable: {e}"}
    rs.reset()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, rs.action_dim))
    rs.step(actions[0])
    t0 = time.perf_counter()
    for a in actions:
        rs.step(a)
    run_s = time.perf_counter() - t0
    rs.close()
    return {"steps": steps, "run_s": run_s, "env_steps_per_s": steps / run_s, "cpu": platform.processor() or platform.machine()}


# ----------------------------------------------------------------------------- cross-check
def scripted_action(task: str, obs: dict, t: int, steps: int, memory: dict | None = None) -> np.ndarray:
    """Reach the object with the gripper open, close, lift (robosuite observations).

    Transport's arms latch in `memory` (one dict per episode) the step at which they reached
    their grasp point, and close from then on: robot 1 closing on a fixed step while still
    coming down took the trash by its top edge, which held in robosuite and slipped in the
    port (a marginal grasp, not the physics).
    """

    def arm(eef, target, t_close, latch=None):
        if latch is not None:  # close on arrival (within 1 cm) at or after t_close
            if latch not in memory and t >= t_close and np.linalg.norm(target - eef) < 0.01:
                memory[latch] = t
            t_close = memory.get(latch, steps)
        a = np.zeros(7)
        phase_lift = t >= t_close + 8
        goal = target + (np.array([0.0, 0.0, 0.15]) if phase_lift else 0.0)
        a[:3] = np.clip(10.0 * (goal - eef), -1.0, 1.0)
        a[6] = -1.0 if t < t_close else 1.0
        return a

    t_close = int(0.4 * steps)
    if task == "transport":
        from gsrl_jax.data.experts import base

        if memory is None:
            raise ValueError("scripted_action('transport', ...) needs a per-episode memory dict")

        # come down from above: the trash lies in a bin whose walls (top at z 0.951)
        # the gripper collides with, as in robosuite; a slanted approach
        # swept robot 0's open fingers into the side of the lid handle
        def over(eef, target):
            far = np.linalg.norm(target[:2] - eef[:2]) > 0.01
            return target + np.array([0.0, 0.0, 0.13]) if far and t < t_close else target

        def turn_to(eef_quat, yaw_of_target, period):
            # fingers across the handle / the trash's sides whatever their yaw, as the experts
            # take them. World-frame axis-angle, proportional, like the position part.
            yaw = base.nearest_symmetric_yaw(yaw_of_target, base.yaw_of(base.quat_xyzw_to_mat(eef_quat)), period)
            return np.asarray(base.rotation_action(eef_quat, yaw, 1.0, 1.0))

        lid_long = np.asarray(base.quat_xyzw_to_mat(obs["lid_handle_quat"]))[:, 1]
        trash_yaw = base.yaw_of(base.quat_xyzw_to_mat(obs["trash_quat"]))
        lid_grasp = obs["lid_handle_pos"] + np.array([0.0, 0.0, 0.004])  # the expert's lid_dz range
        a0 = arm(obs["robot0_eef_pos"], over(obs["robot0_eef_pos"], lid_grasp), t_close, latch="robot0")
        a0[3:6] = turn_to(obs["robot0_eef_quat"], np.arctan2(lid_long[1], lid_long[0]), np.pi)
        a1 = arm(obs["robot1_eef_pos"], over(obs["robot1_eef_pos"], obs["trash_pos"]), t_close, latch="robot1")
        a1[3:6] = turn_to(obs["robot1_eef_quat"], trash_yaw, np.pi / 2)
        return np.concatenate([a0, a1])
    return arm(obs["robot0_eef_pos"], obs[OBJECT_KEY[task]], t_close)


def _base_frame_actions(rs, a: np.ndarray) -> np.ndarray:
    """World-frame position and rotation deltas -> each robot's base frame (OSC input_ref_frame="base")."""
    out = a.copy()
    for i, robot in enumerate(rs.robots):
        base = rs.sim.data.get_site_xmat(f"{robot.robot_model.naming_prefix}right_center").reshape(3, 3)
        out[7 * i : 7 * i + 3] = base.T @ a[7 * i : 7 * i + 3]
        out[7 * i + 3 : 7 * i + 6] = base.T @ a[7 * i + 3 : 7 * i + 6]
    return out


def crosscheck(task: str, steps: int, episodes: int, seed: int = 0, iterations: int | None = None,
               cone: str | None = None, ls_iterations: int | None = None,
               palm_hull_error: float | None = None, reference_cone: str | None = None,
               object_hull_error: float | None = None) -> dict:
    """reference_cone "pyramidal" / "elliptic": robosuite runs that friction cone (MuJoCo C,
    robosuite's 100 / 50 iterations) instead of its own elliptic one, which tells what the
    port's cone change costs (Square, Transport) from what the rest of the port costs."""
    rs = build.make_robosuite_env(task)
    if reference_cone is not None:
        # hard_reset=False: the model outlives resets
        rs.sim.model.opt.cone = build.friction_cone(reference_cone, "reference_cone (or None)")
    ls_iterations = iterations if ls_iterations is None else ls_iterations
    env = make_env(task, EnvConfig(solver_iterations=iterations, ls_iterations=ls_iterations, cone=cone,
                                   palm_hull_error=palm_hull_error, object_hull_error=object_hull_error))
    step = jax.jit(env.step)
    from_flat = jax.jit(env.state_from_flat)
    per_episode = []
    for ep in range(episodes):
        np.random.seed(seed + ep)
        obs = rs.reset()
        state = from_flat(jnp.asarray(rs.sim.get_state().flatten(), jnp.float32))
        eef_err, obj_err, agree, rs_success, port_success = [], [], [], [], []
        memory = {}
        for t in range(steps):
            a = _base_frame_actions(rs, scripted_action(task, obs, t, steps, memory))
            obs, _, _, _ = rs.step(a)
            state = step(state, jnp.asarray(a, jnp.float32))
            s_rs, s_port = bool(rs._check_success()), bool(state.success)
            errs = [np.linalg.norm(obs[f"robot{i}_eef_pos"] - np.asarray(state.obs[f"robot{i}_eef_pos"])) for i in range(len(rs.robots))]
            eef_err.append(float(max(errs)))
            keys = (OBJECT_KEY[task],) + EXTRA_OBJECT_KEYS.get(task, ())
            obj_err.append(max(float(np.linalg.norm(obs[k] - np.asarray(state.obs[k]))) for k in keys))
            agree.append(s_rs == s_port)
            rs_success.append(s_rs)
            port_success.append(s_port)
        per_episode.append(
            {
                "eef_err_m": eef_err,
                "object_err_m": obj_err,
                "success_agreement": float(np.mean(agree)),
                "robosuite_success_any": bool(any(rs_success)),
                "port_success_any": bool(any(port_success)),
                "unstable": bool(state.info["unstable"]),
            }
        )
        print(f"  {task} ep{ep}: max eef err {max(eef_err):.2e} m, max object err {max(obj_err):.2e} m, "
              f"object err @50 {obj_err[min(49, steps - 1)]:.2e} m, success agreement {np.mean(agree):.2f}", flush=True)
    rs.close()
    obj = np.array([e["object_err_m"] for e in per_episode])
    eef = np.array([e["eef_err_m"] for e in per_episode])
    return {
        "steps": steps,
        "episodes": per_episode,
        "object_err_mean_per_step": obj.mean(0).tolist(),
        "eef_err_mean_per_step": eef.mean(0).tolist(),
        "object_err_max_first50": float(obj[:, :50].max()),
        "object_keys": [OBJECT_KEY[task], *EXTRA_OBJECT_KEYS.get(task, ())],
        "success_agreement_mean": float(np.mean([e["success_agreement"] for e in per_episode])),
        "reference_cone": reference_cone or "robosuite's",
    }


# ----------------------------------------------------------------------------- demo replay
def record_robosuite_demos(task: str, episodes: int, seed: int = 0) -> list[dict]:
    """Closed-loop expert episodes in robosuite, kept as robomimic keeps demos: the flat initial
    state and the actions, ending at the first successful step."""
    from gsrl_jax.data.experts import make_expert
    from gsrl_jax.data.experts.robosuite_rollout import HORIZONS, run_robosuite_episode

    rs = build.make_robosuite_env(task, seed=seed)
    expert = make_expert(task)
    init, act = jax.jit(expert.init), jax.jit(expert.act)
    key = jax.random.PRNGKey(seed)
    keys = (OBJECT_KEY[task],) + EXTRA_OBJECT_KEYS.get(task, ())
    demos = []
    for ep in range(episodes):
        key, episode = run_robosuite_episode(rs, init, act, key, HORIZONS[task])
        last_obs = episode.pop("last_obs")
        episode["final_objects"] = np.stack([last_obs[k] for k in keys])
        demos.append(episode)
        print(f"  robosuite {task} ep{ep}: success {episode['success']} after {len(episode['actions'])} steps",
              flush=True)
    rs.close()
    return demos


def replay_in_port(task: str, demos: list[dict], extra_steps: int = 10, config: EnvConfig | None = None) -> dict:
    """Open-loop replay of robosuite's demos in the port, all episodes in one vmapped scan; the
    last action is held `extra_steps` more steps (robomimic counts success at any step).
    `config`: the port's EnvConfig (a lever's solver or palm hulls); None: the model's own."""
    env = make_env(task, config)
    length = max(len(d["actions"]) for d in demos) + extra_steps
    acts = np.stack([np.concatenate([d["actions"], np.repeat(d["actions"][-1:], length - len(d["actions"]), 0)])
                     for d in demos]).astype(np.float32)
    keys = (OBJECT_KEY[task],) + EXTRA_OBJECT_KEYS.get(task, ())

    @jax.jit
    def replay(flat0, actions):
        states = jax.vmap(env.state_from_flat)(flat0)

        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, (s.success, jnp.stack([s.obs[k] for k in keys], 1))
        return jax.lax.scan(body, states, jnp.swapaxes(actions, 0, 1))

    flat0 = jnp.asarray(np.stack([d["flat0"] for d in demos]), jnp.float32)
    t0 = time.perf_counter()
    final, (success, objects) = jax.block_until_ready(replay(flat0, jnp.asarray(acts)))
    wall = time.perf_counter() - t0
    success, objects = np.asarray(success), np.asarray(objects)
    per = []
    for i, d in enumerate(demos):
        n = len(d["actions"])
        err = float(np.linalg.norm(objects[n - 1, i] - d["final_objects"], axis=-1).max())
        per.append({"steps": n, "robosuite_success": d["success"], "port_success_any": bool(success[:, i].any()),
                    "port_success_within_demo": bool(success[:n, i].any()), "object_err_at_demo_end_m": err,
                    "unstable": bool(np.asarray(final.info["unstable"])[i])})
        print(f"  port {task} ep{i}: success {per[-1]['port_success_any']} (within demo "
              f"{per[-1]['port_success_within_demo']}), object err at demo end {err * 1000:.1f} mm", flush=True)
    ok = [p for p in per if p["robosuite_success"]]
    return {"episodes": per, "replay_wall_s_incl_compile": wall, "object_keys": list(keys),
            "robosuite_successes": len(ok),
            "port_reproduces_success": sum(p["port_success_any"] for p in ok),
            "success_agreement": float(np.mean([p["robosuite_success"] == p["port_success_any"] for p in per]))}


def _cone_name(m) -> str:
    return next(name for name in ("pyramidal", "elliptic") if build.friction_cone(name) == int(m.opt.cone))


def rest_drift(task: str, steps: int, batch: int, cone: str | None, settle: int = 10, seed: int = 3,
               config: EnvConfig | None = None) -> dict:
    """Objects at rest: B envs from the port's reset, zero action (the arm holds its pose, well
    clear of the objects), `settle` control steps to land, then how far each free body moves
    and turns in `steps` more. MuJoCo C keeps them still on the same model. `config`: the
    port's other EnvConfig fields (its cone is replaced by `cone`)."""
    env = make_env(task, dataclasses.replace(config or EnvConfig(), cone=cone))
    m = env.mj_model
    free = [j for j in range(m.njnt) if m.jnt_type[j] == 0]
    reset = jax.jit(jax.vmap(lambda k: env.state_from_flat(env.flat_state(env.reset(k)))))
    step = jax.jit(jax.vmap(env.step))
    s = reset(jax.random.split(jax.random.PRNGKey(seed), batch))
    zero = jnp.zeros((batch, env.action_dim))
    t0 = time.perf_counter()
    for _ in range(settle):
        s = step(s, zero)
    q0 = np.asarray(s.data.qpos, np.float64)
    for _ in range(steps):
        s = step(s, zero)
    q = np.asarray(s.data.qpos, np.float64)
    out = {"cone": _cone_name(m), "batch": batch, "settle_steps": settle,
           "steps": steps, "wall_s": time.perf_counter() - t0, "bodies": {}}
    for j in free:
        a = int(m.jnt_qposadr[j])
        moved = np.linalg.norm(q[:, a : a + 3] - q0[:, a : a + 3], axis=-1)
        dot = np.clip(np.abs(np.sum(q[:, a + 3 : a + 7] * q0[:, a + 3 : a + 7], axis=-1)), 0.0, 1.0)
        turned = np.rad2deg(2.0 * np.arccos(dot))
        out["bodies"][m.joint(j).name] = {"moved_mm": (1000 * moved).round(3).tolist(),
                                          "turned_deg": turned.round(3).tolist(), "finite": bool(np.isfinite(q[:, a : a + 7]).all())}
        print(f"  {m.joint(j).name}: moved max {1000 * np.nanmax(moved):.2f} mm, turned max {np.nanmax(turned):.2f} deg", flush=True)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--batch-sizes", default="1,256,1024,4096")
    p.add_argument("--steps", type=int, default=20, help="control steps per timed rollout")
    p.add_argument("--robosuite-steps", type=int, default=200)
    p.add_argument("--crosscheck", action="store_true", help="trajectory divergence instead of speed")
    p.add_argument("--replay", type=int, default=0, metavar="N", help="record N robosuite expert demos "
                   "per task and replay their actions open-loop in the port (success agreement)")
    p.add_argument("--rest", type=int, default=0, metavar="STEPS", help="objects at rest under zero action: "
                   "how far they move and turn in STEPS control steps, B = first of --batch-sizes")
    p.add_argument("--crosscheck-steps", type=int, default=100)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--iterations", type=int, default=None, help="use this many solver (and line-search) iterations instead of the model's")
    p.add_argument("--ls-iterations", type=int, default=None, help="use this many line-search iterations "
                   "(default: --iterations if given, else the model's)")
    p.add_argument("--palm-hull-mm", type=float, default=None, help="the palms collide as hulls within this many "
                   "mm inside their full ones (EnvConfig.palm_hull_error; default: the full hulls)")
    p.add_argument("--object-hull-mm", type=float, default=None, help="the objects' meshes collide as hulls within "
                   "this many mm inside their full ones (EnvConfig.object_hull_error; default: the full hulls)")
    p.add_argument("--cones-only", action="store_true", help="with --cones: only those cones, not the model's own")
    p.add_argument("--reference-cone", default=None, choices=("pyramidal", "elliptic"),
                   help="--crosscheck: robosuite runs this friction cone instead of its own")
    p.add_argument("--physics-batch-sizes", default="4096", help="physics-only timing at these B ('' = none)")
    p.add_argument("--physics-variants", default="", help="also time physics with parts of the pipeline off, "
                   f"at the physics batch sizes (comma list of {', '.join(PHYSICS_VARIANTS)})")
    p.add_argument("--cones", default="", help="also run with these friction cones (comma list "
                   "of pyramidal, elliptic), reported as TASK@CONE")
    p.add_argument("--cameras", default="", help="also time the env step with these cameras (comma list, "
                   "e.g. agentview,robot0_eye_in_hand) rendered, RGB + depth, inside the same jit, "
                   "and their render alone ('' = none)")
    p.add_argument("--image-size", type=int, default=None, help="camera images are SIZE x SIZE "
                   "(default 84; 16 with --quick)")
    p.add_argument("--cameras-only", action="store_true", help="with --cameras: only the camera rows, not the "
                   "env step and physics without cameras (one compile fewer per batch size)")
    p.add_argument("--quick", action="store_true", help="tiny CPU run: lift, B=2, 2 steps")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    variants = [v for v in args.physics_variants.split(",") if v]
    unknown = set(variants) - set(PHYSICS_VARIANTS)
    if unknown:
        p.error(f"--physics-variants: unknown {sorted(unknown)}; choose from {sorted(PHYSICS_VARIANTS)}")
    tasks = args.tasks.split(",")
    batches = [int(b) for b in args.batch_sizes.split(",")]
    cameras = tuple(c for c in args.cameras.split(",") if c)
    image_size = args.image_size or (16 if args.quick else 84)
    if args.cameras_only and not cameras:
        p.error("--cameras-only needs --cameras")
    if args.quick:
        tasks, batches, args.physics_batch_sizes = ["lift"], [2], "2"
        args.steps, args.robosuite_steps, args.crosscheck_steps, args.episodes = 2, 20, 10, 1
    results = {
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": build.versions(),
        "solver_iterations": [build.SOLVER_ITERATIONS, build.LS_ITERATIONS],
        "mode": "replay" if args.replay else "crosscheck" if args.crosscheck else "rest" if args.rest else "speed",
        "tasks": {},
    }
    ls_iterations = args.iterations if args.ls_iterations is None else args.ls_iterations
    palm = None if args.palm_hull_mm is None else 1e-3 * args.palm_hull_mm
    obj = None if args.object_hull_mm is None else 1e-3 * args.object_hull_mm
    cone_runs = [(t, c) for t in tasks for c in args.cones.split(",") if c]
    if args.cones_only and not cone_runs:
        p.error("--cones-only needs --cones")
    runs = ([] if args.cones_only else [(t, None) for t in tasks]) + cone_runs
    for task, cone in runs:
        label = task if cone is None else f"{task}@{cone}"
        print(f"== {label}", flush=True)
        entry = results["tasks"].setdefault(label, {})
        if args.replay:
            config = EnvConfig(solver_iterations=args.iterations, ls_iterations=ls_iterations, cone=cone,
                               palm_hull_error=palm, object_hull_error=obj)
            entry["replay"] = replay_in_port(task, record_robosuite_demos(task, args.replay), config=config)
            entry["replay"].update(
                palm_hull_mm=args.palm_hull_mm, object_hull_mm=args.object_hull_mm, cone=cone or "the model's",
                solver_iterations=[args.iterations or build.SOLVER_ITERATIONS, ls_iterations or build.LS_ITERATIONS])
            write_results(args.out, results, indent=1)
            continue
        if args.rest:
            entry["rest"] = rest_drift(task, args.rest, batches[0], cone,
                                       config=EnvConfig(palm_hull_error=palm, object_hull_error=obj))
            write_results(args.out, results, indent=1)
            continue
        if args.crosscheck:
            entry["crosscheck"] = crosscheck(task, args.crosscheck_steps, args.episodes, iterations=args.iterations,
                                             cone=cone, ls_iterations=ls_iterations, palm_hull_error=palm,
                                             object_hull_error=obj,
                                             reference_cone=args.reference_cone)
            entry["crosscheck"]["palm_hull_mm"] = args.palm_hull_mm
            entry["crosscheck"]["object_hull_mm"] = args.object_hull_mm
            entry["crosscheck"]["solver_iterations"] = [args.iterations or build.SOLVER_ITERATIONS,
                                                        ls_iterations or build.LS_ITERATIONS]
            write_results(args.out, results, indent=1)
            continue
        env = make_env(task, EnvConfig(cone=cone, solver_iterations=args.iterations, ls_iterations=ls_iterations,
                                       palm_hull_error=palm, object_hull_error=obj))
        entry["palm_hull_mm"] = args.palm_hull_mm
        entry["object_hull_mm"] = args.object_hull_mm
        entry["cone"] = _cone_name(env.mj_model)
        entry["solver_iterations"] = [int(env.mj_model.opt.iterations), int(env.mj_model.opt.ls_iterations)]
        entry["horizon"] = env.horizon
        entry["model"] = {"nq": env.mj_model.nq, "nv": env.mj_model.nv, "ngeom": env.mj_model.ngeom,
                          "ncon": int(env._data0._impl.contact.dist.shape[0]), "nefc": int(env._data0._impl.efc_J.shape[0])}
        if args.robosuite_steps > 0 and cone is None:  # 0 skips robosuite's side
            entry["robosuite_cpu"] = bench_robosuite(task, args.robosuite_steps)
            print(f"  robosuite: {entry['robosuite_cpu']}", flush=True)
        write_results(args.out, results, indent=1)
        for b in batches:
            if cameras:  # first, so that a run cut off by its cap still has the camera rows
                r = bench_env_cameras(env, b, args.steps, cameras, image_size)
                entry.setdefault("env_cameras", []).append(r)
                print(f"  env+cameras B={b} ({len(cameras)} x {image_size}px RGB-D): {r['env_steps_per_s']:.1f} "
                      f"env-steps/s, {r['ms_per_step']:.1f} ms/step (compile {r['compile_s']:.1f} s)"
                      f"{'' if r['images_vary'] else '  WARNING: constant images'}", flush=True)
                write_results(args.out, results, indent=1)
                r = bench_render(env, b, max(args.steps, 3), cameras, image_size)
                entry.setdefault("render", []).append(r)
                print(f"  render B={b}: {r['ms_per_call']:.1f} ms/call, {r['camera_frames_per_s']:.1f} "
                      f"camera-frames/s (compile {r['compile_s']:.1f} s)"
                      f"{'' if r['images_vary'] else '  WARNING: constant images'}", flush=True)
                write_results(args.out, results, indent=1)
                if args.cameras_only:
                    continue
            r = bench_env(env, b, args.steps)
            entry.setdefault("env", []).append(r)
            print(f"  env B={b}: {r['env_steps_per_s']:.1f} env-steps/s (compile {r['compile_s']:.1f} s)", flush=True)
            write_results(args.out, results, indent=1)
            if str(b) in args.physics_batch_sizes.split(","):
                for variant in [None] + variants:
                    r = bench_physics(env, b, args.steps, variant)
                    entry.setdefault("physics", []).append(r)
                    print(f"  physics[{r['variant']}] B={b}: {r['env_steps_per_s']:.1f} env-steps/s "
                          f"(compile {r['compile_s']:.1f} s)", flush=True)
                    write_results(args.out, results, indent=1)
    write_results(args.out, results, indent=1)
    return results


if __name__ == "__main__":
    main()
