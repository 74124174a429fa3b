#!/usr/bin/env bash
# The GPU benchmark suite as one device call (see BENCHMARKS.md for what each part measures).
#   bash benchmarks/gpu_suite.sh OUT_DIR
# Installs the carried wheels (made by benchmarks/device_bundle.sh; .whl: jax-side stack; .devpkgs: robosuite code+assets, gsplat,
# robomimic), then runs each benchmark under its own time cap, sequentially, so no two of them
# share the GPU while timing. gsplat's CUDA build (CPU-only nvcc work) overlaps the first parts.
set -u
OUT=${1:?usage: gpu_suite.sh OUT_DIR}
mkdir -p "$OUT"
source benchmarks/device_env.sh
LOG="$OUT/suite.log"
part() { local cap=$1; shift; echo "=== $(date +%T) [$cap s] $*" | tee -a "$LOG";
         timeout "$cap" "$@" >>"$LOG" 2>&1; echo "=== rc=$?" | tee -a "$LOG"; }
PARTS=${PARTS:-"sim render splat learners encoder experts"}
has() { case " $PARTS " in *" $1 "*) return 0;; esac; return 1; }
if has splat; then (python3 benchmarks/splat.py --gsplat-build-only > "$OUT/gsplat_build.log" 2>&1) & fi
# Caps: first compiles take 30-45 s each on the H100, so each part gets 150-200 s by default.
has render && part "${RENDER_CAP:-180}" python3 benchmarks/render.py --sizes ${RENDER_SIZES:-84,128} --batches ${RENDER_BATCHES:-64,256,1024} --iters 5 \
     --robosuite-frames 20 ${RENDER_ARGS:-} --out "$OUT/render.json"
has sim && part "${SIM_CAP:-200}" python3 benchmarks/sim.py --tasks ${SIM_TASKS:-lift} --batch-sizes ${SIM_BATCHES:-1,256,1024,4096} --steps 20 \
     --physics-batch-sizes ${SIM_PHYSICS:-4096} --physics-variants "${SIM_PHYSICS_VARIANTS:-no_constraint,no_contact,no_hand}" --cones "${SIM_CONES:-}" --robosuite-steps 100 --out "$OUT/sim.json"
# The same sim timing with extra XLA GPU flags (e.g. SIM_FLAGS_VARIANT=--xla_gpu_triton_gemm_any=true,
# which MJX's tutorials suggest), in a fresh process, since XLA reads its flags once at start.
if has sim && [ -n "${SIM_FLAGS_VARIANT:-}" ]; then
  XLA_FLAGS="${XLA_FLAGS:-} $SIM_FLAGS_VARIANT" part "${SIM_CAP:-200}" python3 benchmarks/sim.py --tasks ${SIM_TASKS:-lift} \
     --batch-sizes ${SIM_VARIANT_BATCHES:-4096} --steps 20 --physics-batch-sizes ${SIM_PHYSICS:-4096} --robosuite-steps 0 \
     --out "$OUT/sim_flags_variant.json"
fi
wait
has splat && part "${SPLAT_CAP:-140}" python3 benchmarks/splat.py --time-budget-s 110 --warmup 2 --repeats 10 \
     --out "$OUT/splat.json"
# robomimic's comparison runs on the image modality (what robomimic implements); the other
# modalities are timed afterwards, ours only.
has learners && part "${LEARNERS_CAP:-180}" python3 benchmarks/learners.py --steps 20 --algos ${LEARNERS_ALGOS:-bcq,iql} \
     --modalities image --out "$OUT/learners_image.json"
has encoder && part "${ENCODER_CAP:-200}" python3 benchmarks/encoder.py speed --batches ${ENCODER_BATCHES:-1 16 64} --repeats 10 ${ENCODER_ARGS:-} \
     --out "$OUT/encoder.json"
has learners && part "${LEARNERS2_CAP:-200}" python3 benchmarks/learners.py --steps 20 --algos bcq,iql,iris \
     --modalities gaussians,points,voxels --no-torch --out "$OUT/learners_sets.json"
# Scripted experts batched in the port (issue 6): success rates and demos/min, robosuite beside them.
has experts && part "${EXPERTS_CAP:-240}" python3 benchmarks/experts.py --tasks ${EXPERTS_TASKS:-lift,can,square,transport} \
     --mjx-envs ${EXPERTS_ENVS:-64} --robosuite-episodes ${EXPERTS_RS_EPISODES:-4} --robosuite-time-limit-s 20 --out "$OUT/experts.json"
tail -c 20000 "$LOG"
