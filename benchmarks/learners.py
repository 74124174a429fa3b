#!/usr/bin/env python3
"""Gradient steps per second of BCQ / IQL / IRIS per observation modality, and robomimic's own
PyTorch BCQ and IQL on the same network sizes and a synthetic batch (the ratio is ours / theirs).

    python benchmarks/learners.py --out learners.json           # full size (GPU)
    python benchmarks/learners.py --quick --out /tmp/l.json     # tiny sizes, CPU, proves it runs

Batch 100 (voxels 32, as in the paper); IRIS uses sequences of 10. Image obs are 2 views of 84x84;
points and Gaussians 4096 per scene (gsrl_jax.data.modalities default); voxels 64^3 x 4.
robomimic needs `pip install robomimic` and torchvision next to torch; it is imported lazily and
skipped with a message when absent.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time
import types
from pathlib import Path


import gsrl_jax  # noqa: E402,F401  (XLA flags before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from gsrl_jax.nets.obs_encoder import ObsEncoderConfig  # noqa: E402
from gsrl_jax.rl import bcq, iql, iris  # noqa: E402
from gsrl_jax.rl.registry import LEARNERS  # noqa: E402
from gsrl_jax.rl.vae import VAEConfig  # noqa: E402
from gsrl_jax.types import Batch  # noqa: E402
from harness import write_results  # noqa: E402

ALGOS = LEARNERS
MODALITIES = ("image", "points", "voxels", "gaussians", "low_dim")
PROPRIO = {"robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,)}
ACTION_DIM = 7


def modality_spec(modality: str, quick: bool):
    if modality == "image":
        return (40, 40, 6) if quick else (84, 84, 6), jnp.uint8
    if modality in ("points", "gaussians"):
        return (64 if quick else 4096, 6 if modality == "points" else 14), jnp.float32
    if modality == "voxels":
        return (16, 16, 16, 4) if quick else (64, 64, 64, 4), jnp.float32
    return (10,), jnp.float32  # low_dim: robomimic-style object state


def obs_spec(modality: str, quick: bool):
    shape, dtype = modality_spec(modality, quick)
    spec = {k: jax.ShapeDtypeStruct(s, jnp.float32) for k, s in PROPRIO.items()}
    spec[modality] = jax.ShapeDtypeStruct(shape, dtype)
    return spec


def configs(quick: bool):
    """Full robomimic sizes, or a tiny variant of the same structure for --quick."""
    if not quick:
        return {"bcq": bcq.Config(), "iql": iql.Config(), "iris": iris.Config()}
    enc = dataclasses.replace(ObsEncoderConfig().small(), crop_size=36)
    vae = VAEConfig(latent_dim=4, kl_weight=0.05, encoder_dims=(32,), decoder_dims=(32,))
    value = bcq.Config(critic_dims=(32,), vae=vae, encoder=enc, share_encoder=True)
    return {
        "bcq": bcq.Config(critic_dims=(32,), vae=vae, encoder=enc),
        "iql": iql.Config(critic_dims=(32,), actor_dims=(32,), encoder=enc),
        "iris": iris.Config(planner_vae=dataclasses.replace(vae, gmm_modes=3), value=value,
                            rnn_hidden=16, actor_dims=(32,), encoder=enc, subgoal_horizon=3),
    }


def synthetic_batch(key, spec, lead):
    keys = jax.random.split(key, 2 * len(spec) + 3)

    def obs(offset):
        out = {}
        for i, (k, s) in enumerate(sorted(spec.items())):
            kk = keys[offset + i]
            if s.dtype == jnp.uint8:
                out[k] = jax.random.randint(kk, lead + s.shape, 0, 256).astype(jnp.uint8)
            else:
                out[k] = jax.random.uniform(kk, lead + s.shape)
        return out

    n = len(spec)
    return Batch(obs(0), jax.random.uniform(keys[-3], lead + (ACTION_DIM,), minval=-1, maxval=1),
                 jax.random.bernoulli(keys[-2], 0.1, lead).astype(jnp.float32), obs(n),
                 jax.random.bernoulli(keys[-1], 0.02, lead).astype(jnp.float32))


def time_ours(algo: str, modality: str, config, quick: bool, steps: int):
    module = ALGOS[algo]
    spec = obs_spec(modality, quick)
    batch_size = 32 if modality == "voxels" else 100  # the paper
    if quick:
        batch_size = 4
    lead = (batch_size, config.subgoal_horizon) if algo == "iris" else (batch_size,)
    batch = synthetic_batch(jax.random.PRNGKey(1), spec, lead)
    state = module.init(jax.random.PRNGKey(0), spec, ACTION_DIM, config)
    t0 = time.perf_counter()
    state, metrics = module.update(state, batch)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    state, metrics = module.update(state, batch)  # one more warm step
    jax.block_until_ready(metrics)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, metrics = module.update(state, batch)
    jax.block_until_ready((state, metrics))
    elapsed = time.perf_counter() - t0
    finite = bool(all(np.isfinite(float(v)) for v in metrics.values()))
    return {"algo": algo, "modality": modality, "batch": batch_size,
            "seq": lead[1] if len(lead) > 1 else 1, "steps": steps,
            "steps_per_s": steps / elapsed, "first_step_s": compile_s, "finite": finite}


# --- robomimic (PyTorch) --------------------------------------------------------------------------

def _import_robomimic():
    """robomimic.algo imports diffusers only for its DiffusionPolicy; when diffusers is absent we
    register empty placeholder modules so that BCQ and IQL (which never touch it) still import."""
    try:
        import diffusers  # noqa: F401
    except ImportError:
        for name in ("diffusers", "diffusers.schedulers", "diffusers.schedulers.scheduling_ddpm",
                     "diffusers.schedulers.scheduling_ddim", "diffusers.training_utils"):
            mod = types.ModuleType(name)
            mod.DDPMScheduler = mod.DDIMScheduler = mod.EMAModel = object
            sys.modules.setdefault(name, mod)
    import torch
    import robomimic.utils.obs_utils as obs_utils
    from robomimic.algo import algo_factory
    from robomimic.config import config_factory

    return torch, obs_utils, algo_factory, config_factory


def time_robomimic(algo: str, modality: str, quick: bool, steps: int, ours_config):
    try:
        torch, obs_utils, algo_factory, config_factory = _import_robomimic()
    except Exception as e:  # noqa: BLE001  (any import failure means: skip, say why)
        return {"algo": algo, "modality": modality, "skipped": f"robomimic unavailable: {e!r}"}
    try:
        return _time_robomimic(torch, obs_utils, algo_factory, config_factory, algo, modality, quick,
                               steps, ours_config)
    except Exception as e:  # noqa: BLE001  (report a robomimic-side failure, keep our numbers)
        return {"algo": algo, "modality": modality, "skipped": f"robomimic run failed: {e!r}"}


def _time_robomimic(torch, obs_utils, algo_factory, config_factory, algo, modality, quick, steps,
                    ours_config):
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    config = config_factory(algo)
    shape, _ = modality_spec(modality, quick)
    with config.values_unlocked():
        low_dim = list(PROPRIO) + (["object"] if modality == "low_dim" else [])
        config.observation.modalities.obs.low_dim = low_dim
        rgb = ["agentview_image", "robot0_eye_in_hand_image"] if modality == "image" else []
        config.observation.modalities.obs.rgb = rgb
        enc = config.observation.encoder.rgb
        enc.core_class = "VisualCore"
        enc.core_kwargs.feature_dimension = ours_config.encoder.feature_dim
        enc.core_kwargs.backbone_class = "ResNet18Conv"
        enc.core_kwargs.backbone_kwargs.pretrained = False
        enc.core_kwargs.backbone_kwargs.input_coord_conv = False
        enc.core_kwargs.pool_class = "SpatialSoftmax"
        enc.core_kwargs.pool_kwargs.num_kp = ours_config.encoder.num_kp
        enc.core_kwargs.pool_kwargs.learnable_temperature = False
        enc.core_kwargs.pool_kwargs.temperature = 1.0
        enc.core_kwargs.pool_kwargs.noise_std = 0.0
        enc.obs_randomizer_class = "CropRandomizer"
        enc.obs_randomizer_kwargs.crop_height = ours_config.encoder.crop_size
        enc.obs_randomizer_kwargs.crop_width = ours_config.encoder.crop_size
        enc.obs_randomizer_kwargs.num_crops = 1
        enc.obs_randomizer_kwargs.pos_enc = False
        a = config.algo
        a.critic.layer_dims = tuple(ours_config.critic_dims)
        if algo == "bcq":  # match our BCQ (image paper config)
            a.target_tau = ours_config.target_tau
            a.optim_params.critic.learning_rate.initial = ours_config.critic_lr
            a.optim_params.action_sampler.learning_rate.initial = ours_config.vae_lr
            v = a.action_sampler.vae
            v.latent_dim = ours_config.vae.latent_dim
            v.kl_weight = ours_config.vae.kl_weight
            v.encoder_layer_dims = tuple(ours_config.vae.encoder_dims)
            v.decoder_layer_dims = tuple(ours_config.vae.decoder_dims)
        else:
            a.actor.layer_dims = tuple(ours_config.actor_dims)
    obs_utils.initialize_obs_utils_with_config(config)
    img_shape = (3, shape[0], shape[1]) if modality == "image" else None
    key_shapes = {k: list(s) for k, s in PROPRIO.items()}
    if modality == "low_dim":
        key_shapes["object"] = list(shape)
    for k in rgb:
        key_shapes[k] = list(img_shape)
    model = algo_factory(algo_name=algo, config=config, obs_key_shapes=key_shapes,
                         ac_dim=ACTION_DIM, device=device)
    b = 4 if quick else 100

    # The batch starts on the host, as robomimic's DataLoader hands it over: its
    # process_batch_for_training moves it to the model's device (the H2D copy is part of a real
    # robomimic step). Tensors made on the GPU here failed inside robomimic with a cuda/cpu mix.
    def obs():
        out = {k: torch.rand(b, 1, *s) for k, s in PROPRIO.items()}
        if modality == "low_dim":
            out["object"] = torch.rand(b, 1, *shape)
        for k in rgb:  # raw uint8 HWC frames, as robomimic's data loader hands them over
            out[k] = torch.randint(0, 256, (b, 1, shape[0], shape[1], 3), dtype=torch.uint8)
        return out

    raw = {"obs": obs(), "next_obs": obs(), "goal_obs": None,
           "actions": torch.rand(b, 1, ACTION_DIM) * 2 - 1,
           "rewards": (torch.rand(b, 1) < 0.1).float(),
           "dones": (torch.rand(b, 1) < 0.02).float()}

    def one_step():
        batch = model.process_batch_for_training({k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()})
        batch = model.postprocess_batch_for_training(batch, obs_normalization_stats=None)
        model.train_on_batch(batch, epoch=1, validate=False)

    model.set_train()
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(2):
        one_step()
    sync()
    t0 = time.perf_counter()
    for _ in range(steps):
        one_step()
    sync()
    elapsed = time.perf_counter() - t0
    return {"algo": algo, "modality": modality, "batch": b, "steps": steps,
            "steps_per_s": steps / elapsed, "device": str(device), "torch": torch.__version__}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes on CPU (proves the script runs)")
    p.add_argument("--out", type=Path, default=None, help="write results as JSON here")
    p.add_argument("--steps", type=int, default=None, help="timed steps per case (default 50, quick 3)")
    p.add_argument("--algos", default="bcq,iql,iris")
    p.add_argument("--modalities", default=",".join(MODALITIES))
    p.add_argument("--no-torch", action="store_true", help="skip the robomimic comparison")
    args = p.parse_args(argv)
    algos = [a for a in args.algos.split(",") if a]
    modalities = [m for m in args.modalities.split(",") if m]
    for a in algos:
        if a not in ALGOS:
            p.error(f"unknown algo {a!r}; expected some of {sorted(ALGOS)}")
    for m in modalities:
        if m not in MODALITIES:
            p.error(f"unknown modality {m!r}; expected some of {list(MODALITIES)}")
    steps = args.steps or (3 if args.quick else 50)
    cfgs = configs(args.quick)
    results = {"device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind,
               "jax": jax.__version__, "python": platform.python_version(), "quick": args.quick,
               "ours": [], "robomimic": [], "ratio": []}
    # Each (algo, modality) is timed ours-then-robomimic and the JSON rewritten after each, so a
    # run stopped by a time cap keeps its finished pairs (a 100 s cap can end after our BCQ,
    # before any robomimic step; BENCHMARKS, "Learners on the GPU").
    for algo in algos:
        for modality in modalities:
            r = time_ours(algo, modality, cfgs[algo], args.quick, steps)
            results["ours"].append(r)
            print(f"ours      {algo:4s} {modality:9s} batch {r['batch']:3d}: {r['steps_per_s']:8.2f} steps/s "
                  f"(first step {r['first_step_s']:.1f} s)", flush=True)
            write_results(args.out, results)
            if args.no_torch or algo not in ("bcq", "iql") or modality not in ("image", "low_dim"):
                continue
            t = time_robomimic(algo, modality, args.quick, steps, cfgs[algo])
            results["robomimic"].append(t)
            if "skipped" in t:
                print(f"robomimic {algo} {modality}: skipped ({t['skipped']})", flush=True)
                continue
            ratio = r["steps_per_s"] / t["steps_per_s"]
            results["ratio"].append({"algo": algo, "modality": modality, "ours_over_robomimic": ratio})
            print(f"robomimic {algo:4s} {modality:9s} batch {t['batch']:3d}: {t['steps_per_s']:8.2f} "
                  f"steps/s -> ours / robomimic = {ratio:.2f}x", flush=True)
            write_results(args.out, results)
    if args.out is not None:
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
