#!/usr/bin/env bash
# Where a Lift control step at 4096 envs goes on the GPU (issue 25), as one device call:
#   bash benchmarks/gpu_sim_profile.sh OUT_DIR
# e.g. run(command="bash benchmarks/gpu_sim_profile.sh $OUT", carry=[".whl", ".devpkgs", ".gl"])
# Installs the carried wheels (benchmarks/device_env.sh), then runs the parts below one after
# the other, most valuable first, so no two share the GPU and a run cut off still delivers the
# first ones. Each part has its own cap, and all of them end within PROFILE_BUDGET_S (default
# 510 s) of the start; a part with less than MIN_PART_S (30 s) left is skipped.
#   1. sim_stages.py: Lift, B=4096, stage by stage, and collision by pair group;
#   2. sim.py: Lift's env step and physics substep at 4096, the physics also with the solver
#      off, with solver and collision off, and with the palm meshes out of collision;
#   3. sim.py: Lift's env step with the pyramidal cone (the model's elliptic one again beside it);
#   4. sim.py: Lift's env step with 4 solver and 4 line-search iterations (the model has 10/10);
#   5. sim.py: Can, Square and Transport env steps at 4096;
#   6. sim.py: Lift's env step at 1024 and 4096 with agentview and robot0_eye_in_hand rendered
#      (RGB-D, 84x84) inside the same jit, the render alone, and the env step alone beside them;
#   7. sim.py: Lift's env step with extra XLA GPU flags (SIM_FLAGS_VARIANT), if time is left;
#   8. ls: Lift's env step, the model's elliptic cone and the pyramidal one, at each line-search
#      count of SIM_LS_LIST (default "10 4 2"; 10 solver iterations), one process per count;
#   9. cmdbuf: the same at SIM_LS_CMDBUF (default 4) line-search iterations with XLA's command
#      buffers extended to loops and conditionals (SIM_CMDBUF_FLAGS), so that a solver
#      iteration's small kernels replay as one CUDA graph.
#  10. palm: Lift's env step with the pyramidal cone and 4 line-search iterations, the palms'
#      full hulls and hulls within each of SIM_PALM_LIST mm (default "1 2") inside them
#      (EnvConfig.palm_hull_error), one process each; then Can at PALM_CAN_BATCH (1024) envs,
#      full and SIM_PALM_CAN mm (2) palms.
#  11. fast: the levers together (SIM_FAST, default: the pyramidal cone, 4 line-search
#      iterations, the palms' hulls within 2 mm): Lift's env step at 1024 and 4096 with
#      agentview and robot0_eye_in_hand rendered (RGB-D, 84x84), the render alone and the env
#      step alone; Lift's model as built at 4096 beside it (the same machine's baseline); then
#      Square and Transport at 4096 and Can at FAST_CAN_BATCH (1024) with the levers, then Can
#      with its own hull within 1 mm too (EnvConfig.object_hull_error), if time is left.
# PARTS (default "stages variants pyramidal iterations tasks camera flags") picks parts (run in
# the order above; names: stages variants pyramidal iterations tasks camera flags ls cmdbuf palm fast), e.g.
# PARTS="tasks flags" for a second call that runs what a first one had no time left for.
# First compiles take 30-45 s each on the H100, which is what the caps are made of. sim.py's
# rollouts are SIM_STEPS (5) control steps: at 4096 envs one takes about 0.5 s.
# OUT_DIR gets profile.log (the GPU line and every part's output) and one JSON per part.
set -u
RESULTS=${1:?usage: gpu_sim_profile.sh OUT_DIR}
mkdir -p "$RESULTS"
T0=$(date +%s)
# device_env.sh writes install.log and gpu.txt into $OUT; a scratch folder keeps OUT_DIR to the results
OUT=$(mktemp -d)
source benchmarks/device_env.sh
SETUP=$OUT
OUT=$RESULTS
LOG="$OUT/profile.log"
cat "$SETUP/gpu.txt" > "$LOG"
echo "setup $(( $(date +%s) - T0 )) s" | tee -a "$LOG"
# Parts 2 and 3 both time Lift's plain env step at 4096: the persistent compilation cache lets
# part 3 load part 2's executable instead of compiling it again (its compile_s is then a load time).
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cc}
BUDGET=${PROFILE_BUDGET_S:-510}
STEPS=${SIM_STEPS:-5}
PARTS=${PARTS:-"stages variants pyramidal iterations tasks camera flags"}
part() {
  local name=$1 cap=$2; shift 2
  case " $PARTS " in *" $name "*) ;; *) return;; esac
  local left=$(( BUDGET - ($(date +%s) - T0) ))
  (( cap > left )) && cap=$left
  if (( cap < ${MIN_PART_S:-30} )); then echo "=== $(date +%T) skip $name: $left s left" | tee -a "$LOG"; return; fi
  echo "=== $(date +%T) [$cap s] $name: $*" | tee -a "$LOG"
  timeout --kill-after=5 "$cap" "$@" >>"$LOG" 2>&1
  echo "=== rc=$? $name, $(( $(date +%s) - T0 )) s since start" | tee -a "$LOG"
}
SIM="python3 benchmarks/sim.py --batch-sizes 4096 --steps $STEPS --robosuite-steps 0"
part stages "${STAGES_CAP:-230}" python3 benchmarks/sim_stages.py --task lift --batch 4096 --out "$OUT/sim_stages_lift.json"
part variants "${VARIANTS_CAP:-160}" $SIM --tasks lift --physics-batch-sizes 4096 \
     --physics-variants no_constraint,no_contact,no_hand --out "$OUT/sim_lift_variants.json"
part pyramidal "${PYRAMIDAL_CAP:-80}" $SIM --tasks lift --physics-batch-sizes "" --cones pyramidal \
     --out "$OUT/sim_lift_pyramidal.json"
part iterations "${ITERATIONS_CAP:-80}" $SIM --tasks lift --physics-batch-sizes "" --iterations "${SIM_ITERATIONS:-4}" \
     --out "$OUT/sim_lift_iterations.json"
part tasks "${TASKS_CAP:-200}" $SIM --tasks can,square,transport --physics-batch-sizes "" --out "$OUT/sim_tasks.json"
# Six compiles (per B: the step with cameras, the render, the plain step), each 5-50 s; the
# later --batch-sizes overrides $SIM's. Camera rows come first at each B, so a cut-off run keeps them.
part camera "${CAMERA_CAP:-240}" $SIM --tasks lift --batch-sizes 1024,4096 --physics-batch-sizes "" \
     --cameras agentview,robot0_eye_in_hand --image-size 84 --out "$OUT/sim_lift_cameras.json"
# XLA reads its flags once at start, so the variant is a fresh process (and misses the cache).
# An XLA that does not know a flag stops at once, which costs this last part only.
FLAGS=${SIM_FLAGS_VARIANT---xla_gpu_triton_gemm_any=true}  # SIM_FLAGS_VARIANT="" skips the part
if [ -n "$FLAGS" ]; then
  XLA_FLAGS="${XLA_FLAGS:-} $FLAGS" part flags "${FLAGS_CAP:-80}" $SIM --tasks lift --physics-batch-sizes "" \
     --out "$OUT/sim_lift_flags.json"
fi
# A line-search iteration costs three constraint-cost evaluations per env, and under vmap every
# env runs all of them (MJX's scan of conds becomes selects), so the count is a kernel-count lever.
for ls in ${SIM_LS_LIST:-10 4 2}; do
  part ls "${LS_CAP:-120}" $SIM --tasks lift --physics-batch-sizes "" --cones pyramidal --ls-iterations "$ls" \
     --out "$OUT/sim_lift_ls$ls.json"
done
CMDBUF=${SIM_CMDBUF_FLAGS---xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL}
XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" part cmdbuf "${CMDBUF_CAP:-120}" $SIM --tasks lift --physics-batch-sizes "" \
     --cones pyramidal --ls-iterations "${SIM_LS_CMDBUF:-4}" --out "$OUT/sim_lift_cmdbuf.json"
for mm in full ${SIM_PALM_LIST:-1 2}; do
  palm=(); [ "$mm" != full ] && palm=(--palm-hull-mm "$mm")
  part palm "${PALM_CAP:-100}" $SIM --tasks lift --physics-batch-sizes "" --cones pyramidal --cones-only \
     --ls-iterations 4 "${palm[@]}" --out "$OUT/sim_lift_palm_$mm.json"
done
for mm in full ${SIM_PALM_CAN:-2}; do
  palm=(); [ "$mm" != full ] && palm=(--palm-hull-mm "$mm")
  part palm "${PALM_CAN_CAP:-120}" $SIM --tasks can --batch-sizes "${PALM_CAN_BATCH:-1024}" --steps 2 \
     --physics-batch-sizes "" --ls-iterations 4 "${palm[@]}" --out "$OUT/sim_can_palm_$mm.json"
done
FAST=${SIM_FAST:-"--cones pyramidal --cones-only --ls-iterations 4 --palm-hull-mm 2"}
part fast "${FAST_CAMERA_CAP:-240}" $SIM --tasks lift --batch-sizes 1024,4096 --physics-batch-sizes "" $FAST \
     --cameras agentview,robot0_eye_in_hand --image-size 84 --out "$OUT/sim_fast_lift_cameras.json"
part fast "${FAST_BASE_CAP:-80}" $SIM --tasks lift --physics-batch-sizes "" --out "$OUT/sim_fast_lift_model.json"
part fast "${FAST_TASKS_CAP:-220}" $SIM --tasks square,transport --physics-batch-sizes "" $FAST \
     --out "$OUT/sim_fast_tasks.json"
part fast "${FAST_CAN_CAP:-120}" $SIM --tasks can --batch-sizes "${FAST_CAN_BATCH:-1024}" --steps 2 \
     --physics-batch-sizes "" $FAST --out "$OUT/sim_fast_can.json"
part fast "${FAST_CAN_CAP:-120}" $SIM --tasks can --batch-sizes "${FAST_CAN_BATCH:-1024}" --steps 2 \
     --physics-batch-sizes "" $FAST --object-hull-mm 1 --out "$OUT/sim_fast_can_object1.json"
echo "total $(( $(date +%s) - T0 )) s" | tee -a "$LOG"
grep -E "^===|^== |ms/call|env B=|env\+cameras B=|physics\[|sum of parts|^total|^setup" "$LOG" | tail -n 60
