#!/usr/bin/env bash
# Trains a model on a CUDA GPU with the same data, split and schedule as the CPU run
# (scripts/train_default.sh), within a wall-clock budget, and exports its weights.
#   HOURS=0.5 scripts/train_gpu.sh                 # the paper-size model, 30 minutes
#   PRESET=lite RUN_DIR=runs/lite_gpu scripts/train_gpu.sh
# Resumable like every run: rerun the command and it continues from
# $RUN_DIR/checkpoint.safetensors. Mesh samples are cached in $RUN_DIR/cache; copying a
# CPU run's cache there first saves the sampling time.
set -euo pipefail
cd "$(dirname "$0")/.."
RUN_DIR=${RUN_DIR:-runs/paper_gpu}
mkdir -p "$RUN_DIR"
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name())"
PRESET=${PRESET:-paper} BATCH=${BATCH:-16} LR=${LR:-1e-3} VAL_EVERY=${VAL_EVERY:-200} \
  RUN_DIR="$RUN_DIR" HOURS=${HOURS:-0.5} INIT_FROM=${INIT_FROM:-} \
  scripts/train_default.sh --device cuda --export "$RUN_DIR/exported.safetensors"
tail -5 "$RUN_DIR/log.csv"
