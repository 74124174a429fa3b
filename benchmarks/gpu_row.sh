#!/usr/bin/env bash
# One preset's Lift row (learners x modalities, one seed) on a bare GPU machine, as one device call:
#   run(command="bash benchmarks/gpu_row.sh $OUT", carry=[".whl", ".devpkgs", ".gl"])
# The first cell generates the dataset; once it is on disk the other cells start beside it, so
# their compiles share the machine's cores and the GPU runs their small kernels side by side.
# Every run.py is stopped at ROW_CAP_S (default 560 s) after the call's start, so the call ends
# within 10 minutes with whatever finished. Back under OUT: row_results.json (each finished
# cell's results.json, by cell), row_logs.tgz (every run's log), gpu.txt, row_times.txt.
#   PRESET (cpu), SEED (0), CELLS ("algo:modality ...", the first builds the dataset).
set -u
OUT=${1:?usage: gpu_row.sh OUT_DIR}
PRESET=${PRESET:-cpu}; SEED=${SEED:-0}; CAP=${ROW_CAP_S:-560}
CELLS=${CELLS:-"iris:gaussians iris:image iris:points iris:voxels bcq:image bcq:points bcq:voxels iql:image iql:points iql:voxels"}
mkdir -p "$OUT"
T0=$(date +%s)
source benchmarks/device_env.sh
RUNS=${RUNS:-/tmp/gsrl_row}
mkdir -p "$RUNS/logs"
elapsed() { echo $(( $(date +%s) - T0 )); }
echo "install $(elapsed) s" > "$OUT/row_times.txt"

launch() {  # algo:modality
  local algo=${1%%:*} modality=${1##*:}
  ( timeout --signal=INT --kill-after=10 $(( CAP - $(elapsed) )) python3 experiments/run.py --task lift \
      --algo "$algo" --modality "$modality" --preset "$PRESET" --seed "$SEED" --out "$RUNS" \
      > "$RUNS/logs/${algo}_${modality}.log" 2>&1
    echo "$algo:$modality rc=$? ended at $(elapsed) s" >> "$OUT/row_times.txt" ) &
}

set -- $CELLS
launch "$1"
FIRST=$!
shift
# the other cells read the dataset the first one writes (renamed into place when complete)
while kill -0 $FIRST 2>/dev/null && ! ls "$RUNS"/cache/datasets/lift_*seed${SEED}.hdf5 >/dev/null 2>&1; do sleep 2; done
echo "dataset on disk at $(elapsed) s" >> "$OUT/row_times.txt"
for cell in "$@"; do launch "$cell"; done
wait

python3 - "$RUNS" "$OUT/row_results.json" <<'EOF'
import json, pathlib, sys
runs, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
row = {}
for path in sorted(runs.glob("lift_*_seed*/results.json")):
    row[path.parent.name] = json.loads(path.read_text())
out.write_text(json.dumps(row, indent=1))
for name, r in row.items():
    print(name, "best", r.get("best_success_rate"), "final", r.get("final_success_rate"),
          "total_s", round(r.get("timings_s", {}).get("total", 0)))
EOF
tar czf "$OUT/row_logs.tgz" -C "$RUNS" logs
cat "$OUT/row_times.txt"
