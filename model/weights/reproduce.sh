#!/usr/bin/env bash
# Rebuilds the shipped checkpoints and their numbers (MODEL_CARD.md):
#   model/weights/reproduce.sh [TRAIN_DIR] [VAL_DIR] [RUNS_DIR]
# The dataset folders keep growing while `equigq data generate` runs, so both are first frozen
# (manifest first, then the shards it lists: a shard is renamed into place before the manifest
# names it) -- every model then sees exactly the same grasps.
set -euo pipefail
TRAIN=${1:-data/train} VAL=${2:-data/val} RUNS=${3:-runs/weights}
EPOCHS=${EPOCHS:-5} NPTS=${NPTS:-256}
PY=${PY:-.venv/bin/python}
mkdir -p "$RUNS"
freeze() {  # freeze SRC DST
  mkdir -p "$2"
  [ -f "$2/manifest.json" ] && return 0  # already frozen: keep the snapshot a resumed run trained on
  cp "$1/manifest.json" "$2/manifest.json"
  $PY -c "import json,sys; print('\n'.join(e['file'] for e in json.load(open(sys.argv[1]))['shards'].values()))" \
    "$2/manifest.json" | while read -r f; do cp "$1/$f" "$2/$f"; done
}
freeze "$TRAIN" "$RUNS/data/train"
freeze "$VAL" "$RUNS/data/val"
COMMON=(--data "$RUNS/data/train" --val "$RUNS/data/val" --epochs "$EPOCHS" --n-points "$NPTS"
        --grasps-per-crop 32 --crops-per-batch 4 --threads 1 --seed 0 --no-progress)
train() { nice -n 10 .venv/bin/equigq train --config "$1" "${COMMON[@]}" --out "$RUNS/$1" > "$RUNS/$1.log" 2>&1; }
# The slowest model (re-encodes every grasp) runs alongside the other three, which run in turn.
train early_fusion_c &
train equigqnet
train pointnetgpd_light
train graspgen
wait
nice -n 10 .venv/bin/equigq eval --data "$RUNS/data/val" --json "$RUNS/table3.json" \
  -w "$RUNS/equigqnet/final.pt" -w "$RUNS/early_fusion_c/final.pt" \
  -w "$RUNS/pointnetgpd_light/final.pt" -w "$RUNS/graspgen/final.pt" | tee "$RUNS/table3.txt"
