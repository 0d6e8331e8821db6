"""What does a change of the noise estimate do to ``denoise``? ``denoise`` told the old
reading against the same call told the new one, on the clouds whose reading changed.

    python scripts/compare_noise_estimates.py 10000 > est10k.log
    python scripts/ab_noise_reading.py est10k.log 10000 > docs/results/noise_sized_v018_ab_10k.log

(Up to v0.18 its lines named the two readings v0.17 and v0.18; since v0.19 old and new.)

Reads a ``scripts/compare_noise_estimates.py`` log (its lines marked CHANGED: shape,
sampling, noise level, old and new estimate in % of the unit-sphere radius), rebuilds those
clouds (``ipfn_fast.evaluate.evaluation_clouds``, the same seeds) at the given resolution and
prints, per cloud, the CD (x 1e5) of the noisy input and of ``denoise(noisy, noise=reading)``
for either reading, and their ratio. Every cloud whose reading did not change gets the same
output from both (the policy reads the noise once), so the rest of a grid is as before.
"""

import argparse
import collections
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_guard import select_meshes

LINE = re.compile(r"(\S+)\s+(\S+)\s+([\d.]+)% old ([\d.]+) new ([\d.]+) true ([\d.]+) CHANGED")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", type=Path, help="a compare_noise_estimates.py log")
    parser.add_argument("resolution", type=int, help="the points per cloud of that log")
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

    wanted = collections.defaultdict(dict)  # shape -> (sampling, level) -> (old, new)
    for number, line in enumerate(args.log.read_text().splitlines(), 1):
        m = LINE.match(line)
        if m:
            shape, sampling, level, old, new, _ = m.groups()
            wanted[shape][(sampling, round(float(level) / 100, 6))] = (float(old) / 100,
                                                                       float(new) / 100)
    if not wanted:
        parser.error(f"log: {args.log} has no CHANGED line")
    for shape in sorted(wanted):
        reads = wanted[shape]
        levels = sorted({level for _, level in reads})
        samplings = sorted({sampling for sampling, _ in reads})
        for c in evaluation_clouds(select_meshes(args.meshes, shape), [args.resolution],
                                   [("gaussian", s) for s in levels], samplings):
            key = (c.sampling, round(c.scale, 6))
            if key not in reads:
                continue
            old, new = reads[key]
            radius = unit_sphere(c.noisy).scale  # the estimates are fractions of it
            cds = [chamfer_distance(x, c.clean) * 1e5
                   for x in (c.noisy, ipfn_fast.denoise(c.noisy, noise=old * radius),
                             ipfn_fast.denoise(c.noisy, noise=new * radius))]
            print(f"{shape} {c.sampling} {c.scale * 100:g}% read {old * 100:.3f} -> "
                  f"{new * 100:.3f}: CD noisy {cds[0]:.3f} old {cds[1]:.3f} new {cds[2]:.3f} "
                  f"ratio {cds[2] / cds[1]:.4f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
