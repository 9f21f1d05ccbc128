#!/usr/bin/env bash
# The README's main example: a complete run on built-in example data.
#   1. simulate a construction site visited twice (session A, then session B with changes)
#   2. build a clean static prior map from session A (pedestrians removed)
#   3. detect changes in session B against the prior map and update the map
#   4. score the run against the simulator's ground truth (score.json + report.md)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
OUT=${OUT:-out/quickstart}

"$BIN/chamelion" simulate "$OUT/scenario" --scene site --frames 40 --seed 1 --force
"$BIN/chamelion" info "$OUT/scenario/session_b"
"$BIN/chamelion" build-map "$OUT/scenario/session_a" -o "$OUT/prior.pcd" --objects "$OUT/objects" --force
"$BIN/chamelion" score-map "$OUT/prior.pcd" --raw "$OUT/scenario/prior_map_raw.pcd"
"$BIN/chamelion" detect "$OUT/scenario/session_b" --map "$OUT/prior.pcd" -o "$OUT/run" --force
"$BIN/chamelion" score "$OUT/run" --session "$OUT/scenario/session_b" --map "$OUT/scenario/prior_map.pcd"
echo "done: open $OUT/run/report.md, or $OUT/run/bag/*.mcap in Foxglove (ros2 bag play $OUT/run/bag)"
