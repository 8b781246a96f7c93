#!/usr/bin/env bash
# Opt-in: the CommonRoad side of `mp-rbfn drive` and `mp-rbfn compare` (commonroad-io, commonroad-drivability-checker,
# and CommonRoad's reactive planner, the baseline that `compare` drives beside ours) in its own
# virtual environment, .venv/commonroad (MPRBFN_COMMONROAD_ENV overrides). Not part of scripts/setup.sh nor of
# the server image: commonroad-io pins protobuf 3.20.2, the project's gRPC stack needs protobuf 6, so the
# CommonRoad code runs there as a worker that `mp-rbfn drive` talks to over a pipe (docs/commonroad.md).
# Idempotent: a second run with the environment in place only checks it.
set -euo pipefail
cd "$(dirname "$0")/.."
ENV_DIR="${MPRBFN_COMMONROAD_ENV:-.venv/commonroad}"
if ! "$ENV_DIR/bin/python" -c "import commonroad, commonroad_dc, triangle, commonroad_rp" 2>/dev/null; then
    python3 -m venv "$ENV_DIR"
    "$ENV_DIR/bin/python" -m pip install --quiet --upgrade pip
    "$ENV_DIR/bin/python" -m pip install --quiet -c constraints-commonroad.txt \
        commonroad-io "commonroad-drivability-checker[triangle]" commonroad-vehicle-models protobuf triangle \
        commonroad-reactive-planner
fi
"$ENV_DIR/bin/python" -c "import commonroad, commonroad_dc.feasibility.solution_checker, commonroad_rp.reactive_planner; print('commonroad env ok:', '$ENV_DIR')"
