"""How far robosuite moves from itself under the differences the port brings (issue 25, item 3).

The cross-check (`sim.py --crosscheck`) and the demo replay (`sim.py --replay`) compare the port
with robosuite. Part of what they measure is the task's own sensitivity: a contact-rich push or
grasp turns a tiny change of the start into centimetres. This script measures that floor in
robosuite alone, so that a port divergence can be read against it. Per task and episode, a
reference robosuite env and a variant run the same actions from the same reset:

  * float32_start: the variant's initial state rounded to float32, as the port receives it
    (`sim.crosscheck` hands the port `float32(flat state)`); nothing else differs;
  * port_iterations: the variant runs the port's build.SOLVER_ITERATIONS solver and
    build.LS_ITERATIONS line-search iterations instead of robosuite's 100 / 50, in MuJoCo C at
    float64; robosuite's friction cone is kept;
  * port_cone: the port's friction cone where the build changes it (Square and Transport go
    pyramidal, build.PortPatch.pyramidal_cone), or the cone --cone names (a speed lever's,
    `EnvConfig(cone=...)`), robosuite's iterations kept;
  * port_solver: both;
  * object_shift (--object-shift-mm D): every free body (the task's objects) starts D mm further
    along world x, nothing else changed: how far a grasp or push the script makes amplifies a
    small change of the scene, the measure of a marginal grasp;
  * cube_min / cube_max (Lift, --cube-sizes): the cube at the smallest / largest size robosuite's
    Lift draws at a hard reset (half-size 20 / 22 mm on every axis, density 1000, so its mass and
    inertia follow), where the port and the reference keep the size drawn when the model was
    built. This is what a demo recorded with another cube meets in the port.

Two protocols:
  * scripted (default): sim.py's scripted reach-grasp-lift, its actions computed from the
    reference's observations and applied to both envs (the cross-check's open loop);
  * --replay N: N expert demos recorded closed-loop in robosuite (sim.record_robosuite_demos),
    replayed open-loop in each variant; whether the variant still succeeds within the demo's
    length (plus 10 held steps, as sim.replay_in_port), and its object error at the last step.

    python benchmarks/sim_sensitivity.py --tasks square --steps 100 --episodes 3 --out /tmp/sens.json
    python benchmarks/sim_sensitivity.py --tasks lift,can,square --replay 6 --out /tmp/sens_replay.json
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import gsrl_jax  # noqa: F401  (sets XLA flags before jax starts a backend)
import mujoco
import numpy as np

from gsrl_jax.sim import build
from gsrl_jax.sim.specs import TASKS
from harness import write_results
from sim import EXTRA_OBJECT_KEYS, OBJECT_KEY, _base_frame_actions, record_robosuite_demos, scripted_action

VARIANTS = ("float32_start", "port_iterations", "port_cone", "port_solver")
# robosuite 1.5.1 Lift: BoxObject("cube", size_min=[0.020] * 3, size_max=[0.022] * 3), density 1000
CUBE_HALF_SIZES = {"cube_min": 0.020, "cube_max": 0.022}
CUBE_DENSITY = 1000.0


def variants_of(task: str, cone: str | None = None, cube_sizes: bool = False,
                object_shift: float | None = None) -> tuple[str, ...]:
    """The variants that differ from the reference for `task` (port_cone only where the cone
    changes; the cube sizes only for Lift, when asked; object_shift when a shift is given)."""
    changes = _port_cone(task, cone) != build.friction_cone("elliptic")
    sizes = tuple(CUBE_HALF_SIZES) if cube_sizes and task == "lift" else ()
    shift = ("object_shift",) if object_shift else ()
    return tuple(v for v in VARIANTS if v != "port_cone" or changes) + sizes + shift


def _shift_free_bodies(rs, dx: float) -> None:
    """Every free joint's position moved `dx` metres along world x (robosuite's objects are the
    only free bodies of its tasks)."""
    m, d = rs.sim.model._model, rs.sim.data._data
    free = [j for j in range(m.njnt) if int(m.jnt_type[j]) == mujoco.mjtJoint.mjJNT_FREE]
    if not free:
        raise ValueError("the model has no free joint to shift")
    for j in free:
        d.qpos[int(m.jnt_qposadr[j])] += dx


def _resize_cube(rs, half: float) -> None:
    """robosuite's Lift model with its cube at half-size `half` on every axis: geoms, mass and
    inertia as BoxObject makes them, derived constants recomputed (mj_setConst)."""
    m = rs.sim.model._model
    geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("cube_g0", "cube_g0_vis")]
    if min(geoms) < 0:
        raise ValueError("the model has no cube_g0 / cube_g0_vis geoms (not robosuite's Lift)")
    body = int(m.geom_bodyid[geoms[0]])
    for g in geoms:
        m.geom_size[g] = half
        m.geom_rbound[g] = half * np.sqrt(3.0)
        m.geom_aabb[g] = [0.0, 0.0, 0.0, half, half, half]
    mass = CUBE_DENSITY * (2 * half) ** 3
    m.body_mass[body] = mass
    m.body_inertia[body] = mass * (2 * half) ** 2 / 6.0  # a cube: m (a^2 + a^2) / 12
    mujoco.mj_setConst(m, rs.sim.data._data)


def _object_keys(task: str) -> tuple[str, ...]:
    return (OBJECT_KEY[task],) + EXTRA_OBJECT_KEYS.get(task, ())


def _port_cone(task: str, cone: str | None = None) -> int:
    """The cone the port runs: `cone` ("pyramidal" / "elliptic") or, None, the task's build."""
    if cone is None:
        cone = "pyramidal" if build.PORT_PATCHES[task].pyramidal_cone else "elliptic"
    return build.friction_cone(cone, "cone (or None)")


def _apply_variant(rs, task: str, variant: str, flat0: np.ndarray, cone: str | None = None,
                   object_shift: float | None = None) -> dict:
    """Put `rs` (just reset, or about to replay from flat0) in the variant's start; its observations."""
    opt = rs.sim.model.opt
    if variant in ("port_iterations", "port_cone", "port_solver"):
        if variant != "port_cone":
            opt.iterations, opt.ls_iterations = build.SOLVER_ITERATIONS, build.LS_ITERATIONS
        if variant != "port_iterations":
            opt.cone = _port_cone(task, cone)
        start = flat0
    elif variant == "float32_start":
        start = flat0.astype(np.float32).astype(np.float64)
    elif variant == "reference":
        start = flat0
    elif variant in CUBE_HALF_SIZES:
        _resize_cube(rs, CUBE_HALF_SIZES[variant])
        start = flat0
    elif variant == "object_shift":
        if not object_shift:
            raise ValueError("the object_shift variant needs a nonzero object_shift (metres)")
        start = flat0
    else:
        raise ValueError(f"variant must be one of {('reference',) + VARIANTS + ('object_shift',)}, got {variant!r}")
    rs.sim.set_state_from_flattened(start)
    if variant == "object_shift":
        _shift_free_bodies(rs, object_shift)
    rs.sim.forward()
    return rs._get_observations(force_update=True)


def scripted_divergence(task: str, steps: int, episodes: int, seed: int = 0, cone: str | None = None,
                        cube_sizes: bool = False, object_shift: float | None = None) -> dict:
    """Per variant and episode: the object and eef divergence from the reference at every step."""
    ref = build.make_robosuite_env(task)
    variants = variants_of(task, cone, cube_sizes, object_shift)
    others = {v: build.make_robosuite_env(task) for v in variants}
    keys = _object_keys(task)
    out = {v: [] for v in variants}
    for ep in range(episodes):
        np.random.seed(seed + ep)
        obs = ref.reset()
        flat0 = ref.sim.get_state().flatten()
        # The reference goes through the same set-state and forward as the variants, so that
        # only the variant's change tells them apart.
        obs = _apply_variant(ref, task, "reference", flat0)
        for v, rs in others.items():
            np.random.seed(seed + ep)
            rs.reset()  # same draws as the reference, so the same placement and controller state
            _apply_variant(rs, task, v, flat0, cone, object_shift)
        memory = {}
        errs = {v: {"object": [], "eef": [], "agree": []} for v in variants}
        for t in range(steps):
            a = _base_frame_actions(ref, scripted_action(task, obs, t, steps, memory))
            obs, _, _, _ = ref.step(a)
            ok_ref = bool(ref._check_success())
            for v, rs in others.items():
                o, _, _, _ = rs.step(a)
                errs[v]["object"].append(max(float(np.linalg.norm(obs[k] - o[k])) for k in keys))
                errs[v]["eef"].append(max(float(np.linalg.norm(obs[f"robot{i}_eef_pos"] - o[f"robot{i}_eef_pos"]))
                                          for i in range(len(ref.robots))))
                errs[v]["agree"].append(ok_ref == bool(rs._check_success()))
        for v in variants:
            e = errs[v]
            at50 = e["object"][min(49, steps - 1)]
            out[v].append({"object_err_m": e["object"], "eef_err_m": e["eef"],
                           "object_err_at50_m": at50, "object_err_max_m": max(e["object"]),
                           "success_agreement": float(np.mean(e["agree"]))})
            print(f"  {task} ep{ep} {v}: object err @50 {1e3 * at50:.4f} mm, max {1e3 * max(e['object']):.4f} mm, "
                  f"eef max {1e3 * max(e['eef']):.4f} mm, success agreement {np.mean(e['agree']):.2f}", flush=True)
    for rs in (ref, *others.values()):
        rs.close()
    return {v: {"episodes": out[v],
                "object_err_at50_m": [e["object_err_at50_m"] for e in out[v]],
                "object_err_max_first50_m": float(max(max(e["object_err_m"][:50]) for e in out[v]))}
            for v in variants}


def replay_divergence(task: str, demos: list[dict], extra_steps: int = 10, cone: str | None = None,
                      cube_sizes: bool = False, object_shift: float | None = None) -> dict:
    """Per variant: each demo replayed open-loop; success within its length (+ held steps) and the
    object error at its last step against the recorded final objects."""
    keys = _object_keys(task)
    out = {}
    for v in ("reference",) + variants_of(task, cone, cube_sizes, object_shift):
        rs = build.make_robosuite_env(task)
        rows = []
        for i, demo in enumerate(demos):
            rs.reset()
            _apply_variant(rs, task, v, np.asarray(demo["flat0"], np.float64), cone, object_shift)
            actions = np.asarray(demo["actions"])
            success, last_err = False, None
            for t in range(len(actions) + extra_steps):
                o, _, _, _ = rs.step(actions[min(t, len(actions) - 1)])
                success |= bool(rs._check_success())
                if t == len(actions) - 1:
                    final = np.stack([o[k] for k in keys])
                    last_err = float(np.max(np.linalg.norm(final - demo["final_objects"], axis=-1)))
            rows.append({"success": success, "object_err_last_m": last_err, "steps": int(len(actions))})
            print(f"  {task} demo{i} {v}: success {success}, object err at the demo's end {1e3 * last_err:.2f} mm",
                  flush=True)
        rs.close()
        out[v] = {"demos": rows, "successes": int(sum(r["success"] for r in rows))}
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="lift,can,square")
    p.add_argument("--steps", type=int, default=100, help="control steps of the scripted protocol")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--replay", type=int, default=0, metavar="N", help="the replay protocol with N expert demos")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cone", default=None, choices=("pyramidal", "elliptic"),
                   help="the port_cone variant's cone (default: each task's build)")
    p.add_argument("--cube-sizes", action="store_true", help="Lift: also the cube at robosuite's smallest and "
                   "largest size (cube_min / cube_max)")
    p.add_argument("--object-shift-mm", type=float, default=None, help="also the object_shift variant: the "
                   "free bodies start this many mm further along x")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    shift = None if args.object_shift_mm is None else 1e-3 * args.object_shift_mm
    tasks = [t for t in args.tasks.split(",") if t]
    unknown = sorted(set(tasks) - set(TASKS))
    if unknown:
        p.error(f"unknown tasks {unknown}; known: {list(TASKS)}")
    results = {
        "command": "python benchmarks/sim_sensitivity.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": platform.processor() or platform.machine(),
        "versions": build.versions(),
        "port_solver": {"iterations": [build.SOLVER_ITERATIONS, build.LS_ITERATIONS], "cone": args.cone or "the build's"},
        "object_shift_m": shift,
        "protocol": "replay" if args.replay else "scripted",
        "tasks": {},
    }
    for task in tasks:
        print(f"== {task}", flush=True)
        t0 = time.perf_counter()
        if args.replay:
            demos = record_robosuite_demos(task, args.replay, seed=args.seed)
            entry = replay_divergence(task, demos, cone=args.cone, cube_sizes=args.cube_sizes, object_shift=shift)
        else:
            entry = scripted_divergence(task, args.steps, args.episodes, seed=args.seed, cone=args.cone,
                                        cube_sizes=args.cube_sizes, object_shift=shift)
        entry["seconds"] = time.perf_counter() - t0
        results["tasks"][task] = entry
        write_results(args.out, results, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
