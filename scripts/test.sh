#!/usr/bin/env bash
# Sets up (scripts/setup.sh) and runs every check CI runs: ruff, mypy, the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
echo "[test] ruff"
.venv/bin/ruff check toolsight services tests benchmarks
.venv/bin/ruff format --check toolsight services tests benchmarks
echo "[test] mypy"
.venv/bin/mypy toolsight services
echo "[test] pytest"
.venv/bin/python -m pytest tests "$@"
