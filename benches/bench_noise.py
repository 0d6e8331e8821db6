"""The noise estimate (``ipfn_fast.noise.estimate_noise``): its time with v0.18's sized
reading (the 12-point fits read again on thinned clouds where the noise is large against
them) and with that reading on the full cloud only, side by side in one run.

Usage: python benches/bench_noise.py [--sizes 50000,1000000] [--noise 0.002,0.01,0.02] [--repeats 3]

Cloud: N points on a unit sphere with Gaussian noise of the given stds (fractions of the
radius), float64. "no thinning" sets ``noise._SIZED_RELIABLE`` to infinity, so the sized
reading is taken from the full cloud's fits and never thinned; the estimates of both are
printed, which differ only where thinning changed the reading. Medians of ``--repeats``
runs after one warm-up; both variants alternate in the same process.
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

    def without_thinning(points):
        saved = noise._SIZED_RELIABLE
        noise._SIZED_RELIABLE = float("inf")
        try:
            return noise.estimate_noise(points)
        finally:
            noise._SIZED_RELIABLE = saved

    print("| points | noise | v0.18 s | no thinning s | thinning's cost s | estimate v0.18 / "
          "no thinning (%) |")
    print("|---|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for n in sizes:
        sphere = rng.normal(size=(n, 3))
        sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
        for level in levels:
            noisy = sphere + rng.normal(0, level, sphere.shape)
            full = median_time(lambda p=noisy: noise.estimate_noise(p), args.repeats, warmup=1)
            plain = median_time(lambda p=noisy: without_thinning(p), args.repeats, warmup=1)
            print(f"| {n:,} | {level * 100:g} % | {full:.3f} | {plain:.3f} | {full - plain:+.3f} | "
                  f"{noise.estimate_noise(noisy) * 100:.3f} / {without_thinning(noisy) * 100:.3f} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
