"""Does the policy's projection-and-cap threshold (``pipeline.AUTO_GUARD_BELOW``, chosen at
10K points) hold for denser clouds? ``denoise``'s defaults against the same policy with the
projection turned off, on clouds of the training meshes.

    python scripts/eval_guard_density.py                         # 12 training meshes, 50K
    python scripts/eval_guard_density.py --resolution 10000 --noise 0.01,0.02 --every 3
    python scripts/eval_guard_density.py --noise 0.005 --off QUADRIC_BELOW   # no quadric half
    python scripts/eval_guard_density.py --off COHERENCE_BELOW --shapes eval --resolution 10000 \
        --noise 0.005,0.0075,0.01,0.015 --samplings poisson,scanline      # the coherence step

The meshes are every ``--every``-th (from ``--offset``) of the 36 that are not evaluation meshes (sorted by
name: a fixed rule, no picking), or ``--shapes eval`` (the 6 evaluation meshes) or a comma
list of stems; Poisson-disk samples unless ``--samplings`` says more (the protocol's clouds,
``ipfn_fast.evaluate.evaluation_clouds``). ``defaults`` is ``denoise(noisy)``; ``no project``
the same call with ``AUTO_GUARD_BELOW = 0`` (no projection onto normals, no cap, no quadric
half; the weights are chosen as before), or with the threshold ``--off`` names set to 0
(``QUADRIC_BELOW``: the projection and cap kept, the quadric half off; ``COHERENCE_BELOW``:
the policy without its last step, :func:`ipfn_fast.pipeline.coherence_revert`). Per cloud: the estimated noise, the median radius
of a 1000-point patch (``geometry.median_patch_radius``, unit sphere) and their ratio rho,
and both CDs (x 1e5). Then the mean CD per noise level and the share of clouds where
projecting wins, with rho's range.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_guard import SHAPES, select_meshes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=50000)
    parser.add_argument("--noise", default="0.005,0.01")
    parser.add_argument("--every", type=int, default=3, help="every n-th training mesh")
    parser.add_argument("--offset", type=int, default=0, help="... from this one on")
    parser.add_argument("--off", default="AUTO_GUARD_BELOW",
                        choices=["AUTO_GUARD_BELOW", "QUADRIC_BELOW", "COHERENCE_BELOW"],
                        help="the pipeline threshold the compared variant sets to 0")
    parser.add_argument("--shapes", default="train",
                        help="train (every --every-th non-evaluation mesh), eval, or stems")
    parser.add_argument("--samplings", default="poisson", help="poisson, scanline, ...")
    parser.add_argument("--meshes", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared/data/meshes")
    args = parser.parse_args()

    import ipfn_fast
    from ipfn_fast import pipeline
    from ipfn_fast.evaluate import evaluation_clouds
    from ipfn_fast.geometry import median_patch_radius, unit_sphere
    from ipfn_fast.metrics import chamfer_distance
    from ipfn_fast.noise import estimate_noise

    if args.every < 1 or args.offset < 0:
        parser.error(f"--every must be >= 1 and --offset >= 0; got {args.every}, {args.offset}")
    if args.shapes == "train":
        files = select_meshes(args.meshes, "train")
        meshes = files[args.offset:: args.every]
        print(f"{len(meshes)} of {len(files)} training meshes: "
              f"{', '.join(m.stem for m in meshes)}", flush=True)
    else:
        meshes = select_meshes(args.meshes, ",".join(SHAPES) if args.shapes == "eval"
                               else args.shapes)
    samplings = [s.strip() for s in args.samplings.split(",") if s.strip()]
    from ipfn_fast.sampling import SAMPLINGS

    unknown = sorted(set(samplings) - set(SAMPLINGS)) or ([] if samplings else ["(none)"])
    if unknown:
        parser.error(f"--samplings: {', '.join(unknown)} not among {', '.join(SAMPLINGS)}")
    try:
        specs = [("gaussian", float(s)) for s in args.noise.split(",")]
    except ValueError:
        parser.error(f"--noise: comma-separated stds (fractions of the radius); got {args.noise!r}")
    rows = []
    threshold = getattr(pipeline, args.off)
    for c in evaluation_clouds(meshes, [args.resolution], specs, samplings):
        unit = unit_sphere(c.noisy).apply(c.noisy)
        sigma = estimate_noise(c.noisy)
        radius = median_patch_radius(unit, 1000)
        project = ipfn_fast.denoise(c.noisy)
        setattr(pipeline, args.off, 0.0)
        try:
            free = ipfn_fast.denoise(c.noisy)
        finally:
            setattr(pipeline, args.off, threshold)
        cds = [chamfer_distance(x, c.clean) * 1e5 for x in (c.noisy, project, free)]
        rows.append((c.scale, sigma, radius, *cds, samplings.index(c.sampling)))
        print(f"{c.shape} {c.sampling} {c.scale * 100:g}%: noise read {sigma * 100:.3f} %, patch radius "
              f"{radius:.4f}, rho {sigma / radius:.4f}; CD noisy {cds[0]:.3f}, defaults "
              f"{cds[1]:.3f}, {args.off} = 0: {cds[2]:.3f}", flush=True)
    other = "no project" if args.off == "AUTO_GUARD_BELOW" else f"{args.off} = 0"
    print(f"\n{args.resolution} points; mean CD x 1e5, in brackets the clouds with a higher CD "
          f"than their input\n")
    print(f"| sampling | noise | clouds | rho (min-max) | noisy | defaults | {other} | "
          f"defaults win |")
    print("|---|---|---|---|---|---|---|---|")
    table = np.array(rows)
    for which, sampling in enumerate(samplings):
        for scale in sorted(set(table[:, 0])):
            t = table[(table[:, 0] == scale) & (table[:, 6] == which)]
            rho = t[:, 1] / t[:, 2]
            worse = [int((t[:, col] > t[:, 3]).sum()) for col in (4, 5)]
            print(f"| {sampling} | {scale * 100:g} % | {len(t)} | {rho.min():.3f}-{rho.max():.3f} | "
                  f"{t[:, 3].mean():.2f} | {t[:, 4].mean():.2f} ({worse[0]}) | "
                  f"{t[:, 5].mean():.2f} ({worse[1]}) | {int((t[:, 4] < t[:, 5]).sum())} of {len(t)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
