#!/usr/bin/env bash
# One cell of the paper's table on a bare GPU machine without internet, as one device call:
#   bash benchmarks/gpu_cell.sh TASK ALGO MODALITY OUT_DIR [PRESET] [run.py args...]
# e.g. run(command="bash benchmarks/gpu_cell.sh lift iris gaussians $OUT", carry=[".whl", ".devpkgs", ".gl"])
# Installs the wheels that benchmarks/device_bundle.sh bundles, runs experiments/run.py (preset
# gpu_fast unless named) from empty caches, and copies results.json, metrics.csv,
# learning_curve.png and rollouts.gif into OUT_DIR, with the run's log. The run is stopped at
# CELL_CAP_S (default 540 s), so the call ends within 9.5 minutes with whatever it has. With
# PACK_RUN=1 the run folder (last checkpoint, no datasets) and its encoder come back instead, as
# run.tgz and encoder.tgz, for experiments/eval_robosuite.py on another machine.
set -u
TASK=${1:?usage: gpu_cell.sh TASK ALGO MODALITY OUT_DIR [PRESET] [run.py args...]}
ALGO=${2:?}; MODALITY=${3:?}; OUT=${4:?}; PRESET=${5:-gpu_fast}; shift $(( $# < 5 ? $# : 5 ))
mkdir -p "$OUT"
T0=$(date +%s)
source benchmarks/device_env.sh
RUNS=${RUNS:-/tmp/gsrl_runs}
echo "install $(( $(date +%s) - T0 )) s" > "$OUT/cell_times.txt"
timeout --signal=INT --kill-after=10 $(( ${CELL_CAP_S:-540} - ($(date +%s) - T0) )) \
  python3 experiments/run.py --task "$TASK" --algo "$ALGO" --modality "$MODALITY" --preset "$PRESET" \
  --out "$RUNS" "$@" > "$OUT/run.log" 2>&1
echo "rc=$? wall $(( $(date +%s) - T0 )) s" >> "$OUT/cell_times.txt"
DIR=$(ls -d "$RUNS"/${TASK}_${ALGO}_${MODALITY}_seed*_${PRESET} 2>/dev/null | head -1)
if [ "${PACK_RUN:-0}" = 1 ] && [ -n "$DIR" ]; then
  # the run folder as experiments/eval_robosuite.py reads it (its last checkpoint, no datasets),
  # and the Gaussian encoder it names, as two archives (each file back is at most 16 MiB)
  LAST=$(ls "$DIR/learner/ckpt" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1)
  tar czf "$OUT/run.tgz" -C "$(dirname "$DIR")" --exclude='*.hdf5' --exclude=tb \
    $(cd "$DIR/learner/ckpt" 2>/dev/null && ls | grep -E '^[0-9]+$' | grep -vx "$LAST" | sed "s#^#--exclude=$(basename "$DIR")/learner/ckpt/#") \
    "$(basename "$DIR")"
  ENC=$(python3 -c "import json,sys; print((json.load(open(sys.argv[1])).get('encoder') or {}).get('workdir',''))" "$DIR/results.json" 2>/dev/null)
  [ -n "$ENC" ] && tar czf "$OUT/encoder.tgz" -C "$ENC" encoder
else
  for f in results.json metrics.csv learning_curve.png rollouts.gif progress.json; do
    [ -n "$DIR" ] && [ -f "$DIR/$f" ] && cp "$DIR/$f" "$OUT/"
  done
fi
grep -E "^\[run\]" "$OUT/run.log" | tail -n 30
cat "$OUT/cell_times.txt"
