#!/usr/bin/env bash
# One-command GPU check (`make gpu-check`): on a machine with an NVIDIA GPU, put a CUDA build of torch into
# .venv (from the package registry pip is configured with; nothing else is downloaded), then run in about
# 8 minutes of GPU time: the CUDA tests, the tiny pipeline on CUDA against the CPU figures of the same
# config, the PnP on CUDA against the CPU numba path, a short NCCL DDP run, and stage-1 rays/s / stage-3
# crops/s on the GPU (scripts/gpu_check.py). Prints one table, writes it to runs/gpu_check.md (figures in
# runs/gpu_check.json, all output in runs/gpu_check.log) and exits non-zero on any mismatch.
# Without a GPU it says so in one line and exits 0, doing nothing else.
#
#   NEUROCS_TORCH_CUDA  pip spec of the CUDA torch (default: the .venv torch's version, without +cpu)
#   GPU_CHECK_OUT       output path without suffix (default runs/gpu_check)
#   GPU_CHECK_STEPS     comma-separated subset of tests,tiny,pnp,ddp,speed (default: all)
#   NVIDIA_SMI          the nvidia-smi to ask (default: nvidia-smi on PATH)
set -uo pipefail
cd "$(dirname "$0")/.."

SMI=${NVIDIA_SMI:-nvidia-smi}
if ! command -v "$SMI" >/dev/null 2>&1 || ! NGPU=$("$SMI" -L 2>/dev/null | grep -c '^GPU ') || [ "$NGPU" -lt 1 ]; then
  echo "gpu-check: no NVIDIA GPU on this machine ($SMI -L finds none): nothing to check"
  exit 0
fi
OUT=${GPU_CHECK_OUT:-runs/gpu_check}
STEPS=${GPU_CHECK_STEPS:-tests,tiny,pnp,ddp,speed}
VENV=.venv
echo "[gpu-check] $NGPU GPU(s): $("$SMI" -L | head -1)"

has_cuda_torch() {
  [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null
}

t0=$(date +%s)
if ! has_cuda_torch; then
  CUR=$([ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "import torch; print(torch.__version__.split('+')[0])" 2>/dev/null || true)
  SPEC=${NEUROCS_TORCH_CUDA:-torch==${CUR:-2.13.0}}
  echo "[gpu-check] installing a CUDA build of torch into $VENV: $SPEC (was: ${CUR:-none})"
  if [ -x "$VENV/bin/python" ]; then
    # replace the CPU build (same version, the registry's default build for Linux is the CUDA one)
    "$VENV/bin/pip" uninstall -y -q torch || exit 1
    "$VENV/bin/pip" install -q "$SPEC" || { echo "[gpu-check] FAIL: pip install $SPEC" >&2; exit 1; }
  else
    NEUROCS_TORCH="$SPEC" bash scripts/setup.sh || { echo "[gpu-check] FAIL: scripts/setup.sh" >&2; exit 1; }
  fi
  # the rest of the package (a no-op when it is already installed)
  "$VENV/bin/pip" install -q -e ".[test]" 2> >(grep -v "is ignored: it is neither" >&2) || exit 1
  touch "$VENV/.installed"
  has_cuda_torch || { echo "[gpu-check] FAIL: torch in $VENV still sees no CUDA device (driver / build mismatch?):" >&2
                      "$VENV/bin/python" -c "import torch; print(torch.__version__, torch.version.cuda)" >&2; exit 1; }
fi
echo "[gpu-check] torch ready ($(( $(date +%s) - t0 )) s): $("$VENV/bin/python" -c "import torch; print(torch.__version__, 'CUDA', torch.version.cuda)")"
PYTHONUNBUFFERED=1 "$VENV/bin/python" scripts/gpu_check.py --out "$OUT" --only "$STEPS"
