#!/usr/bin/env bash
# Sets up (scripts/setup.sh) and runs the bundled default: a synthetic 5-camera scene with the
# bundled instruments -> poses printed, overlays in runs/demo/overlays/, evaluation vs GT.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/toolsight demo --out runs/demo "$@"
