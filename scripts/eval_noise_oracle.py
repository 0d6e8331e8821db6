"""How much does the noise reading cost? ``denoise``'s defaults (the noise estimated)
against the same policy told the true noise, or a share of it, and against one or two
passes at the true noise, on the protocol's clouds.

    python scripts/eval_noise_oracle.py --shapes octagonal_pocket,plate_holes --noise 0.01,0.015
    python scripts/eval_noise_oracle.py --shapes cycloidal --noise 0.0025,0.005,0.01 --samplings poisson

The meshes are ``--shapes`` (a comma list of stems, ``train`` or ``all``, as in
``scripts/eval_guard.py``), ``--resolution`` points, Gaussian noise of the ``--noise`` stds
(fractions of the unit-sphere radius). Per cloud: the estimate (% of the radius) and the CD
(x 1e5) of the noisy input, of ``denoise(noisy)``, of ``denoise(noisy, noise=f * truth)``
for f in 1, 0.75, 0.5, and of ``denoise(noisy, noise=truth, niters=1 | 2)`` (``--quick``:
the input, the defaults and f = 1 only)
(``docs/results/noise_size_cal_v018_tried.txt``: the policy's second pass at 1.5 % on the
pocketed and holed plates).
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_guard import select_meshes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", required=True, help="comma list of stems, train or all")
    parser.add_argument("--noise", default="0.005,0.01,0.015")
    parser.add_argument("--samplings", default="poisson,scanline")
    parser.add_argument("--resolution", type=int, default=10000)
    parser.add_argument("--quick", action="store_true",
                        help="only the noisy input, the defaults and the truth")
    parser.add_argument("--meshes", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared/data/meshes")
    args = parser.parse_args()

    import ipfn_fast
    from ipfn_fast.evaluate import evaluation_clouds
    from ipfn_fast.metrics import chamfer_distance
    from ipfn_fast.noise import estimate_noise
    from ipfn_fast.sampling import SAMPLINGS

    try:
        levels = [float(s) for s in args.noise.split(",")]
    except ValueError:
        parser.error(f"--noise: comma-separated stds (fractions of the radius); got {args.noise!r}")
    if not levels or min(levels) <= 0:
        parser.error(f"--noise: stds must be > 0 (the truth is divided into shares); got {args.noise!r}")
    samplings = [s.strip() for s in args.samplings.split(",") if s.strip()]
    unknown = sorted(set(samplings) - set(SAMPLINGS)) or ([] if samplings else ["(none)"])
    if unknown:
        parser.error(f"--samplings: {', '.join(unknown)} not among {', '.join(SAMPLINGS)}")
    if args.resolution < 100:
        parser.error(f"--resolution must be at least 100 points; got {args.resolution}")
    meshes = select_meshes(args.meshes, args.shapes)
    print("shape sampling noise | read % | CD x 1e5: noisy, defaults, truth"
          + ("" if args.quick else ", 0.75 truth, 0.5 truth, truth 1 pass, truth 2 passes"),
          flush=True)
    for c in evaluation_clouds(meshes, [args.resolution], [("gaussian", s) for s in levels],
                               samplings):
        truth = c.scale * c.radius  # the std in the cloud's units

        runs = [c.noisy, ipfn_fast.denoise(c.noisy)]
        runs += [ipfn_fast.denoise(c.noisy, noise=f * truth)
                 for f in ((1.0,) if args.quick else (1.0, 0.75, 0.5))]
        if not args.quick:
            runs += [ipfn_fast.denoise(c.noisy, noise=truth, niters=n) for n in (1, 2)]
        print(f"{c.shape} {c.sampling} {c.scale * 100:g}% | {estimate_noise(c.noisy) * 100:.3f} | "
              + " ".join(f"{chamfer_distance(x, c.clean) * 1e5:.3f}" for x in runs), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
