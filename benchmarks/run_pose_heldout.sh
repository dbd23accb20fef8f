#!/usr/bin/env bash
# Pose table on the held-out synthetic split (seeds >= 1000, all 12 instruments incl. the 4
# held-out designs), GT modal masks as detections. Writes OUT/*.csv, *.json (eval), *.txt.
# Usage: bash benchmarks/run_pose_heldout.sh [OUT=/tmp/ho]
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/tmp/ho}
T=.venv/bin/toolsight
mkdir -p "$OUT"
[ -d "$OUT/n" ] || $T synth --out "$OUT/n" --seed 1000 --instruments all --recordings 4 --frames 5
[ -d "$OUT/h" ] || $T synth --out "$OUT/h" --seed 1001 --instruments all --recordings 4 --frames 5 --hard
for cfg in "n 0,1,2,3,4 rgbd" "n 0,1,2,3,4 rgbd_coarse" "n 1,2 rgbd" "n 0,1,2,3,4 rgb" \
           "n 1,2 rgb" "h 0,1,2,3,4 rgbd" "h 1,2 rgbd"; do
  set -- $cfg
  extra=""
  case $3 in rgb) extra="--no-depth" ;; rgbd_coarse) extra="--no-refine" ;; esac
  name=$1_${2//,/}_$3
  $T predict --dataset "$OUT/$1" --cams "$2" --masks gt --out "$OUT/$name.csv" $extra
  $T eval --dataset "$OUT/$1" --cams "$2" --results "$OUT/$name.csv" --json "$OUT/$name.json" \
    > "$OUT/$name.txt"
  echo "== $name"; tail -2 "$OUT/$name.txt" | head -1
done
