"""The noise estimate (``ipfn_fast.noise.estimate_noise``): its time and reading with and
without one of its rules, side by side in one run.

Usage: python benches/bench_noise.py [--rule dense|sized|oriented] [--sizes 50000,1000000]
                                     [--noise 0.002,0.01,0.02] [--repeats 3]

Cloud: N points on a unit sphere with Gaussian noise of the given stds (fractions of the
radius), float64. ``--rule dense`` (default): "without" sets ``noise._DENSE_RATIO`` to
infinity, so a dense cloud is never read again on a thinned subset (v0.18's estimate);
``--rule sized``: ``noise._SIZED_RELIABLE`` to infinity, so v0.18's sized reading is taken
from the full cloud's fits and never thinned; ``--rule oriented``: v0.20's orientation
readings are not computed (``noise._query_normals`` and ``noise._orientation_reading``
replaced by no-ops; the rule then never applies, which on these isotropic clouds it never
does anyway). Both estimates are printed (over the true std),
which differ only where the rule changed the reading. Medians of ``--repeats`` runs after
one warm-up; both variants alternate in the same process.
"""

from __future__ import annotations

import argparse

import numpy as np
from _paths import median_time


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="50000,1000000")
    parser.add_argument("--noise", default="0.002,0.01,0.02")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rule", default="dense", choices=["dense", "sized", "oriented"],
                        help="the rule that the compared variant turns off")
    args = parser.parse_args()
    try:
        sizes = [int(float(s)) for s in args.sizes.split(",")]
        levels = [float(s) for s in args.noise.split(",")]
    except ValueError:
        parser.error(f"--sizes / --noise: comma-separated numbers; got {args.sizes!r}, "
                     f"{args.noise!r}")
    if args.repeats < 1 or min(sizes) < 100 or min(levels) < 0:
        parser.error("--repeats must be >= 1, every size >= 100 and every noise >= 0")

    from ipfn_fast import noise
    from ipfn_fast.geometry import unit_sphere

    if args.rule == "oriented":
        off = {"_query_normals": lambda *_: None, "_orientation_reading": lambda *_: (0.0, 0.0)}
        label = "noise._query_normals and noise._orientation_reading = no-ops"
    else:
        name = {"dense": "_DENSE_RATIO", "sized": "_SIZED_RELIABLE"}[args.rule]
        off = {name: float("inf")}
        label = f"noise.{name} = inf"

    def without_thinning(points):
        saved = {key: getattr(noise, key) for key in off}
        for key, value in off.items():
            setattr(noise, key, value)
        try:
            return noise.estimate_noise(points)
        finally:
            for key, value in saved.items():
                setattr(noise, key, value)

    print(f"rule: {args.rule} (without it: {label})\n")
    print("| points | noise | with s | without s | the rule's cost s | estimate / truth: with, "
          "without |")
    print("|---|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for n in sizes:
        sphere = rng.normal(size=(n, 3))
        sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
        for level in levels:
            noisy = sphere + rng.normal(0, level, sphere.shape)
            full = median_time(lambda p=noisy: noise.estimate_noise(p), args.repeats, warmup=1)
            plain = median_time(lambda p=noisy: without_thinning(p), args.repeats, warmup=1)
            truth = level / unit_sphere(noisy).scale  # the estimates' unit
            print(f"| {n:,} | {level * 100:g} % | {full:.3f} | {plain:.3f} | {full - plain:+.3f} | "
                  f"{noise.estimate_noise(noisy) / truth:.3f}, "
                  f"{without_thinning(noisy) / truth:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
