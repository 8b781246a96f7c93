#!/usr/bin/env bash
# Lint only (no tests): ruff (lint + format check), mypy (strict, pyproject.toml), hadolint on the Dockerfiles.
# Needs the dev extra in .venv (scripts/setup.sh). scripts/test.sh runs this before the tests.
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/hadolint docker/*.Dockerfile
