#!/usr/bin/env bash
# Idempotent set-up of .venv: system library for open3d, the CPU build of torch, the package itself.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=.venv

# open3d needs libusb-1.0 at import time.
# (ctypes asks the dynamic linker's cache; a `ldconfig -p | grep -q` pipeline fails under pipefail on SIGPIPE)
if ! "$PY" -c "import ctypes.util, sys; sys.exit(0 if ctypes.util.find_library('usb-1.0') else 1)"; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "[setup] installing libusb-1.0-0 (needed by open3d) with apt-get"
    (apt-get update -qq || true) && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "[setup] ERROR: open3d needs the system library libusb-1.0." >&2
    echo "        Install it first: sudo apt-get install libusb-1.0-0   (Debian/Ubuntu)" >&2
    echo "                          sudo dnf install libusbx            (Fedora/RHEL)" >&2
    exit 1
  fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
# A CPU build of torch first, so that the package's range (torch>=2.1,<3) installs nothing more.
# GPU users: install the torch build for your CUDA first, or set NEUROCS_TORCH to a pip spec.
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  "$VENV/bin/pip" install -q "${NEUROCS_TORCH:-torch==2.13.0}" 2> >(grep -v "is ignored: it is neither" >&2)
fi
"$VENV/bin/pip" install -q -e ".[test]" 2> >(grep -v "is ignored: it is neither" >&2)
"$VENV/bin/python" -c "import torch, open3d, numba, h5py, cv2" || { echo "[setup] ERROR: imports failed after install" >&2; exit 1; }
touch "$VENV/.installed"
