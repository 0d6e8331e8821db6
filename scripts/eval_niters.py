"""External iterations on the validation meshes: one pass, two passes with one decision
(niters=2), and the policy run again on its output ("re", what niters="auto" does above
AUTO_REPEAT_ABOVE); prints the residual noise estimate after pass 1 (% of the radius).

    python scripts/eval_niters.py m60.off,trim-star.obj 10000,30000,50000 > docs/results/niters_validation.log
"""

import sys
from pathlib import Path

import ipfn_fast
from ipfn_fast.evaluate import evaluation_clouds
from ipfn_fast.metrics import chamfer_distance
from ipfn_fast.noise import estimate_noise

names = sys.argv[1].split(",")
meshes = [Path(__file__).resolve().parents[2] / "shared/data/meshes" / m for m in names]
for c in evaluation_clouds(meshes, [int(r) for r in sys.argv[2].split(",")], [("gaussian", s) for s in (0.01, 0.015, 0.02, 0.025)], ["poisson", "scanline"]):
    est0 = estimate_noise(c.noisy)
    row = {"noisy": chamfer_distance(c.noisy, c.clean) * 1e5}
    o1 = ipfn_fast.denoise(c.noisy, niters=1); row["n1"] = chamfer_distance(o1, c.clean) * 1e5
    est1 = estimate_noise(o1)
    o2 = ipfn_fast.denoise(c.noisy, niters=2); row["n2"] = chamfer_distance(o2, c.clean) * 1e5
    o2b = ipfn_fast.denoise(o1, niters=1); row["re"] = chamfer_distance(o2b, c.clean) * 1e5
    print(f"EST {est0*100:.3f} -> {est1*100:.3f}", c.shape, c.sampling, c.resolution, c.scale, {k: round(v, 2) for k, v in row.items()}, flush=True)
