"""Run presets: `cpu` (a fresh 2-core machine, <= 20 min) and `gpu` (the paper's scale).

Each field names its source. The cpu preset keeps every stage real but small: few demos,
small images and networks, few steps and rollouts, a short horizon.
"""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    num_demos: int  # kept successful demos (paper / robomimic PH: 200)
    demo_batch_size: int  # expert episodes rolled out together (vmapped) per generation batch
    # Max control steps of an expert episode; None: the task's horizon. Demos longer than the
    # evaluation horizon show behaviour a rollout never reaches, and a batch where one expert
    # fails runs to this limit, not to 400 steps.
    demo_horizon: int | None
    # DART's noise injection in the expert episodes (gsrl_jax.data.generate.Rollout): the largest
    # per-episode noise scale on the executed arm deltas; 0 records the experts' own paths
    demo_perturbation: float
    image_size: int  # policy camera resolution (robomimic image datasets: 84)
    # How the port draws every camera image of the run, demos, training views and evaluations
    # alike (gsrl_jax.sim.render.config_from_spec): "flat", the renderer's default look, or
    # "mujoco:4:triangles", MuJoCo's lighting of the meshes' own triangles with robosuite's 4x
    # MSAA, which is what robosuite's own cameras show
    render_look: str
    # encoder (paper Sec. IV): multi-view data and the two training stages
    multiview_states: int  # demo states rendered from all views
    multiview_arc_views: int  # extra cameras on an arc around the workspace
    encoder_image_size: int  # encoder training resolution (issue 7: 128)
    encoder_depth_steps: int  # stage 1 (depth L1)
    encoder_render_steps: int  # stage 2 (L_r + 0.15 L_recon); paper Table III: 25k steps total
    # stage-2 splat tiles keep this many nearest Gaussians (RasterConfig.capacity); a tile that
    # overflows drops the farther ones and blurs the render (encoder.train.warn_if_tiles_overflowed)
    encoder_raster_capacity: int
    num_gaussians: int  # Gaussians fed to the policy (paper Table II: 2048 / 4096 / 8192)
    # Gaussians the encoder makes per observation (model.stratified_indices), before the
    # workspace crop; 0: one per pixel. "empty" crop fill needs it equal to num_gaussians;
    # "compact" chooses the policy's num_gaussians among the cropped ones.
    encoder_gaussians: int
    # Paper Table IV "real depth" ablation: the encoder trains and acts on the cameras' true
    # depth instead of its predicted depth. Every preset keeps the paper's method (False).
    real_depth: bool
    # What replaces the Gaussians the workspace crop removes (modalities.ModalityConfig.crop_fill):
    # "empty" slots keep the policy's set a fixed function of the images; "resample" redraws kept ones.
    gaussian_crop_fill: str
    # Keypoints of the points / Gaussians set encoder (ObsEncoderConfig.set_keypoints; 0: the
    # paper's SetTransformer alone)
    set_keypoints: int
    # What scores those keypoints (ObsEncoderConfig.set_keypoint_scores): "features" (the
    # attention blocks' output) or "content" (each element's own appearance, not its position)
    set_keypoint_scores: str
    # Width of the set encoder's attention blocks (ObsEncoderConfig.set_dim); 0: the learner's
    # own (128, or 16 with small_networks)
    set_width: int
    # "bfloat16": the set encoder's activations in bfloat16 over float32 parameters
    # (ObsEncoderConfig.set_compute_dtype); "float32" everywhere else
    set_compute_dtype: str
    # Where the set encoder places each point or Gaussian (ObsEncoderConfig.set_frame):
    # "world_and_hands", or "hands" alone, the hands' world positions then left out as well
    set_frame: str
    num_points: int  # point-cloud modality size (same as the Gaussians)
    voxel_resolution: int  # voxel modality grid side (paper Sec. V-A: 64)
    # learner (robomimic image protocol: 600 epochs x 500 steps, batch 100; voxels 32)
    learner_steps: int
    eval_every: int
    batch_size: int
    voxel_batch_size: int
    # Batches drawn and gathered on the device from the dataset held there (data.device_sampler)
    # instead of formed in numpy and copied in each step.
    sample_on_device: bool
    small_networks: bool  # ObsEncoderConfig.small() and narrow heads (CPU only)
    # Every learner learning rate is raised to at least this (0: the algorithms' own rates).
    # robomimic's 1e-4 rates assume 10^5 steps; a few thousand steps need larger ones.
    learner_lr_floor: float
    # Every learner learning rate decays along a half cosine to 0 over `learner_steps`
    # (rl.common.adam); False: constant rates, as robomimic's configs for these learners have.
    learner_lr_decay: bool
    # KL weight of IRIS's subgoal cVAE (the paper: 5e-4). With its unconditioned GMM prior a
    # weak KL lets the posteriors drift from the prior, so prior samples decode to subgoals
    # far from any data; that takes many steps and much data to close.
    planner_kl_weight: float
    # What IRIS's planner predicts and its actor is conditioned on (iris.Config.subgoal):
    # "features", all of the observation encoder's output, or "proprio", the hands' part of it.
    iris_subgoal: str
    # BCQ's and IQL's networks read their shared encoder's features standardized by running
    # moments, as IRIS's always do (bcq/iql.Config.standardize_features); False: robomimic's, raw.
    bcq_iql_standardize_features: bool
    # Rollouts act with an exponential moving average of the networks' parameters of this decay
    # (rl.policy_average); 0: with the last parameters, as robomimic does.
    policy_average_decay: float
    # Weight of IRIS's auxiliary loss that reads the dataset's object state back from the
    # observation encoder's features (rl.object_targets: a training target only, never an input
    # to the policy); 0: the paper's learners. BCQ and IQL have no such loss and ignore it.
    aux_object_weight: float
    # Steps of training the learner's observation encoder, before the learner starts, to read the
    # dataset's object state (rl.object_pretraining: a training label only, never an input to the
    # policy); 0: the paper's learners, whose encoder starts at random. Every learner starts from
    # it (its `load_encoder`); BCQ's and IQL's networks then share it where it stays frozen.
    object_pretrain_steps: int
    # Observations per pretraining step, each an independent draw; 0: as many as a learner's
    # batch holds (batch x sequence).
    object_pretrain_batch: int
    # The learner keeps that pretrained encoder as it is (each learner's Config.freeze_encoder), which also
    # spares every update the gradient through the set encoder; False: its losses go on training it.
    freeze_pretrained_encoder: bool
    # During that pretraining each sample's object moves, in its set and in its label, by up to
    # this many metres horizontally (gsrl_jax.data.object_shift: new placements from recorded
    # ones); 0: the recorded placements only.
    object_pretrain_shift: float
    # That pretraining also reads views the simulator renders again from the dataset's states
    # with their untouched objects placed anew by the task's reset sampler, this many per
    # eligible state (gsrl_jax.data.object_replacement: exact images and labels of placements
    # the demos lack); 0: the recorded views only.
    object_pretrain_replacements: int
    # The share of each pretraining batch drawn from those re-placed views.
    object_pretrain_replaced_share: float
    # Training batches of point and Gaussian sets are translated by a random horizontal offset of
    # up to this many metres per sample, the hands with them (gsrl_jax.data.scene_shift: the sets'
    # analogue of robomimic's random crops); 0: none, as in the paper.
    scene_shift: float
    # evaluation (robomimic: 50 rollouts, the task's horizon)
    num_rollouts: int
    horizon: int | None  # None: the task's robomimic horizon
    video_envs: int
    # Compile the evaluation's rollout on a background thread while the stages before the first
    # evaluation run (evaluate.Rollout.compile_ahead); the stages it runs beside slow down by
    # the share of the cores it takes.
    compile_eval_ahead: bool
    # Build the object pretraining's re-placed views on a background thread while the encoder
    # trains (experiments/replacements_ahead.py); the same file either way.
    replacements_ahead: bool
    checkpoint_every: int


GPU = Preset(
    name="gpu",
    render_look="flat",  # RenderConfig's default
    num_demos=200,  # paper Sec. V: 200 PH demos per task
    demo_batch_size=64,
    demo_horizon=None,
    demo_perturbation=0.0,  # robomimic's PH demos are unperturbed human teleoperation
    image_size=84,  # robomimic image observations
    multiview_states=400,
    multiview_arc_views=6,
    encoder_image_size=128,
    encoder_depth_steps=10_000,
    encoder_render_steps=15_000,  # 25k total, the paper's best row of Table III
    # 1024 (RasterConfig's default) overflowed 27.5 of 64 tiles at 128 px with two 128x128
    # sources; 2048 overflowed none in 300 steps (BENCHMARKS, "Encoder training at 128x128")
    encoder_raster_capacity=2048,
    num_gaussians=8192,  # paper Table II largest (Table I setting)
    encoder_gaussians=8192,  # the policy's set, chosen before the crop
    real_depth=False,
    gaussian_crop_fill="empty",  # ours; see the CPU preset
    set_keypoints=32,  # robomimic's image keypoints (SpatialSoftmax num_kp)
    set_keypoint_scores="features",  # ObsEncoderConfig's
    set_width=0,  # ObsEncoderConfig's 128 (the paper gives no SetTransformer width)
    set_compute_dtype="float32",  # the paper's (PyTorch's default) precision
    set_frame="world_and_hands",  # ObsEncoderConfig's
    num_points=8192,
    voxel_resolution=64,  # paper Sec. V-A: 64^3
    learner_steps=300_000,  # robomimic: 600 epochs x 500 gradient steps
    eval_every=30_000,  # robomimic evaluates every 50 epochs (25k steps); ~10 evaluations
    batch_size=100,  # paper Sec. V-A
    voxel_batch_size=32,  # paper Sec. V-A
    # an H100 formed < 4 IRIS batches/s of 100 x 10 x 4096 Gaussians in numpy (BENCHMARKS, gpu_fast)
    sample_on_device=True,
    small_networks=False,
    learner_lr_floor=0.0,  # robomimic's rates
    learner_lr_decay=False,  # robomimic's constant rates
    planner_kl_weight=5e-4,  # the paper (= gsrl_jax.rl.iris.Config)
    iris_subgoal="features",  # iris.Config's
    bcq_iql_standardize_features=False,  # robomimic feeds its networks raw features
    policy_average_decay=0.0,  # robomimic rolls out the last parameters
    aux_object_weight=0.0,  # the paper's learners
    object_pretrain_steps=0,  # the paper's learners
    object_pretrain_batch=0,
    freeze_pretrained_encoder=False,
    object_pretrain_shift=0.0,
    object_pretrain_replacements=0,
    object_pretrain_replaced_share=0.5,  # as many re-placed views as recorded ones
    scene_shift=0.0,  # the paper's training batches
    num_rollouts=50,  # robomimic
    horizon=None,
    video_envs=4,
    compile_eval_ahead=False,  # not measured on a GPU host yet
    replacements_ahead=False,  # no preset on a GPU host re-places objects
    checkpoint_every=10_000,
)

CPU = Preset(
    name="cpu",
    render_look="flat",  # RenderConfig's default
    # 40: IRIS on the true state scores 86% best over seeds 0-2 with them, 53% with 10
    # (BENCHMARKS, "The ceiling"); on Gaussians they pay off once the set encoder is pretrained
    # on the object state below, which needs their placements too
    num_demos=40,
    demo_batch_size=44,  # the experts succeed >= 95%: one batch usually suffices
    demo_horizon=120,  # the evaluation horizon below
    # DART noise of 0.3 scored 31.9% best and 19.4% final over seeds 0-2, against 45.8% and
    # 36.1% here, with 18-40% longer demos (BENCHMARKS, "The demos' states perturbed")
    demo_perturbation=0.0,
    image_size=32,
    multiview_states=24,
    multiview_arc_views=2,
    encoder_image_size=32,
    encoder_depth_steps=150,
    encoder_render_steps=150,
    encoder_raster_capacity=1024,  # RasterConfig's default; 32 px sources hold 2048 Gaussians
    num_gaussians=512,
    # The policy's 512 chosen from every pixel inside a box around the hand and cube held 3x the
    # cube's Gaussians and scored 33.3% best over seeds 0-2 (45.8% here), at 4x the encoding and
    # evaluation cost (BENCHMARKS, "512 of every pixel's Gaussians")
    encoder_gaussians=512,
    real_depth=False,
    # Over seeds 0-2: best 45.8% (final 36.1%) against 43.1% (36.1%) with "resample", which is
    # no measured difference at 24 rollouts; "empty" costs nothing and gives one set per state
    # (BENCHMARKS, "without resampling").
    gaussian_crop_fill="empty",
    # Eight keypoints scored by each Gaussian's own appearance, so that one follows the red cube
    # wherever it is placed: over seeds 0-2 the preset scored 95.8 / 54.2 / 58.3% at step 3000
    # and 83.3 / 87.5 / 79.2% at 4500, against 75.0 / 45.8 / 58.3% and 70.8 / 66.7 / 87.5% with
    # no keypoints (BENCHMARKS, "Keypoints that follow the cube"; an Intel Xeon: on an AMD EPYC,
    # where the same code draws other data, the preset scored 79.2 / 75.0 / 62.5% at 4500, "The
    # cpu preset on an AMD EPYC machine"). They cost ~80 s of pretraining
    # and ~50-100 s of evaluation, where the set encoder runs on raw Gaussians. Keypoints scored
    # by the attention features placed the cube no closer in set_encoder_probe, and the paper's
    # SetTransformer has none.
    set_keypoints=8,
    set_keypoint_scores="content",
    set_width=0,  # ObsEncoderConfig.small()'s 16
    set_compute_dtype="float32",  # this CPU has no bfloat16 arithmetic
    set_frame="world_and_hands",
    num_points=512,
    # 64^3 made IRIS take 43 s per step on 2 cores (its actor, planner and value nets each
    # encode batch x sequence grids), 11 h for the preset's 1000 steps; 16^3 has 64x fewer
    # voxels, as the 32 px images have ~7x fewer pixels than 84 px (BENCHMARKS, cpu preset row).
    voxel_resolution=16,
    # IRIS on Lift state with the shared standardized encoder: 17/24 at 1000 steps, 19/24 at
    # 2000; a set encoder on Gaussians localizes the cube to 5.9 / 2.8 cm after 250 / 500 steps
    # of 384 sets (BENCHMARKS, "The cpu preset learns Lift"), so the steps the budget allows help.
    # With the frozen pretrained encoder an update runs on precomputed features (~40 steps/s);
    # over seeds 0-2 the same training scored 59.7 / 62.5 / 65.3% at steps 1500 / 2250 / 3000
    # (BENCHMARKS, "Re-placed objects"), and with keypoints that follow the cube 69.4% at 3000
    # and 83.3% at 4500 (the 1500 steps cost ~10 s). On the AMD machine the same runs resumed
    # from step 4500 scored 72.2 / 81.9 / 80.6 / 72.2% at 4500 / 6000 / 7500 / 9000 over seeds
    # 0-2 (BENCHMARKS, "More learner steps"). One evaluation, at the end: each costs ~3 minutes.
    learner_steps=6000,
    eval_every=6000,
    batch_size=32,
    voxel_batch_size=8,
    sample_on_device=False,  # where host and device are one CPU, numpy batches cost no copy
    small_networks=True,
    learner_lr_floor=1e-3,  # IRIS on Lift state, 9 demos, 1500 steps: actor MSE 0.044 at 1e-4, 0.014 at 1e-3
    # A cosine decay to 0 over the 1500 steps scored 38.9% best and 33.3% final over seeds 0-2,
    # against 45.8% and 36.1% here (BENCHMARKS, "A cosine learning-rate decay")
    learner_lr_decay=False,
    planner_kl_weight=1.0,  # robomimic GLConfig default; 5e-4 here: planned subgoals 15-18 cm off
    # The last parameters: acting with a 0.995 average of the same training runs scored 19.4% best
    # and 6.9% final over seeds 0-2, against 45.8% and 36.1% (BENCHMARKS, "A parameter average")
    iris_subgoal="features",
    # Standardized, BCQ / IQL on Gaussians scored 4/24 / 9/24 against 0/24 / 8/24 raw (seed 0, one
    # run each; BENCHMARKS, "Every learner starts from the pretrained encoder"): not adopted
    bcq_iql_standardize_features=False,
    policy_average_decay=0.0,
    # The auxiliary object loss at weight 1 scored 40.3% best over seeds 0-2 with 40 demos and 320
    # compact slots, and 7/24 then 6/24 on seed 0 with this preset's 10 (BENCHMARKS, "An auxiliary
    # object loss"): no gain, so the paper's learners.
    aux_object_weight=0.0,
    # IRIS's set encoder first learns to read the object state for 750 steps, half of each batch
    # from views re-rendered with the cube placed anew, then stays frozen. The object state is a
    # training label only; the policy acts on Gaussians from predicted depth (BENCHMARKS, "A set
    # encoder pretrained to read the cube", "Re-placed objects"). IRIS only: BCQ and IQL skip it.
    # 400 steps took 2.1 minutes off the run and scored 17/24 on seed 0 against 19/24 here
    # (BENCHMARKS, "The cpu preset on an AMD EPYC machine").
    object_pretrain_steps=750,
    # 160 observations a step instead of the learner's 32 x 10: the stage took 146.6 s against
    # 296.9 s, and the preset scored 83.3% over seeds 0-2 in 16.1 minutes on seed 0 (BENCHMARKS,
    # "The cpu preset at 6000 learner steps")
    object_pretrain_batch=160,
    freeze_pretrained_encoder=True,
    object_pretrain_shift=0.0,  # +-3 cm shifts of the recorded Gaussians: no gain over two seeds
    # Without the re-placed views (94.5 s of the budget) seed 0 scored 19/24 against 20/24 with
    # them; seeds 1 and 2 were not measured (BENCHMARKS, "Keypoints that follow the cube")
    object_pretrain_replacements=1,
    object_pretrain_replaced_share=0.5,
    scene_shift=0.0,  # measured on seed 0 only (BENCHMARKS, "Random scene translation")
    num_rollouts=24,  # 12 could not tell 1/12 from 3/12 across seeds; 24 in one batched unroll
    horizon=120,  # a scripted Lift demo succeeds in ~60-100 control steps
    video_envs=1,
    # From empty caches on the idle machine the evaluation took 184.1 s compiled ahead against
    # 372.1 s compiled at its call; the re-placed views' two stages that the compile ran beside
    # took 147.8 s against 94.5 s, and the pretraining 306.9 s against 302.6 s (BENCHMARKS,
    # "The evaluation's compile, started ahead")
    compile_eval_ahead=True,
    # Built beside the encoder, the re-placed views took 48 s off their own stage and added about
    # as much to the encoder and the pretraining: the evaluation's compile ahead already fills the
    # idle core (same results, 1226.8 s against 1200.5 s idle; BENCHMARKS, "The cpu preset on an
    # AMD EPYC machine")
    replacements_ahead=False,
    checkpoint_every=1500,  # each save costs ~0.8 s; a resumed run repeats at most 1500 steps (~14 s)
)

# One H100, empty caches, <= 9 minutes wall for a whole Lift cell: the paper's data, cameras,
# algorithms and evaluation protocol, with the sizes that set the cost cut to fit (each says
# why). `gpu` stays the paper's protocol.
GPU_FAST = dataclasses.replace(
    GPU,
    name="gpu_fast",
    num_demos=200,  # paper Sec. V: 200 demos per task
    # one batch covers 200 demos at the experts' 99.6% Lift success (255/256 on an H100); two
    # batches of 128 took 93 s there, most of it per-step latency that a wider batch shares
    demo_batch_size=256,
    demo_horizon=150,  # scripted Lift experts succeed in 38-100 control steps (BENCHMARKS, experts)
    image_size=84,  # robomimic image observations
    multiview_states=200,
    multiview_arc_views=6,
    # 64 px: the encoder's convolutions need multiples of 16, and 2 x 64^2 pixels hold the
    # policy Gaussians below; the paper trains at 128
    encoder_image_size=64,
    # our choice for the budget (the paper: 10k + 15k); an H100 ran 46 depth and 50 render
    # steps/s at these sizes
    encoder_depth_steps=1500,
    encoder_render_steps=1000,
    encoder_raster_capacity=1024,  # two 64^2 sources: 8192 Gaussians over 16 tiles
    # Paper Table II's smallest row, where Lift "is unaffected". With 4096 Gaussians and width
    # 128, IRIS's update (100 x 12 sets through one encoder) asked an H100 for 54.9 GiB at once
    # and failed; XLA's CPU cost model gives it 8.6 TFLOP and 1083 GB moved per step, against
    # 1.26 TFLOP and 318 GB at 2048 Gaussians and width 64 (BENCHMARKS, gpu_fast).
    num_gaussians=2048,
    encoder_gaussians=2048,
    num_points=2048,
    set_width=64,
    # An H100 ran this IRIS update at 12.7 steps/s in float32 and 21.9 in bfloat16; a bfloat16
    # encoding stays within 5% of the float32 one and its gradient within 0.99 cosine
    # (tests/test_nets.py); its effect on success is not measured yet (BENCHMARKS, gpu_fast)
    set_compute_dtype="bfloat16",
    voxel_resolution=32,  # our choice for the budget; the paper: 64^3
    # What the 9 minutes leave after the data and the encoder; every evaluation is checkpointed,
    # so a cut-off run still has its evaluations in progress.json
    learner_steps=3000,
    eval_every=1000,
    learner_lr_floor=1e-3,  # a few thousand steps need the cpu preset's rates (measured there)
    planner_kl_weight=1.0,  # the cpu preset's setting for short runs (measured there)
    num_rollouts=50,  # robomimic
    horizon=400,  # robomimic's Lift horizon
    video_envs=4,
    checkpoint_every=1000,
)

# The test suite's smoke test: every stage runs, nothing is expected to learn.
TINY = dataclasses.replace(
    CPU, name="tiny", num_demos=2, demo_batch_size=2, image_size=16, multiview_states=4,
    multiview_arc_views=2,  # stage 2 needs 3 global views: a target and two sources
    encoder_image_size=16, encoder_depth_steps=2, encoder_render_steps=2, num_gaussians=64, encoder_gaussians=64,
    num_points=64, voxel_resolution=8, learner_steps=4, eval_every=2, batch_size=4, voxel_batch_size=2,
    object_pretrain_steps=2,
    num_rollouts=2, horizon=3, video_envs=1, checkpoint_every=2,
    compile_eval_ahead=True,  # the smoke test runs the threaded compile too
)

PRESETS = {"cpu": CPU, "gpu": GPU, "gpu_fast": GPU_FAST, "tiny": TINY}


# What a field that a run recorded before the field existed meant (preset_from_record).
RECORD_DEFAULTS = {"gaussian_crop_fill": "resample", "set_keypoints": 0, "set_width": 0,
                   "set_compute_dtype": "float32", "sample_on_device": False, "policy_average_decay": 0.0,
                   "iris_subgoal": "features", "aux_object_weight": 0.0, "scene_shift": 0.0,
                   "set_frame": "world_and_hands", "demo_perturbation": 0.0, "learner_lr_decay": False,
                   "object_pretrain_steps": 0, "freeze_pretrained_encoder": False, "object_pretrain_shift": 0.0,
                   "object_pretrain_replacements": 0, "object_pretrain_replaced_share": 0.5,
                   "set_keypoint_scores": "features", "compile_eval_ahead": False, "render_look": "flat",
                   "replacements_ahead": False, "object_pretrain_batch": 0,
                   "bcq_iql_standardize_features": False}


def preset_from_record(fields: dict) -> Preset:
    """The Preset a run's results.json recorded (`config.preset`). Runs recorded before
    `gaussian_crop_fill` existed resampled the cropped Gaussians, and those recorded before
    `set_keypoints` existed had no keypoints, the learner's set width in float32, and sampled in
    numpy; those before `policy_average_decay` acted with the last parameters, and those before
    `iris_subgoal` planned all of IRIS's features, and those before `encoder_gaussians` encoded
    the policy's count, and those before `aux_object_weight` / `scene_shift` had no auxiliary
    object loss / scene translation, and those before `demo_perturbation` had unperturbed demos, and those before `learner_lr_decay`
    kept their rates constant, and those before `set_frame` saw world positions as well, and those
    before `object_pretrain_steps` started their encoders at random, and those before
    `object_pretrain_replacements` pretrained on recorded views only, and those before
    `set_keypoint_scores` scored keypoints from the attention features, and those before
    `compile_eval_ahead` compiled the evaluation at its first call, and those before `render_look`
    drew the flat look, and those before `replacements_ahead` built the re-placed views in turn.
    Unknown or missing fields raise TypeError."""
    return Preset(**{**RECORD_DEFAULTS, "encoder_gaussians": fields.get("num_gaussians", 0), **fields})


def apply_overrides(preset: Preset, overrides: list[str]) -> Preset:
    """`FIELD=VALUE` strings -> a new preset; values are parsed as the field's type."""
    fields = {f.name: f for f in dataclasses.fields(Preset)}
    changes = {}
    for item in overrides:
        name, sep, text = item.partition("=")
        if not sep or name not in fields or name == "name":
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of "
                             f"{sorted(n for n in fields if n != 'name')}")
        current = getattr(preset, name)
        try:
            if isinstance(current, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                value = text.lower() in ("true", "1")
            elif current is None or isinstance(current, int):
                value = None if text.lower() == "none" else int(text)
            else:
                value = type(current)(text)
        except ValueError:
            raise ValueError(f"--set {item!r}: {text!r} is not a valid {type(current).__name__}") from None
        if isinstance(value, int) and not isinstance(value, bool) and value < 0:
            raise ValueError(f"--set {item!r}: must be >= 0")
        changes[name] = value
    new = dataclasses.replace(preset, **changes) if changes else preset
    check(new)
    return new


# Fields that count things the run does at least once (a zero here fails much later, in a
# division or an empty evaluation list), and those that may be zero.
AT_LEAST_ONE = ("num_demos", "demo_batch_size", "image_size", "multiview_states", "encoder_image_size",
                "encoder_raster_capacity", "num_gaussians", "num_points", "learner_steps", "eval_every",
                "batch_size", "voxel_batch_size", "num_rollouts", "checkpoint_every")


def check(preset: Preset) -> None:
    """Raise ValueError naming the first field whose value no run can use."""
    for name in AT_LEAST_ONE:
        if getattr(preset, name) < 1:
            raise ValueError(f"{name}={getattr(preset, name)}: must be >= 1")
    for name in ("demo_horizon", "horizon"):
        value = getattr(preset, name)
        if value is not None and value < 1:
            raise ValueError(f"{name}={value}: must be >= 1 or None (the task's horizon)")
    if preset.voxel_resolution < 2:
        raise ValueError(f"voxel_resolution={preset.voxel_resolution}: must be >= 2")
    if preset.multiview_arc_views < 2:
        raise ValueError(f"multiview_arc_views={preset.multiview_arc_views}: stage 2 needs >= 2 arc views "
                         "(a target and two sources among the global cameras)")
    for name in ("learner_lr_floor", "planner_kl_weight"):
        value = getattr(preset, name)
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{name}={value}: must be a finite number >= 0")
    if not 0.0 <= preset.policy_average_decay < 1.0:
        raise ValueError(f"policy_average_decay={preset.policy_average_decay}: must be in [0, 1)")
    if preset.iris_subgoal not in ("features", "proprio"):
        raise ValueError(f"iris_subgoal={preset.iris_subgoal!r}: must be 'features' or 'proprio'")
    from gsrl_jax.nets.set_transformer import KEYPOINT_SCORES

    if preset.set_keypoint_scores not in KEYPOINT_SCORES:
        raise ValueError(f"set_keypoint_scores={preset.set_keypoint_scores!r}: must be one of {KEYPOINT_SCORES}")
    try:
        render_config(preset)
    except ValueError as err:
        raise ValueError(f"render_look={preset.render_look!r}: {err}") from None
    if preset.set_compute_dtype not in ("float32", "bfloat16"):
        raise ValueError(f"set_compute_dtype={preset.set_compute_dtype!r}: must be 'float32' or 'bfloat16'")
    from gsrl_jax.data.modalities import CROP_FILLS

    if preset.gaussian_crop_fill not in CROP_FILLS:
        raise ValueError(f"gaussian_crop_fill={preset.gaussian_crop_fill!r}: must be one of {CROP_FILLS}")
    if preset.gaussian_crop_fill == "empty" and preset.encoder_gaussians != preset.num_gaussians:
        raise ValueError(f"gaussian_crop_fill='empty' hands the policy the encoder's own Gaussians: "
                         f"encoder_gaussians={preset.encoder_gaussians} must equal num_gaussians={preset.num_gaussians}")
    if 0 < preset.encoder_gaussians < preset.num_gaussians:
        raise ValueError(f"encoder_gaussians={preset.encoder_gaussians} < num_gaussians={preset.num_gaussians}: "
                         f"the policy cannot read more Gaussians than the encoder makes")
    if preset.freeze_pretrained_encoder and preset.object_pretrain_steps == 0:
        raise ValueError("freeze_pretrained_encoder=True needs object_pretrain_steps >= 1: a frozen "
                         "encoder that was never trained gives the learner random features")
    if not math.isfinite(preset.object_pretrain_shift) or preset.object_pretrain_shift < 0:
        raise ValueError(f"object_pretrain_shift={preset.object_pretrain_shift}: must be a finite number >= 0")
    if preset.object_pretrain_replacements < 0:
        raise ValueError(f"object_pretrain_replacements={preset.object_pretrain_replacements}: must be >= 0")
    if preset.object_pretrain_replacements and preset.object_pretrain_steps == 0:
        raise ValueError("object_pretrain_replacements > 0 needs object_pretrain_steps >= 1: only the object "
                         "pretraining reads the re-placed views")
    if not 0 < preset.object_pretrain_replaced_share < 1:
        raise ValueError(f"object_pretrain_replaced_share={preset.object_pretrain_replaced_share}: must lie in (0, 1)")
    if preset.video_envs > preset.num_rollouts:
        raise ValueError(f"video_envs={preset.video_envs}: must be <= num_rollouts={preset.num_rollouts}")
    if preset.encoder_image_size % 16:
        raise ValueError(f"encoder_image_size={preset.encoder_image_size}: the encoder needs a multiple of 16")


def render_config(preset: Preset):
    """The gsrl_jax.sim.render.RenderConfig of the preset's `render_look`."""
    from gsrl_jax.sim.render import config_from_spec

    return config_from_spec(preset.render_look)
