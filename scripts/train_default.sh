#!/usr/bin/env bash
# Trains the shipped default weights (python/ipfn_fast/weights/default.*) on this repository's
# development meshes. Resumable: rerun the same command and it continues from runs/default.
# Split of ../shared/data/meshes (fixed, written in the model card):
#   evaluation (never trained on, never validated on): see EVAL_MESHES
#   validation (ReduceLROnPlateau on Chamfer distance): see VAL_MESHES
#   training: every other mesh of the folder
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data/meshes}
EVAL_MESHES="fertility.obj,m355.off,cycloidal.ply,chair_model.obj,ADIS16480.STL,busted.STL"
VAL_MESHES="$DATA/m60.off $DATA/trim-star.obj"
exec python3 -m ipfn_fast.train \
  --meshes "$DATA" --exclude "$EVAL_MESHES" --val $VAL_MESHES \
  --out "${RUN_DIR:-runs/default}" --preset "${PRESET:-lite}" \
  --patch-size 1000 --batch-size "${BATCH:-8}" --lr "${LR:-1e-3}" --patience "${PATIENCE:-3}" \
  --val-every "${VAL_EVERY:-100}" --hours "${HOURS:-2.5}" --no-progress "$@"
