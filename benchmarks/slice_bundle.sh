#!/usr/bin/env bash
# The packages one encoder slice needs (benchmarks/gpu_encoder_slices.sh), as one git-excluded
# folder .slicepkgs, made from the .whl and .devpkgs folders of benchmarks/device_bundle.sh.
# A device call carries at most 64 MiB: .whl + .devpkgs + .gl + the repository come to ~43 MiB,
# and stage 1's packed state to ~24 MiB (tests/test_split_archive.py), too much together. A slice
# imports neither gsplat (6.5 MB) nor robomimic, so .slicepkgs leaves them out (~36 MB with .gl).
#   bash benchmarks/slice_bundle.sh     # then carry [".slicepkgs", ".gl", "enc_state"]
set -euo pipefail
cd "$(dirname "$0")/.."
[ -d .whl ] && [ -f .devpkgs/robosuite_min.tgz ] || { echo "run benchmarks/device_bundle.sh first"; exit 1; }
EXCLUDE="$(git rev-parse --git-common-dir)/info/exclude"
grep -qx "/.slicepkgs/" "$EXCLUDE" 2>/dev/null || echo "/.slicepkgs/" >> "$EXCLUDE"
rm -rf .slicepkgs.partial && mkdir -p .slicepkgs.partial
cp .whl/*.whl .devpkgs/robosuite_min.tgz .slicepkgs.partial/
cp -r .devpkgs/shim .slicepkgs.partial/
for f in .devpkgs/*.whl; do
  case "$(basename "$f")" in gsplat-*|robomimic-*) ;; *) cp "$f" .slicepkgs.partial/ ;; esac
done
rm -rf .slicepkgs && mv .slicepkgs.partial .slicepkgs
du -sb .slicepkgs .gl 2>/dev/null
