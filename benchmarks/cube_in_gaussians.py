"""How much of Lift's cube the frozen encoder's Gaussians hold, and where they put it.

No learning: for dataset steps of a run's Lift data, the run's frozen encoder makes the policy's
Gaussians; those whose colour is the cube's red are picked (robosuite's cube is pure red, rgba
1 0 0 1, so under the scene's lights its pixels keep red well above green and blue), and per
step one reads:
  - how many red Gaussians there are, per camera, and how many lie within 3 cm of the cube;
  - the red Gaussians' mean xy against the cube's true xy (cm), per camera and over both.
Lift places the cube uniformly in a 6 cm square (robosuite's UniformRandomSampler, +-3 cm), so a
guess of the square's centre is off by about 2.3 cm in xy; a reading must beat that to help.
Variants: the encoder's own `num_gaussians` (the cpu preset keeps 512 of the 2048 pixels, one
per 4 along each image row) against every pixel; predicted depth against the cameras' true depth
(the paper's Table IV "real depth", through the same encoder).

    python benchmarks/cube_in_gaussians.py --dataset D.hdf5 --encoder ENCODER_DIR [--every 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import gsrl_jax  # noqa: F401  (XLA flags before jax starts)

import jax
import jax.numpy as jnp
import numpy as np

from gsrl_jax.data.modalities import cameras_from_obs
from gsrl_jax.data.robomimic_io import RobomimicDataset, camera_keys
from gsrl_jax.encoder.model import encode
from gsrl_jax.encoder.train import load_encoder
from harness import write_results

CAMERAS = ("agentview", "robot0_eye_in_hand")
IS_HAND = (False, True)
SQUARE_HALF = 0.03  # robosuite Lift: the cube's x and y are drawn from [-0.03, 0.03]


def is_red(rgb: np.ndarray) -> np.ndarray:
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return (r > 0.25) & (r > 2.0 * g) & (r > 2.0 * b)


def read_steps(dataset: Path, every: int) -> dict[str, np.ndarray]:
    keys = ["cube_pos"] + [camera_keys(c)[k] for c in CAMERAS for k in ("image", "depth", "intrinsics", "extrinsics")]
    out = {k: [] for k in keys}
    with RobomimicDataset(dataset) as data:
        for name in data.demo_names():
            for k in keys:
                out[k].append(data.read(name, f"obs/{k}")[::every])
    return {k: np.concatenate(v) for k, v in out.items()}


def readings(params, obs: dict[str, np.ndarray], real_depth: bool) -> dict:
    n_steps = obs["cube_pos"].shape[0]

    @jax.jit
    def one(o):
        images = jnp.stack([o[camera_keys(c)["image"]] for c in CAMERAS]).astype(jnp.float32) / 255.0
        cams = cameras_from_obs(o, CAMERAS)
        depths = None
        if real_depth:
            depths = jnp.stack([o[camera_keys(c)["depth"]].astype(jnp.float32).reshape(images.shape[1:3])
                                for c in CAMERAS])
        g = encode(params, images, cams, is_hand=IS_HAND, depths=depths)
        return g.means, g.colors, g.opacities

    per_view = None
    counts, near, err = ({c: [] for c in CAMERAS + ("both",)} for _ in range(3))
    for i in range(n_steps):
        o = {k: jnp.asarray(v[i]) for k, v in obs.items() if k != "cube_pos"}
        means, colors, opac = (np.asarray(a) for a in one(o))
        means, colors = means.reshape(-1, 3), colors.reshape(-1, 3)
        if per_view is None:
            per_view = means.shape[0] // len(CAMERAS)
        cube = obs["cube_pos"][i]
        red = is_red(colors) & (np.asarray(opac).reshape(-1) > 0)
        view = np.repeat(np.arange(len(CAMERAS)), per_view)
        for c, sel in [(c, view == v) for v, c in enumerate(CAMERAS)] + [("both", np.ones_like(red))]:
            pick = red & sel
            counts[c].append(int(pick.sum()))
            near[c].append(int((pick & (np.linalg.norm(means - cube, axis=-1) < 0.03)).sum()))
            if pick.any():
                err[c].append(float(np.linalg.norm(means[pick, :2].mean(0) - cube[:2])))
    return {"gaussians_per_view": per_view,
            **{c: {"red_median": float(np.median(counts[c])), "red_within_3cm_median": float(np.median(near[c])),
                   "steps_with_red": len(err[c]), "steps": n_steps,
                   "xy_error_cm_mean": 100 * float(np.mean(err[c])) if err[c] else None,
                   "xy_error_cm_median": 100 * float(np.median(err[c])) if err[c] else None}
               for c in CAMERAS + ("both",)}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--encoder", type=Path, required=True, help="the run's encoder folder (…/encoder)")
    ap.add_argument("--every", type=int, default=5, help="every n-th step of each demo")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    obs = read_steps(args.dataset, args.every)
    base = load_encoder(args.encoder)
    xy = obs["cube_pos"][:, :2]
    guess = float(np.linalg.norm(xy - xy.mean(0), axis=-1).mean()) * 100
    rows = []
    for label, n in [(f"{base.config.num_gaussians} (the encoder's)", base.config.num_gaussians), ("every pixel", None)]:
        params = dataclasses.replace(base, config=dataclasses.replace(base.config, num_gaussians=n))
        for real in (False, True):
            t0 = time.time()
            row = {"num_gaussians": label, "real_depth": real, **readings(params, obs, real), "seconds": time.time() - t0}
            print(json.dumps(row), flush=True)
            rows.append(row)
    print(f"the data's cube xy about its mean: {guess:.2f} cm")
    if args.out:
        write_results(args.out, {"dataset": str(args.dataset), "encoder": str(args.encoder), "every": args.every,
                                 "cube_xy_about_mean_cm": guess, "rows": rows,
                                 "machine": platform.processor() or platform.machine(),
                                 "versions": {"jax": jax.__version__}, "date": time.strftime("%Y-%m-%d")})


if __name__ == "__main__":
    main()
