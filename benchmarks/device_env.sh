# Sourced by the device scripts (gpu_suite.sh, gpu_cell.sh): installs the carried wheels that
# benchmarks/device_bundle.sh makes (.whl: the jax-side stack; .devpkgs: robosuite code and
# assets, gsplat, robomimic; .gl: EGL/GL libraries) into $SITE and exports the environment the
# project needs there. The GPU machine has no internet, so nothing else can be installed.
# Needs OUT (a folder for install.log) and the repository root as the working directory.
SITE=${SITE:-/tmp/site}
# EGL for MuJoCo's renderer (robosuite's side of the comparisons): glvnd from Debian's packages,
# the NVIDIA vendor library from the driver mount.
if [ -d .gl ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
NV_EGL=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
[ -f $NV_EGL ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$NV_EGL
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target $SITE \
  .whl/*.whl .devpkgs/*.whl >"$OUT/install.log" 2>&1 || { cat "$OUT/install.log"; exit 1; }
tar xzf .devpkgs/robosuite_min.tgz -C $SITE && cp -r .devpkgs/shim/numba $SITE/
export PYTHONPATH=$SITE:$PWD PYTHONUNBUFFERED=1 MUJOCO_GL=egl GSRL_JAX_CACHE=${GSRL_JAX_CACHE:-/tmp/gsrl_cache}
export XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt"
python3 -c "import jax, torch; print(jax.__version__, jax.devices(), torch.__version__)" >> "$OUT/gpu.txt" 2>&1
