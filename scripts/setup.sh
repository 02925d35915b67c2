#!/usr/bin/env bash
# Create .venv with sofdata and every extra. torch is pinned to the CPU build here
# (2.13.0: a plain `torch` resolves to a CUDA build with GBs of nvidia packages).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
python -m pip install -q "torch==${SOFDATA_TORCH_VERSION:-2.13.0}" -e '.[all,dev]'
