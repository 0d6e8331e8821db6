#!/usr/bin/env bash
# Evaluates the shipped weights on the development split of ../shared/data/meshes that was
# never trained or validated on, against the noisy input and CGAL jet smoothing (best k),
# with the paper's protocol (CD and P2M x 1e5). Writes results/ (JSON, CSV, table.txt).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data/meshes}
EVAL_SHAPES="fertility,m355,cycloidal,chair_model,ADIS16480,busted"
exec python3 -m ipfn_fast.cli eval --meshes "$DATA" --shapes "$EVAL_SHAPES" \
  --resolutions "${RESOLUTIONS:-10000,50000}" \
  --noise gaussian:0.01,gaussian:0.02,gaussian:0.025 \
  --methods "${METHODS:-noisy,jet,ipfn}" --jet-k 12,16,24,48,96 \
  --out "${OUT:-results/dev}" "$@"
