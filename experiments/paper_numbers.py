"""The GSRL paper's reported numbers, for side-by-side tables: Tables I-IV of "Reinforcement
Learning with Generalizable Gaussian Splatting"."""

from gsrl_jax.sim.specs import TASKS  # Table I's rows, in the registry's order

# Table I: success rate (%) mean, std; keys (task, algo, modality).
_T1_ROWS = {
    "image": [(98.0, 2.0), (97.0, 1.0), (100.0, 0.0), (71.0, 2.0), (75.0, 2.0), (98.0, 0.0),
              (42.0, 6.0), (4.0, 2.0), (70.0, 3.0), (0.0, 0.0), (0.0, 0.0), (33.0, 3.0)],
    "points": [(97.5, 1.5), (99.0, 1.0), (100.0, 0.0), (68.5, 4.5), (75.0, 1.0), (97.5, 1.5),
               (28.0, 4.0), (0.0, 0.0), (58.5, 10.5), (0.0, 0.0), (0.0, 0.0), (25.0, 5.0)],
    "voxels": [(97.5, 1.5), (98.5, 1.5), (99.5, 0.5), (71.5, 0.5), (73.0, 3.0), (98.5, 0.5),
               (42.0, 6.0), (0.0, 0.0), (69.0, 3.0), (0.0, 0.0), (0.0, 0.0), (31.5, 2.5)],
    "gaussians": [(98.5, 1.5), (99.0, 1.0), (100.0, 0.0), (70.0, 2.0), (76.5, 1.5), (98.5, 0.5),
                  (48.5, 3.5), (0.0, 0.0), (70.0, 3.0), (0.0, 0.0), (0.0, 0.0), (36.0, 2.0)],
}
ALGOS = ("bcq", "iql", "iris")
MODALITIES = ("image", "points", "voxels", "gaussians")

TABLE1 = {
    (task, algo, modality): _T1_ROWS[modality][ti * 3 + ai]
    for modality in MODALITIES
    for ti, task in enumerate(TASKS)
    for ai, algo in enumerate(ALGOS)
}

# Table II: BCQ success (%) vs number of Gaussians.
TABLE2 = {
    "lift": {2048: 98.5, 4096: 99.0, 8192: 98.5},
    "can": {2048: 61.0, 4096: 68.0, 8192: 70.0},
    "square": {2048: 35.0, 4096: 47.5, 8192: 48.5},
}

# Table III: encoder training steps -> (PSNR, BCQ success Lift, Can, Square).
TABLE3 = {3500: (25.9, 97.5, 70.5, 42.0), 9500: (28.8, 97.5, 71.0, 43.0),
          15000: (31.5, 97.0, 71.5, 44.5), 25000: (33.7, 98.5, 70.0, 48.5)}

# Table IV: encoder ablations -> (PSNR, SSIM, LPIPS).
TABLE4 = {
    "w/o feat_inp": (31.62, 0.979, 0.081),
    "w/o refine": (32.24, 0.971, 0.062),
    "prediction depth": (33.69, 0.985, 0.041),
    "real depth": (33.91, 0.987, 0.038),
}
