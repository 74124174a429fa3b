"""Transport's two hands: what colliding them costs, and whether they ever touch in robosuite.

    python benchmarks/transport_hands.py cost [--envs 4] [--repeats 4] --out F
    python benchmarks/transport_hands.py contacts [--episodes 8] [--seed 0] --out F

`cost` times one control step (25 physics substeps, step1/step2 as env.step runs them, no
controller) at B envs for three hand-collision variants of the same patched model, built in one
process and timed in turn: the two hands pass through each other, every hand pair
robosuite collides (palms included), and the build's own choice (fingers and pads only,
`build.hand_excludes`). `contacts` runs the Transport expert closed loop in robosuite itself and
counts, after every control step, the contacts between one hand's geoms and the other's.
"""

from __future__ import annotations

import argparse
import json
import time

import gsrl_jax  # noqa: F401  (sets the XLA CPU flag before jax starts)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from harness import write_results
from gsrl_jax.sim import build
from gsrl_jax.sim import env as envmod
from gsrl_jax.sim.specs import TASK_SPECS

def _variant(xml: str, live: mujoco.MjModel, palms: bool, fingers: bool) -> mujoco.MjModel:
    """The port's Transport model with the palm / finger-and-pad pairs across hands toggled."""
    spec = mujoco.MjSpec.from_string(xml)
    record = build.patch_spec(spec, "transport")
    if palms:  # take the build's palm-across-hands excludes back out
        palm_pairs = {frozenset(p) for p in record["palm_other_hand_body_pairs"]}
        for exclude in list(spec.excludes):
            if frozenset((exclude.bodyname1, exclude.bodyname2)) in palm_pairs:
                spec.delete(exclude)
    if not fingers:  # the build's own record names each hand's bodies and its palm
        palms = {palm for palm, _ in record["palm_other_hand_body_pairs"]}
        hands: dict[str, set[str]] = {}
        for body in {b for pair in record["own_hand_body_pairs"] for b in pair} - palms:
            hands.setdefault(body.split("_")[0], set()).add(body)
        for b0 in sorted(hands["gripper0"]):
            for b1 in sorted(hands["gripper1"]):
                spec.add_exclude(bodyname1=b0, bodyname2=b1)
    model = spec.compile()
    model.body_pos[:] = live.body_pos
    model.body_quat[:] = live.body_quat
    return model


def cost(envs: int, repeats: int) -> dict:
    env = envmod.make_env("transport")
    xml = build.robosuite_xml("transport")
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), envs))
    variants = {
        "hands pass through each other": _variant(xml, env.mj_model, palms=False, fingers=False),
        "every robosuite hand pair, palms included": _variant(xml, env.mj_model, palms=True, fingers=True),
        "fingers and pads only (the build's choice)": _variant(xml, env.mj_model, palms=False, fingers=True),
    }
    out, runs = {}, {}
    for name, mj in variants.items():
        m = mjx.put_model(mj)
        d0 = mjx.make_data(mj)

        def control_step(d, m=m):
            return jax.lax.scan(lambda d, _: (envmod.step2(m, envmod.step1(m, d)), None), d, None, length=25)[0]

        step = jax.jit(jax.vmap(control_step))
        data = jax.vmap(lambda q, v: d0.replace(qpos=q, qvel=v, ctrl=jnp.zeros(mj.nu)))(states.data.qpos, states.data.qvel)
        start = time.perf_counter()
        jax.block_until_ready(step(data))
        runs[name] = (step, data)
        out[name] = {"contact_slots": int(d0._impl.contact.dist.shape[0]), "nexclude": int(mj.nexclude),
                     "compile_s": round(time.perf_counter() - start, 1), "times_s": []}
        print(name, out[name], flush=True)
    for _ in range(repeats):  # in turn, so a change in machine load hits every variant alike
        for name, (step, data) in runs.items():
            start = time.perf_counter()
            jax.block_until_ready(step(data))
            out[name]["times_s"].append(round(time.perf_counter() - start, 4))
    for record in out.values():
        record["best_ms_per_control_step"] = round(min(record["times_s"]) * 1e3, 1)
        record["env_steps_per_s"] = round(envs / min(record["times_s"]), 3)
    return {"envs": envs, "variants": out, "versions": build.versions()}


def contacts(episodes: int, seed: int) -> dict:
    from gsrl_jax.data.experts import make_expert
    from gsrl_jax.data.experts.robosuite_rollout import _to_jax, make_robosuite_task

    env = make_robosuite_task("transport", seed)
    m = env.sim.model._model
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
    hand = {i: {g for g in range(m.ngeom) if name(g).startswith(f"gripper{i}_right_") and name(g).endswith("_collision")}
            for i in (0, 1)}
    expert = make_expert("transport")
    init, act = jax.jit(expert.init), jax.jit(expert.act)
    key = jax.random.PRNGKey(seed)
    rows = []
    for episode in range(episodes):
        obs = env.reset()
        key, k = jax.random.split(key)
        state = init(k, _to_jax(obs))
        touching, pairs, success, steps = 0, {}, False, 0
        for _ in range(TASK_SPECS["transport"].horizon):
            key, k = jax.random.split(key)
            action, state = act(state, _to_jax(obs), k)
            obs, _, _, _ = env.step(np.asarray(action, np.float64))
            steps += 1
            d = env.sim.data._data
            hit = False
            for c in d.contact[: d.ncon]:
                g1, g2 = int(c.geom1), int(c.geom2)
                if (g1 in hand[0] and g2 in hand[1]) or (g1 in hand[1] and g2 in hand[0]):
                    hit = True
                    label = "|".join(sorted((name(g1), name(g2))))
                    pairs[label] = pairs.get(label, 0) + 1
            touching += hit
            if env._check_success():
                success = True
                break
        rows.append({"episode": episode, "success": success, "steps": steps,
                     "steps_with_hand_contact": touching, "contact_pairs": pairs})
        print(json.dumps(rows[-1]), flush=True)
    env.close()
    return {"seed": seed, "episodes": rows, "versions": build.versions()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("mode", choices=("cost", "contacts"))
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    result = cost(args.envs, args.repeats) if args.mode == "cost" else contacts(args.episodes, args.seed)
    write_results(args.out, result, indent=1)


if __name__ == "__main__":
    main()
