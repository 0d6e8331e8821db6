"""Range noise (a depth error along the rays of one sensor): ``denoise`` with its own noise
reading against ``denoise`` told the noise, as a per-axis std or as the depth std.

    python scripts/eval_range_noise.py > docs/results/range_noise_told_v020.txt
    python scripts/eval_range_noise.py --shapes train --noise 0.005

The protocol's clouds (``ipfn_fast.evaluate.evaluation_clouds``) of ``--shapes`` (a comma
list of stems, ``train`` or ``all``, as in ``scripts/eval_guard.py``; default the 6
evaluation meshes), ``--resolution`` points, Poisson-disk and scan-line samples, with
``add_noise(kind="range")`` of each ``--noise`` (the depth error's std is sqrt(3) times that
fraction of the radius, the per-axis std of isotropic noise of the same total variance is
the fraction itself). Per cloud the CD (x 1e5) of the input, of CGAL's jet smoothing (k =
12), of ``denoise`` with its defaults, of ``denoise(noise=per-axis std)`` and of
``denoise(noise=depth std)``; then the means per sampling and level with the clouds worse
than their input in brackets. Which of the two a user should pass for a sensor's
specification is what this measures.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_guard import SHAPES, noise_levels, select_meshes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", default=",".join(SHAPES),
                        help="comma list of stems, train or all (default: the 6 evaluation meshes)")
    parser.add_argument("--noise", default="0.005,0.01",
                        help="comma list of range-noise scales (fractions of the radius)")
    parser.add_argument("--resolution", type=int, default=10000)
    parser.add_argument("--meshes", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared/data/meshes")
    args = parser.parse_args()
    levels = noise_levels(parser, args.noise)

    import ipfn_fast
    from ipfn_fast.evaluate import evaluation_clouds, jet_method
    from ipfn_fast.geometry import unit_sphere
    from ipfn_fast.metrics import chamfer_distance

    jet = jet_method(12)
    names = ["noisy", "jet k=12", "defaults", "noise=per-axis std", "noise=depth std"]
    print("shape sampling noise | CD x 1e5: " + ", ".join(names), flush=True)
    rows: dict[tuple[str, float], list[list[float]]] = {}
    for c in evaluation_clouds(select_meshes(args.meshes, args.shapes), [args.resolution],
                               [("range", x) for x in levels], ["poisson", "scanline"]):
        std = c.scale * unit_sphere(c.noisy).scale  # per axis, in the cloud's units
        outputs = [c.noisy, jet(c.noisy), ipfn_fast.denoise(c.noisy),
                   ipfn_fast.denoise(c.noisy, noise=std),
                   ipfn_fast.denoise(c.noisy, noise=np.sqrt(3.0) * std)]
        cds = [chamfer_distance(x, c.clean) * 1e5 for x in outputs]
        rows.setdefault((c.sampling, c.scale), []).append(cds)
        print(f"{c.shape} {c.sampling} {c.scale * 100:g}% | " + " ".join(f"{x:.3f}" for x in cds),
              flush=True)
    print("\nMean CD x 1e5 (clouds worse than their input)\n")
    print("| sampling | range noise | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 2) + "|")
    for (sampling, level), values in sorted(rows.items()):
        t = np.array(values)
        cells = [f"{t[:, 0].mean():.2f}"] + [f"{t[:, i].mean():.2f} ({int((t[:, i] > t[:, 0]).sum())})"
                                             for i in range(1, len(names))]
        print(f"| {sampling} | {level * 100:g} % | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
