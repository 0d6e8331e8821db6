"""Which clouds of the do-no-harm grid does the quadric half's density rule
(``pipeline.quadric_half_below``, v0.10) change, and how: every cloud whose decision differs
from the plain ``QUADRIC_BELOW`` threshold, denoised both ways.

    python scripts/eval_quadric_flips.py                      # 10K, both samplings, 0.1-0.5 %
    python scripts/eval_quadric_flips.py --resolution 50000 --samplings poisson --shapes alligator,m32

Only meshes whose 10K clouds have patches narrower than ``QUADRIC_PATCH_RADIUS`` can flip at
10K, but every mesh of ``--shapes`` (default: all 42) is read. Prints each flipped cloud's
CD (x 1e5) noisy / before (the rule off: ``QUADRIC_PATCH_RADIUS`` ~ 0) / after, and the means.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_guard import select_meshes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=10000)
    parser.add_argument("--noise", default="0.001,0.0025,0.005")
    parser.add_argument("--samplings", default="poisson,scanline")
    parser.add_argument("--shapes", default="all",
                        help="'all', 'train' (no evaluation mesh) or a comma list of mesh stems")
    parser.add_argument("--meshes", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared/data/meshes")
    args = parser.parse_args()

    import ipfn_fast
    from ipfn_fast import pipeline
    from ipfn_fast.evaluate import evaluation_clouds
    from ipfn_fast.geometry import median_patch_radius, network_normalization, unit_sphere
    from ipfn_fast.metrics import chamfer_distance
    from ipfn_fast.noise import estimate_noise

    files = select_meshes(args.meshes, args.shapes)
    specs = [("gaussian", float(s)) for s in args.noise.split(",")]
    rows = []
    for c in evaluation_clouds(files, [args.resolution], specs, args.samplings.split(",")):
        norm = network_normalization(c.noisy)
        relative = estimate_noise(c.noisy) * unit_sphere(c.noisy).scale / norm.scale
        radius = median_patch_radius(norm.apply(c.noisy), 1000)
        if not pipeline.quadric_half_below(radius) <= relative < pipeline.QUADRIC_BELOW:
            continue
        after = chamfer_distance(ipfn_fast.denoise(c.noisy), c.clean) * 1e5
        keep = pipeline.QUADRIC_PATCH_RADIUS
        pipeline.QUADRIC_PATCH_RADIUS = 1e-12  # every patch "wide": the plain threshold
        try:
            before = chamfer_distance(ipfn_fast.denoise(c.noisy), c.clean) * 1e5
        finally:
            pipeline.QUADRIC_PATCH_RADIUS = keep
        noisy = chamfer_distance(c.noisy, c.clean) * 1e5
        rows.append((noisy, before, after))
        print(f"{c.shape} {c.sampling} {c.scale * 100:g}%: noise read {relative * 100:.3f} %, "
              f"patch radius {radius:.3f}; CD noisy {noisy:.3f}, before {before:.3f}, "
              f"after {after:.3f}", flush=True)
    if rows:
        mean = np.mean(rows, axis=0)
        print(f"\n{len(rows)} clouds flipped; mean CD noisy {mean[0]:.3f}, before {mean[1]:.3f}, "
              f"after {mean[2]:.3f}")
    else:
        print("\nno cloud flipped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
