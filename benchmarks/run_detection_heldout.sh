#!/usr/bin/env bash
# Detection table (issue 3) on the held-out synthetic split (seeds >= 1000, all 12 instruments
# incl. the 4 held-out designs): {2, 5 views} x {classical, oracle scoring} x {single-view,
# + multi-view} x {RGB-D, RGB}, mask + bbox AP, normal and hard mode, plus the detection-stage
# speed (3 registered instruments, 5 views). Datasets are reused when OUT already has them.
# Writes benchmarks/results/detection_heldout.json and prints the markdown table.
# Usage: bash benchmarks/run_detection_heldout.sh [OUT=/tmp/det]
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/tmp/det}
T=.venv/bin/toolsight
mkdir -p "$OUT"
[ -d "$OUT/ho_n" ] || $T synth --out "$OUT/ho_n" --recordings 4 --frames 5 --seed 1000 --instruments all
[ -d "$OUT/ho_h" ] || $T synth --out "$OUT/ho_h" --recordings 4 --frames 5 --seed 1001 --instruments all --hard
.venv/bin/python benchmarks/detection_table.py \
  --dataset "normal=$OUT/ho_n" --dataset "hard=$OUT/ho_h" \
  --template-cache "$OUT/templates" --speed 10 --view-processes 2 --ab-own-score \
  --ab-two-camera-rescore \
  --out benchmarks/results/detection_heldout.json --markdown
