#!/usr/bin/env bash
# The GPU check of issue 37, one prepared command for a CUDA machine (about 5 minutes on one GPU):
#   1. tests/test_gpu.py (a trial on the GPU resumed on a CPU, precision auto, no host sync per update);
#   2. benchmarks/gpu_rates.py: TD3/SAC, plain and fsp, at 1 and 4 trials per GPU.
# Everything it prints goes to OUTDIR/gpu_check.txt (default: $OUT where set, else benchmarks/results).
# It needs the worker floor only (torch with CUDA, gymnasium, MuJoCo, pydantic): where a machine has torch
# but not the rest, `scripts/gpu-wheels` here first puts their wheels in .whl/, which this installs.
#   benchmarks/gpu_check.sh [OUTDIR]
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-${OUT:-benchmarks/results}}
mkdir -p "$out"
log="$out/gpu_check.txt"
py=${PYTHON:-python3}
if [[ -d .whl ]] && compgen -G ".whl/*.whl" >/dev/null; then
  $py -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/auxrl-site .whl/*.whl \
    || { echo "gpu_check: installing .whl/ failed" | tee "$log"; exit 2; }
  export PYTHONPATH=/tmp/auxrl-site
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 MUJOCO_GL=egl
exec > >(tee "$log") 2>&1  # everything below goes to the log too
echo "# benchmarks/gpu_check.sh, $(date -u +%FT%TZ), commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "(no nvidia-smi)"
if ! $py -c "import sys, torch; print('torch', torch.__version__, 'CUDA', torch.version.cuda,
             torch.cuda.get_device_name() if torch.cuda.is_available() else ''); sys.exit(not torch.cuda.is_available())"; then
  echo "gpu_check: torch sees no CUDA device here: nothing checked"; exit 2
fi
status=0
echo "## tests/test_gpu.py"
timeout 150 $py -m pytest -q --noconftest -p no:cacheprovider -o addopts="-ra" tests/test_gpu.py || status=1
echo "## benchmarks/gpu_rates.py"
timeout 240 $py benchmarks/gpu_rates.py --steps 1000 || status=1
echo "# exit $status"
exit "$status"
