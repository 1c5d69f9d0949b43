#!/usr/bin/env bash
# Run the core on the oldest environment a host pins (VAD: Python 3.8, torch 1.9): makes
# .venv-py38 (idempotent) from a Python 3.8 (PYTHON38, default: python3.8 on PATH) with
# torch==1.9.1, numpy==1.19.5 and vermin from PyPI (about 850 MB, once), then runs
# tests/test_packaging.py's Python 3.8 test: the vlp-core wheel installed into a clean venv of
# that Python, ALP + SLP forward and backward through VLPHead, and vermin's minimum-version check.
set -euo pipefail
cd "$(dirname "$0")/.."
PY38=${PYTHON38:-python3.8}
if [ ! -x .venv-py38/bin/python ]; then
  "$PY38" -m venv .venv-py38
fi
if ! .venv-py38/bin/python -c "import torch, numpy, vermin" 2>/dev/null; then
  .venv-py38/bin/python -m pip install -q "torch==${VLP_PY38_TORCH:-1.9.1}" "numpy==${VLP_PY38_NUMPY:-1.19.5}" "vermin==1.9.2"
fi
VLP_PY38="$PWD/.venv-py38/bin/python" .venv/bin/python -m pytest -q -rA tests/test_packaging.py -k python_38
