"""The low-noise weights' threshold: ``denoise``'s defaults against the policy held on either
side of ``pipeline.AUTO_LOW_NOISE_BELOW`` and against the mean of those two outputs.

    python scripts/eval_threshold_blend.py --shapes all > docs/results/threshold_blend_v018.log

The protocol's clouds (``ipfn_fast.evaluate.evaluation_clouds``) of ``--shapes`` (a comma list
of stems, ``train`` or ``all``, as in ``scripts/eval_guard.py``), ``--resolution`` points,
Poisson-disk and scan-line samples, Gaussian noise of ``--noise`` (default 0.75 %, the
threshold). "low" is ``denoise(noisy, noise=0.995 x threshold)`` (the ``lownoise`` weights
and the low-noise parts of the policy), "high" the same at 1.005 x threshold (``default``),
both in the network's scale (``geometry.network_normalization``); "mean" is their average,
point by point (the same input rows, so the outputs pair up). Per cloud: the estimate (% of
the unit-sphere radius) and the CDs (x 1e5) of the input, the defaults, low, high and mean;
then the mean CDs per sampling with the clouds worse than their input.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_guard import select_meshes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", default="all", help="comma list of stems, train or all")
    parser.add_argument("--noise", type=float, default=0.0075, help="the noise std (fraction)")
    parser.add_argument("--resolution", type=int, default=10000)
    parser.add_argument("--meshes", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared/data/meshes")
    args = parser.parse_args()
    if not 0 < args.noise < 1:
        parser.error(f"--noise must be a fraction in (0, 1); got {args.noise}")
    if args.resolution < 100:
        parser.error(f"--resolution must be at least 100 points; got {args.resolution}")

    import ipfn_fast
    from ipfn_fast import pipeline
    from ipfn_fast.evaluate import evaluation_clouds
    from ipfn_fast.geometry import network_normalization
    from ipfn_fast.metrics import chamfer_distance
    from ipfn_fast.noise import estimate_noise

    threshold = pipeline.AUTO_LOW_NOISE_BELOW
    columns = ("noisy", "defaults", "low", "high", "mean")
    print("shape sampling | read % | CD x 1e5: " + " ".join(columns), flush=True)
    table: dict[str, list[list[float]]] = {}
    for c in evaluation_clouds(select_meshes(args.meshes, args.shapes), [args.resolution],
                               [("gaussian", args.noise)], ["poisson", "scanline"]):
        scale = network_normalization(c.noisy).scale
        low = ipfn_fast.denoise(c.noisy, noise=0.995 * threshold * scale)
        high = ipfn_fast.denoise(c.noisy, noise=1.005 * threshold * scale)
        outputs = (c.noisy, ipfn_fast.denoise(c.noisy), low, high, 0.5 * (low + high))
        cds = [chamfer_distance(x, c.clean) * 1e5 for x in outputs]
        table.setdefault(c.sampling, []).append(cds)
        print(f"{c.shape} {c.sampling} | {estimate_noise(c.noisy) * 100:.3f} | "
              + " ".join(f"{x:.3f}" for x in cds), flush=True)
    print("\n| sampling | clouds | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 2) + "|")
    for sampling, rows in table.items():
        t = np.array(rows)
        cells = [f"{t[:, 0].mean():.2f}"] + [f"{t[:, i].mean():.2f} ({int((t[:, i] > t[:, 0]).sum())})"
                                             for i in range(1, len(columns))]
        print(f"| {sampling} | {len(t)} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
