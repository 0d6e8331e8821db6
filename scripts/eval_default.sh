#!/usr/bin/env bash
# Evaluates the shipped weights on the development split of ../shared/data/meshes that was
# never trained or validated on, against the noisy input and CGAL jet smoothing (best k),
# with the paper's protocol (CD and P2M x 1e5). Writes results/ (JSON, CSV, table.txt).
#   scripts/eval_default.sh                          # the paper's protocol, 10K and 50K
#   GRID=harm RESOLUTIONS=10000 scripts/eval_default.sh   # the do-no-harm grid: noise 0 to
#                                                    # 2.5 %, Poisson-disk and scan-line
# Extra arguments go to ipfn-fast eval: --default-weights FILE judges a candidate for the
# shipped default under the whole policy (as the model card's tables are); --weights FILE
# scores FILE alone, without the policy.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data/meshes}
EVAL_SHAPES="fertility,m355,cycloidal,chair_model,ADIS16480,busted"
if [ "${GRID:-paper}" = harm ]; then
  NOISE=gaussian:0,gaussian:0.001,gaussian:0.0025,gaussian:0.005,gaussian:0.01,gaussian:0.02,gaussian:0.025
  SAMPLING=poisson,scanline
else
  NOISE=gaussian:0.01,gaussian:0.02,gaussian:0.025
  SAMPLING=poisson
fi
exec python3 -m ipfn_fast.cli eval --meshes "$DATA" --shapes "$EVAL_SHAPES" \
  --resolutions "${RESOLUTIONS:-10000,50000}" \
  --noise "$NOISE" --sampling "$SAMPLING" \
  --methods "${METHODS:-noisy,jet,ipfn}" --jet-k 12,16,24,48,96 \
  --out "${OUT:-results/dev}" "$@"
