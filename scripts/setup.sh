#!/usr/bin/env bash
# One-command set-up: a virtual environment in .venv with torchtrack (editable) and its
# test tools. torch is pinned to 2.13.0: on machines that keep its CPU wheel on disk pip
# takes that file; elsewhere pip takes the 2.13.0 wheel from the registry (CUDA-enabled on
# Linux x86_64), so the same command serves CPU and GPU machines. Set TORCH_SPEC to choose
# another build, e.g. TORCH_SPEC="torch==2.13.0 --index-url <your wheel index>".
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# shellcheck disable=SC2086
.venv/bin/python -m pip install --quiet $TORCH_SPEC -e ".[dev]"
.venv/bin/python -c "import torch, torchtrack; print('torchtrack', torchtrack.__version__, '| torch', torch.__version__, '| cuda', torch.cuda.is_available())"
