#!/usr/bin/env bash
# Sets up (scripts/setup.sh) and runs every check CI runs: ruff, mypy, the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
paths=(toolsight tests benchmarks)
[ -d examples ] && paths+=(examples)
[ -d services ] && [ -n "$(find services -name '*.py' -print -quit)" ] && paths+=(services)
echo "[test] ruff"
.venv/bin/ruff check "${paths[@]}"
.venv/bin/ruff format --check "${paths[@]}"
echo "[test] mypy"
mypy_paths=(toolsight)
[[ " ${paths[*]} " == *" services "* ]] && mypy_paths+=(services)
.venv/bin/mypy "${mypy_paths[@]}"
echo "[test] pytest"
.venv/bin/python -m pytest tests "$@"
