"""Scripted experts: success rates and demo throughput, in the MJX port and in robosuite itself.

    python benchmarks/experts.py --tasks lift,can,square,transport --mjx-envs 64 \
        --robosuite-episodes 10 --seed 0 --out experts.json

Per task, (a) one jit(vmap) batch of --mjx-envs expert episodes in the MJX port (the rollout of
gsrl_jax.data.generate, stopped once every env has succeeded; robomimic's horizons, 400 and
Transport 700), reporting success, the lengths of the successful episodes, compile time and
successful demos per minute with and without the compile; (b) --robosuite-episodes episodes of
the same expert closed-loop in robosuite on the CPU. `--mjx-envs 0` or `--robosuite-episodes 0`
skips a side. The JSON is rewritten (atomically) after every side of every task, so a run that
is stopped keeps what finished. Every number comes from this run on this machine.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
import time
from pathlib import Path


import gsrl_jax  # noqa: E402,F401  (XLA flags before jax starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from gsrl_jax.data.experts import EXPERT_TASKS, make_expert  # noqa: E402
from gsrl_jax.io_utils import atomic_path  # noqa: E402
from harness import write_results  # noqa: E402


def log(msg: str) -> None:
    print(f"[experts {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def summary(res: dict, leave_out: tuple[str, ...]) -> str:
    """One log line of a side's results, without its per-episode lists."""
    return json.dumps({k: v for k, v in res.items() if k not in leave_out}, default=str)


def length_stats(lengths: list[int]) -> dict:
    return {"mean_success_length": float(np.mean(lengths)) if lengths else None,
            "median_success_length": float(np.median(lengths)) if lengths else None}


def mjx_side(task: str, num_envs: int, batches: int, seed: int,
             save_dir: Path | None = None) -> dict:
    """Success and throughput of `batches` batches of `num_envs` vmapped expert episodes."""
    from gsrl_jax.data.generate import Rollout
    from gsrl_jax.sim.env import make_env

    t0 = time.perf_counter()
    env = make_env(task)
    # stop_after=0: a batch ends at the step where its last env succeeds (or at the horizon)
    rollout = Rollout(env, make_expert(task), env.horizon, stop_after=0)
    setup_s = time.perf_counter() - t0
    log(f"{task} mjx: env built in {setup_s:.1f} s, "
        f"compiling {num_envs} envs x {env.horizon} steps")
    run, compile_s = rollout.compile_expert(num_envs)
    log(f"{task} mjx: compiled in {compile_s:.1f} s")
    success, unstable, ok_lengths, run_s, steps_run = [], [], [], [], []
    for i in range(batches):
        # the keys of gsrl_jax.data.generate.expert_success_rate's batch i
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 10_000 + i), num_envs)
        t0 = time.perf_counter()
        flats, _, _, succ, unst = jax.device_get(run(keys))
        run_s.append(time.perf_counter() - t0)
        # control steps the while loop ran: states past the stop stay zero (time included)
        steps_run.append(int(np.count_nonzero(np.any(flats[:, 1:] != 0, axis=(0, 2)))))
        if save_dir is not None:  # the episodes' states, to study failures afterwards
            save_dir.mkdir(parents=True, exist_ok=True)
            with atomic_path(save_dir / f"{task}_mjx_batch{i}.npz") as tmp, open(tmp, "wb") as f:
                np.savez(f, keys=np.asarray(jax.random.key_data(keys)) if jax.dtypes.issubdtype(
                    keys.dtype, jax.dtypes.prng_key) else np.asarray(keys),
                    flats=flats[:, : steps_run[-1] + 1], success=succ[:, : steps_run[-1]],
                    unstable=unst)
        for s, u in zip(succ, unst):
            hit = np.flatnonzero(s)
            ok = bool(hit.size) and not bool(u)
            success.append(ok)
            unstable.append(bool(u))
            if ok:
                ok_lengths.append(int(hit[0] + 1))
        log(f"{task} mjx: batch {i + 1}/{batches}: "
            f"{int(np.sum(success))}/{len(success)} succeeded, "
            f"{steps_run[-1]} steps in {run_s[-1]:.1f} s")
    n_ok, total_run = len(ok_lengths), float(np.sum(run_s))
    return {
        "envs_per_batch": num_envs, "batches": batches, "episodes": len(success), "successes": n_ok,
        "success_rate": n_ok / len(success), "unstable": int(np.sum(unstable)),
        "horizon": env.horizon, "success_lengths": ok_lengths, **length_stats(ok_lengths),
        "setup_s": setup_s, "compile_s": compile_s, "run_s": run_s, "steps_run": steps_run,
        "env_steps_per_s": float(np.sum(steps_run)) * num_envs / total_run,
        "demos_per_min": 60.0 * n_ok / total_run,
        "demos_per_min_with_compile": 60.0 * n_ok / (total_run + compile_s),
        "device": str(jax.devices()[0]), "seed": seed,
    }


def robosuite_side(task: str, episodes: int, seed: int, time_limit_s: float | None) -> dict:
    from gsrl_jax.data.experts.robosuite_rollout import robosuite_success_rate

    def on_episode(i, ok, length, seconds):
        log(f"{task} robosuite: episode {i + 1}/{episodes}: {'success' if ok else 'FAIL'} "
            f"at {length} steps, {seconds:.1f} s")

    # the expert's jitted step runs next to robosuite, on the CPU, even on a GPU machine
    with jax.default_device(jax.devices("cpu")[0]):
        res = robosuite_success_rate(task, episodes, seed=seed, progress=False,
                                     on_episode=on_episode, time_limit_s=time_limit_s)
    res["demos_per_min"] = 60.0 * res["successes"] / res["seconds"] if res["seconds"] else None
    res["env_steps_per_s"] = res["env_steps"] / res["seconds"] if res["seconds"] else None
    return res


def machine() -> dict:
    from gsrl_jax.sim.build import versions

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import jaxlib

    return {"device": str(jax.devices()[0]), "cpu": cpu, "platform": platform.platform(),
            "jax": jax.__version__, "jaxlib": jaxlib.__version__, **versions(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default=",".join(EXPERT_TASKS),
                   help="comma-separated, from " + ",".join(EXPERT_TASKS))
    p.add_argument("--mjx-envs", type=int, default=64, help="vmapped envs per batch; 0 skips MJX")
    p.add_argument("--mjx-batches", type=int, default=1)
    p.add_argument("--robosuite-episodes", type=int, default=20, help="0 skips robosuite")
    p.add_argument("--robosuite-time-limit-s", type=float, default=None,
                   help="per task: start no robosuite episode after this much time")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-episodes", default=None,
                   help="folder: also save each MJX batch's keys, states and success (npz)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    bad = [t for t in tasks if t not in EXPERT_TASKS]
    if bad or not tasks:
        p.error(f"--tasks: unknown {bad}; expected a comma-separated list from {EXPERT_TASKS}")
    if args.mjx_envs < 0 or args.robosuite_episodes < 0 or args.mjx_batches < 1:
        p.error("--mjx-envs and --robosuite-episodes must be >= 0, --mjx-batches >= 1")

    results = {"command": " ".join(["python3", "benchmarks/experts.py"] + sys.argv[1:]),
               "args": vars(args), **machine(), "tasks": {}, "complete": False}
    out = Path(args.out)

    def save():
        write_results(out, results, default=str)

    log(f"{results['device']}, jax {results['jax']}, tasks {tasks}")
    save()
    for task in tasks:
        res = results["tasks"].setdefault(task, {})
        if args.mjx_envs:
            t0 = time.perf_counter()
            try:
                res["mjx"] = mjx_side(task, args.mjx_envs, args.mjx_batches, args.seed,
                                     Path(args.save_episodes) if args.save_episodes else None)
            except Exception as e:  # keep the other tasks' numbers
                res["mjx"] = {"error": f"{type(e).__name__}: {e}"}
            res["mjx"]["wall_s"] = time.perf_counter() - t0
            log(f"{task} mjx: {summary(res['mjx'], ('success_lengths', 'run_s', 'steps_run'))}")
            save()
        if args.robosuite_episodes:
            try:
                res["robosuite"] = robosuite_side(task, args.robosuite_episodes, args.seed,
                                                  args.robosuite_time_limit_s)
            except Exception as e:
                res["robosuite"] = {"error": f"{type(e).__name__}: {e}"}
            log(f"{task} robosuite: {summary(res['robosuite'], ('lengths', 'success'))}")
            save()
    results["complete"] = True
    save()
    log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
