"""What does a change of the noise estimate do to ``denoise``? ``denoise`` told the old
reading against the same call told the new one, on the clouds whose reading changed.

    python scripts/compare_noise_estimates.py 10000 > est10k.log
    python scripts/ab_noise_reading.py est10k.log 10000 > docs/results/noise_sized_v018_ab_10k.log
    python scripts/compare_noise_estimates.py 10000 0.001,0.0025,0.005,0.01 range > range.log
    python scripts/ab_noise_reading.py range.log 10000 --jet 12

(Up to v0.18 its lines named the two readings v0.17 and v0.18; since v0.19 old and new.)

Reads a ``scripts/compare_noise_estimates.py`` log (its lines marked CHANGED, or with
``--all`` also those marked changed: shape, sampling, noise kind (gaussian in logs before
v0.20, which name none), noise level, old and new estimate in % of the unit-sphere radius),
rebuilds those clouds (``ipfn_fast.evaluate.evaluation_clouds``, the same seeds) at the given
resolution and prints, per cloud, the CD (x 1e5) of the noisy input, of CGAL's jet smoothing
with ``--jet`` neighbours (if given) and of ``denoise(noisy, noise=reading)`` for either
reading, and their ratio; then the mean CDs per split (the 6 evaluation meshes, the others),
sampling and level, with the clouds worse than their input in brackets. Every cloud whose
reading did not change gets the same output from both (the policy reads the noise once), so
the rest of a grid is as before.
"""

import argparse
import collections
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_guard import SHAPES, select_meshes

LINE = re.compile(r"(\S+)\s+(\S+)\s+(?:([a-z_]+)\s+)?([\d.]+)% old ([\d.]+) new ([\d.]+) "
                  r"true ([\d.]+) (CHANGED|changed)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", type=Path, help="a compare_noise_estimates.py log")
    parser.add_argument("resolution", type=int, help="the points per cloud of that log")
    parser.add_argument("--all", action="store_true",
                        help="also the clouds whose reading changed by less than 2 %%")
    parser.add_argument("--jet", type=int, default=0,
                        help="also CGAL jet smoothing with this many neighbours (0: none)")
    parser.add_argument("--meshes", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared/data/meshes")
    args = parser.parse_args()
    if not args.log.is_file():
        parser.error(f"log: no file {args.log}")
    if args.resolution < 100:
        parser.error(f"resolution must be at least 100 points; got {args.resolution}")

    import ipfn_fast
    from ipfn_fast.evaluate import evaluation_clouds
    from ipfn_fast.geometry import unit_sphere
    from ipfn_fast.metrics import chamfer_distance

    def told(points, sigma):
        """``denoise`` given the reading ``sigma`` (input units), also where it is 0 (which
        ``noise=`` does not take): the policy's one estimate returns it, the second pass's
        estimate of its output (``structure_tests=False``) stays the estimator's."""
        if sigma > 0:
            return ipfn_fast.denoise(points, noise=sigma)
        from ipfn_fast import noise

        estimate = noise.estimate_noise

        def reading(pts, **kwargs):
            return estimate(pts, **kwargs) if kwargs.get("structure_tests", True) is False else 0.0

        noise.estimate_noise = reading
        try:
            return ipfn_fast.denoise(points)
        finally:
            noise.estimate_noise = estimate

    jet = None
    if args.jet:
        from ipfn_fast.evaluate import jet_method

        jet = jet_method(args.jet)
    # shape -> (sampling, kind, level) -> (old, new)
    wanted = collections.defaultdict(dict)
    for line in args.log.read_text().splitlines():
        m = LINE.match(line)
        if m and (args.all or m.group(8) == "CHANGED"):
            shape, sampling, kind, level, old, new = m.groups()[:6]
            key = (sampling, kind or "gaussian", round(float(level) / 100, 6))
            wanted[shape][key] = (float(old) / 100, float(new) / 100)
    if not wanted:
        parser.error(f"log: {args.log} has no {'changed' if args.all else 'CHANGED'} line")
    table = collections.defaultdict(list)
    for shape in sorted(wanted):
        reads = wanted[shape]
        specs = sorted({(kind, level) for _, kind, level in reads})
        samplings = sorted({sampling for sampling, _, _ in reads})
        for c in evaluation_clouds(select_meshes(args.meshes, shape), [args.resolution],
                                   specs, samplings):
            key = (c.sampling, c.kind, round(c.scale, 6))
            if key not in reads:
                continue
            old, new = reads[key]
            radius = unit_sphere(c.noisy).scale  # the estimates are fractions of it
            outputs = [c.noisy, *([jet(c.noisy)] if jet else []),
                       told(c.noisy, old * radius), told(c.noisy, new * radius)]
            cds = [chamfer_distance(x, c.clean) * 1e5 for x in outputs]
            peer = f" jet k={args.jet} {cds[1]:.3f}" if jet else ""
            print(f"{shape} {c.sampling} {c.kind} {c.scale * 100:g}% read {old * 100:.3f} -> "
                  f"{new * 100:.3f}: CD noisy {cds[0]:.3f}{peer} old {cds[-2]:.3f} "
                  f"new {cds[-1]:.3f} ratio {cds[-1] / cds[-2]:.4f}", flush=True)
            split = "evaluation" if shape in SHAPES else "others"
            table[(split, c.sampling, c.kind, c.scale)].append(cds)
    names = ["noisy", *([f"jet k={args.jet}"] if jet else []), "old reading", "new reading"]
    print("\nMean CD x 1e5 of the clouds whose reading changed (in brackets: worse than "
          "their input)\n")
    print("| meshes | sampling | noise | clouds | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 4) + "|")
    for (split, sampling, kind, level), rows in sorted(table.items()):
        t = np.array(rows)
        cells = [f"{t[:, 0].mean():.3f}"] + [f"{t[:, i].mean():.3f} ({int((t[:, i] > t[:, 0]).sum())})"
                                             for i in range(1, len(names))]
        print(f"| {split} | {sampling} | {kind} {level * 100:g} % | {len(t)} | "
              + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
