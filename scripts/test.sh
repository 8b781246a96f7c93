#!/usr/bin/env bash
# The project's test command: set up (idempotent), then lint, type-check and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
scripts/setup-commonroad.sh  # opt-in CommonRoad environment for tests/planner/test_commonroad_drive.py, test_compare.py (docs/commonroad.md)
scripts/lint.sh
.venv/bin/python -m pytest "$@"
