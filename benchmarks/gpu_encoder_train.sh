#!/usr/bin/env bash
# Encoder quality on the GPU as one device call: Lift expert demos in the MJX port -> multi-view
# renders -> both training stages -> held-out PSNR / SSIM / LPIPS and the PSNR-vs-steps curve.
#   STAGE1=2000 STAGE2=6000 bash benchmarks/gpu_encoder_train.sh OUT_DIR
# Reuses the install of benchmarks/gpu_suite.sh when the machine is still warm.
set -u
OUT=${1:?usage: gpu_encoder_train.sh OUT_DIR}
mkdir -p "$OUT"
SITE=/tmp/site
PK=.devpkgs  # robosuite code+assets (the MJX model is built from it), numba shim, glfw, pyopengl
if [ -d .gl ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
NV_EGL=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
[ -f $NV_EGL ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$NV_EGL
if [ ! -d $SITE/flax ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target $SITE \
    .whl/*.whl $PK/*.whl >"$OUT/install.log" 2>&1 || { cat "$OUT/install.log"; exit 1; }
  tar xzf $PK/robosuite_min.tgz -C $SITE && cp -r $PK/shim/numba $SITE/
fi
# orbax-checkpoint and tensorstore come with the device image (KINDS.md), so they do not travel.
export PYTHONPATH=$SITE:$PWD PYTHONUNBUFFERED=1 MUJOCO_GL=egl GSRL_JAX_CACHE=/tmp/gsrl_cache XLA_PYTHON_CLIENT_PREALLOCATE=false
timeout "${CAP:-560}" python3 benchmarks/encoder.py train --task lift --demos "${DEMOS:-16}" --states "${STATES:-320}" \
  --arc-views 6 --size 128 --num-gaussians 8192 --stage1-steps "${STAGE1:-2000}" --stage2-steps "${STAGE2:-6000}" \
  --eval-every "${EVAL_EVERY:-1000}" --eval-items 64 --final-eval-items "${FINAL_EVAL:-160}" --batch-size 4 --capacity 2048 \
  --ablations ${ABLATIONS:-prediction_depth} --workdir /tmp/enc_lift --out "$OUT/encoder_train.json" 2>&1 \
  | tr '\r' '\n' | grep -v "it/s\]$" > "$OUT/encoder_train.log"
echo "rc=${PIPESTATUS[0]}"
cp /tmp/enc_lift/prediction_depth/eval_log.csv "$OUT/" 2>/dev/null  # heldout_*.npz are written beside the JSON
ls /tmp/enc_lift/prediction_depth/images 2>/dev/null | tail -1 | xargs -I{} cp /tmp/enc_lift/prediction_depth/images/{} "$OUT/stage2_last.png"
tail -30 "$OUT/encoder_train.log"
