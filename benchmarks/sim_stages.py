"""Where a batched control step of gsrl_jax.sim goes, stage by stage (issue 25).

Every stage runs as its own jit(vmap(...)) over B envs, on the Data the stage before it
produced, starting from a realistic batch: B resets, then --warm-steps control steps under
random actions, so the cube rests on the table and some fingers touch things. One control
step is env.n_substeps physics substeps (25 for the robosuite tasks): the OSC goal once, the
OSC torques and the physics at every substep, the observations and the task logic once.

How a stage is timed: it is compiled inside a loop that runs it k times on the same inputs
(see Timer and _looped). A run costs the difference between a call of k runs and a call of
1 run, over k - 1, so a call's dispatch (handing over a Data of a few hundred arrays: about
1 ms on the CPU, more than some stages take) drops out, as it does inside env.step's substep
scan; k is set so that the k runs take about --target-s. When every stage is compiled, all
are timed in --rounds round-robin rounds, so that a machine whose speed drifts meanwhile
shifts every stage alike; ms_per_call is the median round's. The whole env step, long enough
for plain calls, is timed as it is. Rows (ms per call, and ms per control step = ms per call
x calls per control step):

  * env_step: the whole jit(vmap(env.step)), the reference the parts are summed against;
  * empty loop (reference, not summed): the timing loop with one tiny op in it, what each
    looped row includes beyond its stage;
  * per substep, fwd_position's own calls in mujoco-mjx 3.9.0's order (kinematics, com_pos,
    camlight, tendon, crb, tendon_armature, factor_m, collision, make_constraint,
    transmission), then fwd_velocity, the OSC torques (env.controls), fwd_actuation,
    fwd_acceleration, the constraint solve and euler;
  * per control step, the OSC goal (osc.osc_goal), the observations, the task logic (reward
    and success) and the bookkeeping (gripper command, blow-up check);
  * aggregates that are not summed: fwd_position without collision, and one whole substep
    (step1, the OSC torques, step2), each fused in one jit, so one sees what fusion across
    stages buys;
  * collision by pair group: mjx.collision runs one collision function per group of geom
    pairs with the same (geom types, mesh ids, condim) (collision_driver._geom_groups). For
    each group a model variant keeps only that group's pairs in collision, and mjx.collision
    alone is timed on it.

Isolating a group: geoms outside the group get contype = conaffinity = 0; inside it, a small
set of geoms covering all the group's pairs each get a bit of their own in contype, and the
partners of each such geom get that bit in conaffinity. Two geoms then collide exactly when
one of them covers the pair, so the variant's pair list is the group's (the body filters
the pairs already passed stay as they are). The script checks that the variant's groups are
that one group with the same pairs and that its contact slots are the group's.

The summary sets the sum of the summed rows against env_step (what the parts miss: the
substep loop, the goal's lax.cond, copies between stages that fusion avoids, launch gaps),
the substep's parts against the fused substep, and the pair groups against mjx.collision.

    python benchmarks/sim_stages.py --quick --out /tmp/sim_stages_quick.json   # CPU smoke test, B=2
    python benchmarks/sim_stages.py --out sim_stages_lift.json                 # GPU: Lift, B=4096
    python benchmarks/sim_stages.py --task can --batch 1024 --no-pair-groups --out sim_stages_can.json

The models come from the cache (gsrl_jax.io_utils.cache_dir("models")); building them needs
robosuite once. Executables go to jax's persistent compilation cache ($JAX_COMPILATION_CACHE_DIR,
else cache_dir("xla")), so a second run mostly loads them. Results are rewritten after every
compile (with each stage's first estimate, so a run cut off keeps them) and at the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import time
from importlib import metadata

import gsrl_jax  # noqa: F401  (sets XLA flags before jax starts a backend)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_driver  # private: the pair groups mjx.collision runs

from gsrl_jax.io_utils import cache_dir
from gsrl_jax.sim import build, osc
from gsrl_jax.sim.env import EnvConfig, _is_sane, controls, make_env, quiet_convex_collision, step1, step2
from harness import timed_call, write_results
from sim import _cone_name, _model_with

# fwd_position in mujoco-mjx 3.9.0 (forward.py) is these calls, in this order, followed by
# collision, make_constraint and transmission. Were a later mjx to add one, the pipeline check
# (stages chained against the fused substep) would show a difference.
SMOOTH_POSITION = (
    ("kinematics", mjx.kinematics),
    ("com_pos", mjx.com_pos),
    ("camlight", mjx.camlight),
    ("tendon", mjx.tendon),
    ("crb", mjx.crb),
    ("tendon_armature", mjx.tendon_armature),
    ("factor_m", mjx.factor_m),
)
# contype/conaffinity are int32 in MuJoCo: bit 31 is the sign, so 31 covering geoms at most.
MAX_COVER_BITS = 31


def _looped(stage):
    """(run, assemble): run(k, *args) runs stage(*args) k times in one call, on the same inputs
    each time (k is an argument, so one compile serves every k); assemble(args, out) turns its
    result back into what stage(*args) returns.

    The loop spreads a call's dispatch over k runs, as env.step's substep scan does. The
    barrier hides from XLA that the inputs do not change, which would let it hoist the stage
    out of the loop. Only the leaves the stage computes go round the loop: the ones it hands
    through (most of a Data) would otherwise be copied into the loop state at every run.
    """
    plan = {}

    def computed(*args):
        """The leaves stage(*args) computes, found by identity with the inputs while tracing."""
        position = {id(x): i for i, x in enumerate(jax.tree.leaves(args))}
        leaves, plan["treedef"] = jax.tree.flatten(stage(*args))
        plan["source"] = [position.get(id(x)) for x in leaves]  # None: computed by the stage
        return [x for x, src in zip(leaves, plan["source"]) if src is None]

    def run(k, *args):
        shapes = jax.eval_shape(computed, *args)  # traced only, not compiled

        def body(i, carry):
            inputs, _ = jax.lax.optimization_barrier((args, i))
            leaves = jax.tree.leaves(stage(*inputs))
            return [x for x, src in zip(leaves, plan["source"]) if src is None]

        return jax.lax.fori_loop(0, k, body, [jnp.zeros(x.shape, x.dtype) for x in shapes])

    def assemble(args, out):
        inputs, fresh = jax.tree.leaves(args), iter(out)
        return plan["treedef"].unflatten([next(fresh) if src is None else inputs[src] for src in plan["source"]])

    return run, assemble


@dataclasses.dataclass
class Timer:
    """Compiles each stage and prepares its timing; `measure` then times all of them in
    round-robin rounds, so that a machine that speeds up or slows down meanwhile (the shared
    CPU does, by several times within minutes) shifts every stage alike.

    A looped stage (`time`) is compiled, called once untimed, once with 1 run (single_run_ms,
    dispatch included) and once with 10 runs for a first estimate of a run, which sets k so
    that k runs take about target_s (2 to max_repeats). In each round it is called with 1 run
    and with k runs; a run costs the difference over k - 1, so the call's own dispatch drops
    out. A plain call (`time_plain`, for the whole env step) is timed as it is. ms_per_call is
    the median over the rounds.
    """

    target_s: float
    max_repeats: int
    rounds: int
    queue: list = dataclasses.field(default_factory=list)

    def compile(self, fn, *args):
        with quiet_convex_collision():  # tracing mjx's convex collision warns once, harmlessly
            lowered = jax.jit(fn).lower(*args)
        t0 = time.perf_counter()
        compiled = lowered.compile()
        return compiled, time.perf_counter() - t0

    def time(self, stage, *args) -> tuple:
        """(what stage(*args) returns, its timing record, filled in by `measure`), looped (see _looped)."""
        run, assemble = _looped(stage)
        one = jnp.ones((), jnp.int32)
        compiled, compile_s = self.compile(run, one, *args)
        out, _ = timed_call(compiled, one, *args)
        _, single_s = timed_call(compiled, one, *args)
        probe = min(10, max(2, self.max_repeats))
        estimate = (timed_call(compiled, jnp.asarray(probe, jnp.int32), *args)[1] - single_s) / (probe - 1)
        k = int(np.clip(np.ceil(self.target_s / max(estimate, 1e-6)), 2, max(2, self.max_repeats)))
        many = jnp.asarray(k, jnp.int32)

        def one_round():
            t1 = timed_call(compiled, one, *args)[1]
            return (timed_call(compiled, many, *args)[1] - t1) / (k - 1)

        timing = {"runs_per_round": k, "single_run_ms": 1000 * single_s, "first_estimate_ms": 1000 * estimate,
                  "compile_s": compile_s}
        self.queue.append((timing, one_round))
        return assemble(args, out), timing

    def time_plain(self, compiled, *args) -> dict:
        """The timing record of an already compiled call, long enough that dispatch does not matter."""
        timed_call(compiled, *args)
        timing = {"runs_per_round": 1}
        self.queue.append((timing, lambda: timed_call(compiled, *args)[1]))
        return timing

    def measure(self) -> None:
        for _ in range(self.rounds):
            for timing, one_round in self.queue:
                timing.setdefault("rounds_ms", []).append(1000 * one_round())
        for timing, _ in self.queue:
            timing["ms_per_call"] = max(float(np.median(timing["rounds_ms"])), 0.0)


def _row(stage: str, kind: str, calls: int, timing: dict, in_sum: bool, **extra) -> dict:
    """A stage's row; its timing record is merged in once measured (see profile)."""
    return {"stage": stage, "kind": kind, "calls_per_control_step": calls, "in_sum": in_sum,
            "_timing": timing, **extra}


# ----------------------------------------------------------------------------- pair groups
def _function_name(func) -> str:
    for name, obj in vars(collision_driver).items():
        if obj is func:
            return name
    return getattr(func, "__name__", repr(func))


def pair_groups(m) -> list[dict]:
    """mjx.collision's groups of geom pairs: one collision function call per (types, mesh ids, condim)."""
    out = []
    for key, pairs in collision_driver._geom_groups(m).items():
        func = collision_driver._COLLISION_FUNC[key.types]
        geom = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(g)) or f"geom{int(g)}"
        mesh = lambda i: (None if i < 0 else {"name": mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MESH, int(i)),
                                               "vertices": int(m.mesh_vertnum[i]), "faces": int(m.mesh_facenum[i])})
        out.append({
            "key": key,
            "types": [mujoco.mjtGeom(int(t)).name.removeprefix("mjGEOM_").lower() for t in key.types],
            "meshes": [mesh(int(i)) for i in key.data_ids],
            "condim": int(key.condim),
            "function": _function_name(func),
            "contacts_per_pair": int(func.ncon),
            "pairs": len(pairs),
            "slots": int(func.ncon) * len(pairs),
            "explicit_pairs": int(sum(ip >= 0 for _, _, ip in pairs)),
            "geom_pairs": [[geom(g1), geom(g2)] for g1, g2, _ in pairs],
            "_pairs": [(int(g1), int(g2)) for g1, g2, _ in pairs],
        })
    return out


def only_pairs(pairs: list[tuple[int, int]]):
    """A model change (for sim._model_with) that leaves exactly `pairs` in collision, by bits."""
    uncovered, contype, conaffinity, bit = set(pairs), {}, {}, 0
    while uncovered:
        counts: dict[int, int] = {}
        for p in uncovered:
            for g in p:
                counts[g] = counts.get(g, 0) + 1
        cover = min(counts, key=lambda g: (-counts[g], g))  # the geom in most uncovered pairs
        if bit >= MAX_COVER_BITS:
            raise ValueError(f"isolating {len(pairs)} pairs needs more than {MAX_COVER_BITS} bits")
        mine = {p for p in uncovered if cover in p}
        contype[cover] = contype.get(cover, 0) | (1 << bit)
        for g1, g2 in mine:
            partner = g2 if g1 == cover else g1
            conaffinity[partner] = conaffinity.get(partner, 0) | (1 << bit)
        uncovered -= mine
        bit += 1

    def change(mj_model):
        mj_model.geom_contype[:] = 0
        mj_model.geom_conaffinity[:] = 0
        for g, bits in contype.items():
            mj_model.geom_contype[g] = bits
        for g, bits in conaffinity.items():
            mj_model.geom_conaffinity[g] = bits

    return change, bit


def isolated_group_model(env, group: dict):
    """The env's model with only `group`'s pairs in collision, checked against the group."""
    if group["explicit_pairs"]:
        raise ValueError("explicit <pair> contacts cannot be switched off by contype/conaffinity bits")
    change, bits = only_pairs(group["_pairs"])
    m = _model_with(env, change)
    groups = collision_driver._geom_groups(m)
    got = {k: sorted((int(a), int(b)) for a, b, _ in v) for k, v in groups.items()}
    if list(got) != [group["key"]] or got[group["key"]] != sorted(group["_pairs"]):
        raise RuntimeError(f"variant for {group['types']} collides {got}, not its group's pairs")
    slots = len(collision_driver.make_condim(m))
    if slots != group["slots"]:
        raise RuntimeError(f"variant for {group['types']} has {slots} contact slots, the group {group['slots']}")
    return m, {"cover_bits": bits, "variant_slots": slots}


# ----------------------------------------------------------------------------- profile
def _vmap_model(m, fn):
    """jit-able vmap of fn(m, d) with the mjx model closed over (as env.step embeds it)."""
    return jax.vmap(lambda d: fn(m, d))


def _max_abs_diff(a, b) -> float:
    return float(jnp.max(jnp.abs(a - b)))


def profile(env, batch: int, warm_steps: int, timer: Timer, seed: int, with_pair_groups: bool,
            results: dict, out: str | None) -> dict:
    m, n = env.mjx_model, env.n_substeps
    rows = results["stages"]

    def add(row):
        rows.append(row)
        t = row["_timing"]
        print(f"  compiled {row['stage']} in {t['compile_s']:.1f} s"
              + (f", first estimate {t['first_estimate_ms']:.3f} ms" if "first_estimate_ms" in t else ""), flush=True)
        write_results(out, results, indent=1, default=str)  # a run cut off keeps the first estimates

    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    states = jax.jit(jax.vmap(env.reset))(keys)
    actions = jax.random.uniform(jax.random.PRNGKey(seed + 1), (warm_steps + 1, batch, env.action_dim),
                                 minval=-1.0, maxval=1.0)

    # the whole control step; its compiled form also makes the realistic batch
    env_step, compile_s = timer.compile(jax.vmap(env.step), states, actions[0])
    t0 = time.perf_counter()
    for a in actions[:warm_steps]:
        states = env_step(states, a)
    jax.block_until_ready(states)
    results["warm_up"] = {"steps": warm_steps, "wall_s": time.perf_counter() - t0}
    action = actions[warm_steps]
    timing = timer.time_plain(env_step, states, action)
    timing["compile_s"] = compile_s
    add(_row("env_step", "whole", 1, timing, in_sum=False))
    # what a run of the timing loop costs by itself; one tiny op reads the inputs, so the barrier stays
    _, timing = timer.time(lambda d: d.time * 2.0, states.data)
    add(_row("empty loop (reference)", "reference", n, timing, in_sum=False))

    d0 = states.data
    contact = d0._impl.contact
    results["state"] = {
        "contact_slots": int(contact.dist.shape[-1]),
        "penetrating_contacts_mean": float(jnp.mean(jnp.sum(contact.dist < 0, axis=-1))),
        "constraint_rows": int(d0._impl.efc_J.shape[-2]),
        "unstable_fraction": float(jnp.mean(states.info["unstable"])),
        "success_fraction": float(jnp.mean(states.success)),
    }
    print(f"  state: {results['state']}", flush=True)

    # per-substep stages in the order step1 / controls / step2 run them, each on its predecessor's Data
    def substep_stage(name, fn, d, *args):
        out_d, timing = timer.time(fn, d, *args)
        add(_row(name, "substep", n, timing, in_sum=True))
        return out_d

    d = d0
    for name, fn in SMOOTH_POSITION:
        d = substep_stage(name, _vmap_model(m, fn), d)
    d_smooth = d
    d = substep_stage("collision", _vmap_model(m, mjx.collision), d)
    d_collided = d
    d = substep_stage("make_constraint", _vmap_model(m, mjx.make_constraint), d)
    d = substep_stage("transmission", _vmap_model(m, mjx.transmission), d)
    d = substep_stage("fwd_velocity", _vmap_model(m, mjx.fwd_velocity), d)
    d_step1 = d

    arm = lambda a: [a[7 * i : 7 * i + 6] for i in range(len(env.robots))]
    osc_goal = jax.vmap(lambda d, a: [osc.osc_goal(d, r, x) for r, x in zip(env.robots, arm(a))])
    goals, timing = timer.time(osc_goal, d_step1, action)
    add(_row("osc_goal", "control", 1, timing, in_sum=True))

    def bookkeeping(s, a):
        command = jnp.stack([osc.gripper_command(s.info["gripper_command"][i], a[7 * i + 6])
                             for i in range(len(env.robots))])
        return command, _is_sane(s.data)

    (command, _), timing = timer.time(jax.vmap(bookkeeping), states, action)
    add(_row("bookkeeping", "control", 1, timing, in_sum=True))

    initial_joint = states.info["initial_joint"]
    osc_torques = jax.vmap(lambda d, g, c, q: controls(m, env.robots, d, g, c, q))
    ctrl = substep_stage("controls (osc torques)", osc_torques, d_step1, goals, command, initial_joint)
    d = d_step1.replace(ctrl=ctrl)
    d = substep_stage("fwd_actuation", _vmap_model(m, mjx.fwd_actuation), d)
    d = substep_stage("fwd_acceleration", _vmap_model(m, mjx.fwd_acceleration), d)
    # step2's branch: a model without constraint rows has no solve
    solve = (lambda m, d: d.replace(qacc=d.qacc_smooth)) if d0._impl.efc_J.shape[-2] == 0 else mjx.solve
    d = substep_stage("solve", _vmap_model(m, solve), d)
    d_pipeline = substep_stage("euler", _vmap_model(m, mjx.euler), d)

    # per control step, on the Data a control step ends with
    obs, timing = timer.time(jax.vmap(env.observations), d0)
    add(_row("observations", "control", 1, timing, in_sum=True))

    def task_logic(d):
        eef_pos, _ = env._eef(d)
        return env.task_logic.reward(d, eef_pos), env.task_logic.success(d, eef_pos)

    _, timing = timer.time(jax.vmap(task_logic), d0)
    add(_row("task (reward, success)", "control", 1, timing, in_sum=True))

    # fused aggregates, not summed
    def smooth_position(m, d):
        for _, fn in SMOOTH_POSITION:
            d = fn(m, d)
        return d

    d_agg, timing = timer.time(_vmap_model(m, smooth_position), d0)
    add(_row("fwd_position w/o collision", "aggregate", n, timing, in_sum=False))

    def substep(d, goals, command, initial_joint):
        d = step1(m, d)
        return step2(m, d.replace(ctrl=controls(m, env.robots, d, goals, command, initial_joint)))

    d_fused, timing = timer.time(jax.vmap(substep), d0, goals, command, initial_joint)
    add(_row("substep (fused)", "aggregate", n, timing, in_sum=False))
    # the stages compose to the env's substep: a stage missing from the list shows up here
    results["pipeline_check"] = {
        "qpos_max_abs_diff": _max_abs_diff(d_pipeline.qpos, d_fused.qpos),
        "qvel_max_abs_diff": _max_abs_diff(d_pipeline.qvel, d_fused.qvel),
        "contact_dist_max_abs_diff": _max_abs_diff(d_collided._impl.contact.dist, d_fused._impl.contact.dist),
        "ctrl_max_abs_diff": _max_abs_diff(ctrl, d_fused.ctrl),
        "smooth_qLD_max_abs_diff": _max_abs_diff(d_agg._impl.qLD, d_smooth._impl.qLD),
    }
    print(f"  pipeline check: {results['pipeline_check']}", flush=True)
    write_results(out, results, indent=1, default=str)

    groups = pair_groups(env.mj_model)
    results["pair_groups"] = [{k: v for k, v in g.items() if not k.startswith("_") and k != "key"} for g in groups]
    results["pair_groups_total"] = {"groups": len(groups), "pairs": sum(g["pairs"] for g in groups),
                                    "slots": sum(g["slots"] for g in groups)}
    write_results(out, results, indent=1, default=str)
    if with_pair_groups:
        for g, record in zip(groups, results["pair_groups"]):
            label = f"collision[{'-'.join(g['types'])}" + "".join(
                f" {x['name']}" for x in g["meshes"] if x) + f" condim {g['condim']}]"
            try:
                m_g, check = isolated_group_model(env, g)
            except (ValueError, RuntimeError) as e:
                record["skipped"] = str(e)
                print(f"  {label}: skipped, {e}", flush=True)
                continue
            blank = mjx.make_data(m_g)
            d_g = jax.vmap(lambda q, v, x, r: blank.replace(qpos=q, qvel=v, geom_xpos=x, geom_xmat=r))(
                d_smooth.qpos, d_smooth.qvel, d_smooth.geom_xpos, d_smooth.geom_xmat)
            d_g, timing = timer.time(_vmap_model(m_g, mjx.collision), d_g)
            dist = d_g._impl.contact.dist
            check["timed_slots"] = int(dist.shape[-1])
            check["penetrating_contacts_mean"] = float(jnp.mean(jnp.sum(dist < 0, axis=-1)))
            record.update(check)
            add(_row(label, "collision_group", n, timing, in_sum=False, function=g["function"], pairs=g["pairs"],
                     slots=g["slots"]))
    write_results(out, results, indent=1, default=str)

    print(f"  timing {len(timer.queue)} stages, {timer.rounds} rounds", flush=True)
    timer.measure()
    for row in rows:
        row.update(row.pop("_timing"))
        row["ms_per_control_step"] = row["ms_per_call"] * row["calls_per_control_step"]
        print(f"  {row['stage']:<52} {row['ms_per_call']:10.3f} ms/call  x{row['calls_per_control_step']:<3}"
              f"{row['ms_per_control_step']:10.3f} ms/control step", flush=True)
    return summarize(results)


def summarize(results: dict) -> dict:
    rows = {r["stage"]: r for r in results["stages"]}
    whole = rows["env_step"]["ms_per_control_step"]
    parts = sum(r["ms_per_control_step"] for r in results["stages"] if r["in_sum"])
    substep_parts = sum(r["ms_per_call"] for r in results["stages"] if r["in_sum"] and r["kind"] == "substep")
    groups = [r for r in results["stages"] if r["kind"] == "collision_group"]
    summary = {
        "env_step_ms_per_control_step": whole,
        "sum_of_parts_ms_per_control_step": parts,
        "parts_minus_whole_ms": parts - whole,
        "parts_over_whole": parts / whole,
        "share_of_whole": {r["stage"]: r["ms_per_control_step"] / whole for r in results["stages"] if r["in_sum"]},
        "substep_parts_ms_per_call": substep_parts,
        "substep_fused_ms_per_call": rows["substep (fused)"]["ms_per_call"],
        "fwd_position_wo_collision_parts_ms_per_call": sum(rows[k]["ms_per_call"] for k, _ in SMOOTH_POSITION),
        "fwd_position_wo_collision_fused_ms_per_call": rows["fwd_position w/o collision"]["ms_per_call"],
        "collision_ms_per_call": rows["collision"]["ms_per_call"],
    }
    if groups:
        summary["collision_groups_sum_ms_per_call"] = sum(r["ms_per_call"] for r in groups)
    results["summary"] = summary
    return results


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="lift")
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--warm-steps", type=int, default=5, help="random-action control steps before timing")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--target-s", type=float, default=0.2, help="about this long per timed round")
    p.add_argument("--max-repeats", type=int, default=1000, help="at most this many runs of a stage per round")
    p.add_argument("--iterations", type=int, default=None,
                   help="solver (and line-search) iterations instead of the model's")
    p.add_argument("--cone", default=None, help="pyramidal or elliptic instead of the model's cone")
    p.add_argument("--no-pair-groups", action="store_true", help="skip the per-pair-group collision variants")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true",
                   help="tiny CPU run: B=2, 2 warm-up steps, rounds of about 0.05 s")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    # a second run loads its executables from the cache (its compile_s is then a load time)
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        jax.config.update("jax_compilation_cache_dir", str(cache_dir("xla")))
    if args.quick:
        args.batch, args.warm_steps, args.rounds, args.target_s = 2, 2, 3, 0.05
    config = EnvConfig(solver_iterations=args.iterations, ls_iterations=args.iterations, cone=args.cone)
    env = make_env(args.task, config)
    mj = env.mj_model
    results = {
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "task": args.task,
        "batch": args.batch,
        "model_build": build.BUILD_VERSION,
        "jax": jax.__version__,
        "jaxlib": metadata.version("jaxlib"),
        "mujoco": mujoco.__version__,
        "mujoco_mjx": metadata.version("mujoco-mjx"),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "compilation_cache": jax.config.jax_compilation_cache_dir,
        "n_substeps": env.n_substeps,
        "model": {"nq": mj.nq, "nv": mj.nv, "ngeom": mj.ngeom, "cone": _cone_name(mj),
                  "solver_iterations": [int(mj.opt.iterations), int(mj.opt.ls_iterations)]},
        "timing": {"rounds": args.rounds, "target_s": args.target_s, "max_repeats": args.max_repeats,
                   "warm_steps": args.warm_steps, "seed": args.seed},
        "stages": [],
    }
    print(f"== {args.task} B={args.batch} on {results['device_kind']}", flush=True)
    profile(env, args.batch, args.warm_steps, Timer(args.target_s, args.max_repeats, args.rounds),
            args.seed, not args.no_pair_groups, results, args.out)
    write_results(args.out, results, indent=1, default=str)
    s = results["summary"]
    print(f"  sum of parts {s['sum_of_parts_ms_per_control_step']:.3f} ms vs env_step "
          f"{s['env_step_ms_per_control_step']:.3f} ms per control step ({s['parts_over_whole']:.2f}x); "
          f"substep parts {s['substep_parts_ms_per_call']:.3f} vs fused {s['substep_fused_ms_per_call']:.3f} ms; "
          f"collision {s['collision_ms_per_call']:.3f} ms, pair groups "
          f"{s.get('collision_groups_sum_ms_per_call', float('nan')):.3f} ms", flush=True)
    return results


if __name__ == "__main__":
    main()
