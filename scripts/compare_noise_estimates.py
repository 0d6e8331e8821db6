"""The noise estimate of v0.5 against v0.4's on every mesh of ../shared/data/meshes.

    python scripts/compare_noise_estimates.py 10000 > docs/results/noise_estimate_v05_10k.log
    python scripts/compare_noise_estimates.py 50000 0,0.0025,0.005,0.01,0.02,0.025

The protocol's clouds (ipfn_fast.evaluate.evaluation_clouds: Poisson-disk and scan-line
samples, Gaussian noise of the given levels, default 0-2.5 %) of all 42 meshes; each line is
one cloud's estimate in % of the unit-sphere radius, v0.4's (v0.5 with its three new tests
switched off: the residuals' kurtosis, noise._sheet_factor; the easing of the half-radius
reading, noise._THIN_EASED; the 12-point fits where the noise is small against their size,
noise._SMALL_SIZE_FULL/_EASED) and v0.5's, marked CHANGED where they differ by more than
2 %, with the truth.
"""

import sys
from pathlib import Path

from ipfn_fast import noise
from ipfn_fast.evaluate import evaluation_clouds
from ipfn_fast.geometry import unit_sphere

MESHES = Path(__file__).resolve().parents[2] / "shared/data/meshes"


def v04_estimate(points) -> float:
    """estimate_noise with v0.5's three tests switched off (module state restored after)."""
    saved = (noise._sheet_factor, noise._THIN_EASED, noise._SMALL_SIZE_FULL,
             noise._SMALL_SIZE_EASED)
    noise._sheet_factor = lambda kurtosis: 1.0
    noise._THIN_EASED = noise._THIN_MAX * (1 + 1e-12)  # the step at _THIN_MAX
    noise._SMALL_SIZE_FULL, noise._SMALL_SIZE_EASED = -1.0, -0.5  # never trusted by size
    try:
        return noise.estimate_noise(points)
    finally:
        (noise._sheet_factor, noise._THIN_EASED, noise._SMALL_SIZE_FULL,
         noise._SMALL_SIZE_EASED) = saved


def main() -> None:
    resolution = int(sys.argv[1]) if len(sys.argv) > 1 else 10000
    levels = ([float(x) for x in sys.argv[2].split(",")] if len(sys.argv) > 2
              else [0, 0.001, 0.0025, 0.005, 0.01, 0.02, 0.025])
    meshes = sorted(p for p in MESHES.iterdir()
                    if p.suffix.lower() in (".obj", ".off", ".ply", ".stl"))
    for c in evaluation_clouds(meshes, [resolution], [("gaussian", s) for s in levels],
                               ["poisson", "scanline"]):
        new = noise.estimate_noise(c.noisy)
        old = v04_estimate(c.noisy)
        flag = "CHANGED" if abs(new - old) > 0.02 * max(old, 1e-9) else ""
        truth = c.scale * c.radius / unit_sphere(c.noisy).scale
        print(f"{c.shape:18s} {c.sampling:8s} {c.scale * 100:.2f}% old {old * 100:.3f} "
              f"new {new * 100:.3f} true {truth * 100:.3f} {flag}", flush=True)


if __name__ == "__main__":
    main()
