#!/usr/bin/env bash
# The paper-scale encoder training (gpu preset: 10k depth + 15k render steps at 128x128, 8192
# Gaussians) and Table IV's variants, as a chain of device calls of at most SLICE_S seconds:
#   bash benchmarks/gpu_encoder_slices.sh OUT_DIR [STATE_DIR]
# Packages: `bash benchmarks/slice_bundle.sh` once (.slicepkgs: what a slice imports; the full
# .whl + .devpkgs leave too little of a call's 64 MiB for stage 1's ~24 MiB state).
# First call:  run(command="bash benchmarks/gpu_encoder_slices.sh $OUT", carry=[".slicepkgs", ".gl"])
# Each call leaves in OUT_DIR: enc_state.json + enc_state.000, .001 (the packed state, parts of at
# most 15 MiB), encoder_slices.json (Table III / IV so far, coverage, step rates, progress),
# slice.log, and heldout_<variant>.npz when a variant finished (renders for `encoder.py lpips`).
# Next call: copy enc_state.* into ./enc_state/ (listed in .git/info/exclude), then
#   run(command="bash benchmarks/gpu_encoder_slices.sh $OUT enc_state", carry=[".slicepkgs", ".gl", "enc_state"])
# until encoder_slices.json says "done": true. A call cut off before it packed leaves the state
# carried in valid: carry that one again.
# Overrides: SLICE_S (540), STAGE1 (10000), STAGE2 (15000), ABLATIONS, MILESTONES, DEMOS, STATES,
# DENSE (dense arc views, 24), EVAL_ITEMS, FINAL_EVAL; EXTRA: more encoder.py arguments.
set -u
OUT=${1:?usage: gpu_encoder_slices.sh OUT_DIR [STATE_DIR]}
STATE=${2:-}
T0=$(date +%s)
mkdir -p "$OUT"
if [ -d .slicepkgs ]; then  # as benchmarks/device_env.sh, from the one folder
  SITE=${SITE:-/tmp/site}
  if [ -d .gl ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
  NV_EGL=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
  [ -f $NV_EGL ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$NV_EGL
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target $SITE \
    .slicepkgs/*.whl >"$OUT/install.log" 2>&1 || { cat "$OUT/install.log"; exit 1; }
  tar xzf .slicepkgs/robosuite_min.tgz -C $SITE && cp -r .slicepkgs/shim/numba $SITE/
  export PYTHONPATH=$SITE:$PWD PYTHONUNBUFFERED=1 MUJOCO_GL=egl GSRL_JAX_CACHE=${GSRL_JAX_CACHE:-/tmp/gsrl_cache}
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt"
  python3 -c "import jax; print(jax.__version__, jax.devices())" >> "$OUT/gpu.txt" 2>&1
else
  source benchmarks/device_env.sh
fi
# The tool gives back at most 8 files: fold the set-up's two into the log.
{ cat "$OUT/gpu.txt"; echo "install $(( $(date +%s) - T0 )) s"; } > "$OUT/slice.log"
rm -f "$OUT/gpu.txt" "$OUT/install.log"
END=$(( T0 + ${SLICE_S:-540} ))
timeout --signal=INT --kill-after=15 $(( END + 10 - $(date +%s) )) python3 benchmarks/encoder.py slice --task lift \
  --demos "${DEMOS:-20}" --states "${STATES:-400}" --arc-views 6 --dense-arc-views "${DENSE:-24}" --size 128 \
  --num-gaussians 8192 --stage1-steps "${STAGE1:-10000}" --stage2-steps "${STAGE2:-15000}" \
  --milestones ${MILESTONES:-5000 10000} --batch-size 4 --capacity 2048 \
  --ablations ${ABLATIONS:-prediction_depth wo_feat_inp wo_refine real_depth} \
  --eval-items "${EVAL_ITEMS:-128}" --final-eval-items "${FINAL_EVAL:-512}" --no-lpips \
  --slice-deadline "$(( END - 5 ))" ${STATE:+--state-in "$STATE"} --state-out "$OUT" \
  --workdir /tmp/enc_slices --out "$OUT/encoder_slices.json" ${EXTRA:-} >> "$OUT/slice.log" 2>&1
echo "rc=$? wall $(( $(date +%s) - T0 )) s" >> "$OUT/slice.log"
ls -l "$OUT" >> "$OUT/slice.log"
tail -n 30 "$OUT/slice.log"
