#!/usr/bin/env bash
# Set up a fresh machine: a virtual environment in .venv with the project and all its extras.
# torch is pinned by constraints.txt to the CPU build (a range would make pip pull a CUDA build).
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${MPRBFN_EXTRAS:-serve,train,dev}"
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -c constraints.txt -e ".[${EXTRAS}]"
if .venv/bin/python -c "import grpc_tools" 2>/dev/null; then .venv/bin/python -m mp_rbfn.service.grpc_gen; fi  # gRPC modules
