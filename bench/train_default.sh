#!/usr/bin/env bash
# Reproduce the shipped default model (src/chamelion_cli/model/weights/chamelion_default.pt).
#
# Only the project's own single-session pipeline is used: simulate --single-session -> build-map
# --objects -> augment -> train. No second session and no ground truth enter training. The seeds
# 101-112 are reserved for training; evaluation (bench/chamelion.py) uses seeds 201+.
#
# Stages: data (the 8 base sessions), train (1800 steps -> model.pt), sweep (thresholds,
# map-update bounds and evidence-fusion weights on held-out seeds 201-208, written into model.json). Copy model.pt +
# model.json into the package to ship. `finetune` (not in `all`): 600 more steps from model.pt on
# all 12 sessions (it makes the 4 extra ones' data first) -> finetuned.pt; the previous shipped
# model was made that way, and with today's augmentation it scored below the plain run on the
# tuning seeds (docs/model-card.md).
#
# Usage: bench/train_default.sh WORK_DIR [data|train|finetune|sweep|all]   (default: all)
set -euo pipefail
WORK=${1:?usage: bench/train_default.sh WORK_DIR [data|train|finetune|sweep|all]}
STAGE=${2:-all}
CH=${CHAMELION:-chamelion}
PY=${PYTHON:-python3}
FRAMES=${FRAMES:-60}
SAMPLES=${SAMPLES:-60}
MINUTES=${MINUTES:-0}
# The run takes all 12 epochs of 150 samples (1800 steps; 18.6 min on the shared 2-core CPU) and
# keeps the last epoch's weights (--select last) with the map hold-out on (--map-holdout 12) and
# the floor under map-inserted objects carved with probability 0.6 (--nc-carve); the optional
# fine-tune 4 epochs (600 steps, 4.7 min) at a quarter of the learning rate.
# MINUTES / MAX_STEPS cap a run by wall time or steps (0: no cap); `--resume` continues a capped run.
MAX_STEPS=${MAX_STEPS:-0}
mkdir -p "$WORK"

# scene sensor seed
BASE_SESSIONS=(
  "site os1-32 101"
  "site vlp16 102"
  "site hdl64 103"
  "site livox 104"
  "office os1-32 105"
  "office vlp16 106"
  "office os1-64 107"
  "office livox 108"
)
# Added for the optional fine-tune: sparse and indoor sessions.
EXTRA_SESSIONS=(
  "office vlp16 109"
  "office hdl64 110"
  "site vlp16 111"
  "office vlp16 112"
)

# Training folders in name order (the order the shipped runs read them in; it fixes which sample
# each seeded draw picks).
train_dirs() {
  for s in "$@"; do
    read -r scene sensor seed <<<"$s"
    echo "$WORK/${scene}_${sensor}_${seed}/train"
  done | LC_ALL=C sort
}

# simulate -> build-map -> augment for each "scene sensor seed" given.
make_data() {
  for s in "$@"; do
    read -r scene sensor seed <<<"$s"
    d="$WORK/${scene}_${sensor}_${seed}"
    $CH simulate "$d" --scene "$scene" --sensor "$sensor" --seed "$seed" --frames "$FRAMES" --single-session --force >/dev/null
    $CH build-map "$d/session_a" -o "$d/prior.pcd" --objects "$d/objects" \
      --object-min-points 300 --object-max-side 4.0 --force -q
    $CH augment "$d/session_a" --map "$d/prior.pcd" --objects "$d/objects" -o "$d/train" \
      --samples "$SAMPLES" --seed "$seed" --force
  done
}

if [[ $STAGE == data || $STAGE == all ]]; then
  make_data "${BASE_SESSIONS[@]}"
fi

# One torch thread: on 2 shared cores, two threads were measured ~10x slower under load.
if [[ $STAGE == train || $STAGE == all ]]; then
  mapfile -t dirs < <(train_dirs "${BASE_SESSIONS[@]}")
  $CH train "${dirs[@]}" -o "$WORK/model.pt" --epochs "${EPOCHS:-12}" --epoch-size 150 \
    --max-minutes "$MINUTES" --max-steps "$MAX_STEPS" --voxel 0.2 --crop 12 --seed 0 \
    --map-holdout 12 --nc-carve 0.6 --select last --threads "${THREADS:-1}" --force
fi

if [[ $STAGE == finetune ]]; then
  for s in "${EXTRA_SESSIONS[@]}"; do
    read -r scene sensor seed <<<"$s"
    [[ -f "$WORK/${scene}_${sensor}_${seed}/train/manifest.json" ]] || make_data "$s"
  done
  mapfile -t dirs < <(train_dirs "${BASE_SESSIONS[@]}"; train_dirs "${EXTRA_SESSIONS[@]}")
  $CH train "${dirs[@]}" -o "$WORK/finetuned.pt" --init "$WORK/model.pt" --lr 5e-4 --epochs 4 \
    --epoch-size 150 --voxel 0.2 --crop 12 --seed 1 --map-holdout 12 --nc-carve 0.6 --select last \
    --threads "${THREADS:-1}" --force
fi

if [[ $STAGE == sweep || $STAGE == all ]]; then
  # Decision thresholds, the map update's observation bounds and the evidence-fusion weights
  # (fuse_scan / fuse_map), chosen on held-out seeds 201-208
  # (never used in training nor in `compare`) and recorded in the model's metadata, which
  # `chamelion detect` reads. Only the .json changes; the weights and their sha256 stay.
  $CH tune --model "$WORK/model.pt" --work "$WORK/sweep" --opt threads="${THREADS:-1}" \
    --seeds 201,202,203,204,205,206,207,208 --frames 40 --json "$WORK/sweep.json" --apply
fi
