#!/usr/bin/env bash
# UniFField set-up: virtual environment, torch (CPU build where no NVIDIA GPU is present),
# the package and its first-party plugins in editable mode, dev tools, and open3d's system library.
# Usage: ./setup.sh            (PYTHON=python3.11 ./setup.sh to pick the interpreter)
set -euo pipefail
cd "$(dirname "$0")"

say() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }
die() { printf '\033[31m[setup] error:\033[0m %s\n' "$*" >&2; exit 1; }

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for c in python3.11 python3.12 python3.13 python3; do
    if command -v "$c" >/dev/null 2>&1; then PY=$c; break; fi
  done
fi
[ -n "$PY" ] || die "no python3 found; install Python >= 3.11 (Debian: apt-get install python3 python3-venv)"
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || die "$PY is $("$PY" -V 2>&1); UniFField needs Python >= 3.11 (set PYTHON=/path/to/python3.11)"

# open3d needs libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    say "installing libusb-1.0-0 (needed by open3d)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    die "open3d needs the system library libusb-1.0: run 'sudo apt-get install libusb-1.0-0' (Debian/Ubuntu), then ./setup.sh again"
  fi
fi

if [ ! -x .venv/bin/python ]; then
  say "creating .venv with $("$PY" -V 2>&1)"
  "$PY" -m venv .venv || die "could not create a virtual environment (Debian: apt-get install python3-venv)"
fi
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)
"${PIP[@]}" install --upgrade pip >/dev/null

TORCH=${UNIFFIELD_TORCH:-torch==2.13.0}
if .venv/bin/python -c 'import torch' >/dev/null 2>&1; then
  say "torch $(.venv/bin/python -c 'import torch; print(torch.__version__)') already installed"
elif command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
  say "NVIDIA GPU found: installing $TORCH (CUDA build)"
  "${PIP[@]}" install "$TORCH"
else
  say "no NVIDIA GPU: installing $TORCH (CPU build)"
  if curl -fsS -m 5 -o /dev/null https://download.pytorch.org/whl/cpu/ 2>/dev/null; then
    "${PIP[@]}" install "$TORCH" --index-url https://download.pytorch.org/whl/cpu \
      --extra-index-url https://pypi.org/simple
  else  # no access to the PyTorch index: take what the configured index offers
    "${PIP[@]}" install "$TORCH"
  fi
fi

say "installing uniffield and its first-party plugins (editable) with dev tools"
"${PIP[@]}" install -e ".[dev]" -e plugins/uniffield-example

.venv/bin/uniffield --version >/dev/null || die "the uniffield command does not run"

# The export scripts' environment (contrib/README.md): open-clip-torch and timm need a torchvision
# built for their torch, which the CPU torch above has none of, so they get their own venv.
# The tests of contrib/ run the scripts in it. UNIFFIELD_CONTRIB=0 skips it (about 6 GB).
if [ "${UNIFFIELD_CONTRIB:-1}" != 0 ]; then
  CPY=.venv-contrib/bin/python
  if [ -x "$CPY" ] && "$CPY" -c 'import open_clip, timm, onnx, onnxruntime, transformers' >/dev/null 2>&1; then
    say "export environment .venv-contrib already set up"
  else
    say "creating .venv-contrib, the environment of contrib/'s export scripts (UNIFFIELD_CONTRIB=0 skips it)"
    [ -x "$CPY" ] || "$PY" -m venv .venv-contrib || die "could not create .venv-contrib"
    "$CPY" -m pip --disable-pip-version-check -q install -r contrib/requirements.txt \
      || die "could not install contrib/requirements.txt into .venv-contrib (UNIFFIELD_CONTRIB=0 skips it)"
  fi
fi
say "done. Activate with 'source .venv/bin/activate', then run 'uniffield demo'."
