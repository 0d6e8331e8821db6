"""The noise estimate of v0.20 against v0.19's on every mesh of ../shared/data/meshes.

    python scripts/compare_noise_estimates.py 10000 > docs/results/noise_estimate_v020_10k.log
    python scripts/compare_noise_estimates.py 50000 0,0.0025,0.005,0.01,0.02,0.025
    python scripts/compare_noise_estimates.py 10000 0.001,0.0025,0.005,0.01 range

The protocol's clouds (ipfn_fast.evaluate.evaluation_clouds: Poisson-disk and scan-line
samples, noise of the given levels, default 0-2.5 %, of the given kind, default gaussian) of
all 42 meshes; each line is one cloud's estimate in % of the unit-sphere radius, v0.19's
(v0.20 without the orientation rule, noise._ORIENTED_RHO and _ORIENTED_RHO_WIDE) and v0.20's, marked CHANGED where
they differ by more than 2 % and changed where they differ at all, with the truth (the
per-axis std). (v0.19's comparison with v0.18 is this script at commit ca11ec7; v0.18's
with v0.17, docs/results/noise_estimate_v018_10k.log, at ec12c50; v0.5's with v0.4 at
9ee52fe.)
"""

import sys
from pathlib import Path

from ipfn_fast import noise
from ipfn_fast.evaluate import evaluation_clouds
from ipfn_fast.geometry import unit_sphere

MESHES = Path(__file__).resolve().parents[2] / "shared/data/meshes"


def previous_estimate(points) -> float:
    """estimate_noise without v0.20's orientation rule (module state restored after)."""
    saved = noise._ORIENTED_RHO, noise._ORIENTED_RHO_WIDE
    noise._ORIENTED_RHO = noise._ORIENTED_RHO_WIDE = float("inf")  # no correlation is above
    try:
        return noise.estimate_noise(points)
    finally:
        noise._ORIENTED_RHO, noise._ORIENTED_RHO_WIDE = saved


def main() -> None:
    resolution = int(sys.argv[1]) if len(sys.argv) > 1 else 10000
    levels = ([float(x) for x in sys.argv[2].split(",")] if len(sys.argv) > 2
              else [0, 0.001, 0.0025, 0.005, 0.01, 0.02, 0.025])
    kind = sys.argv[3] if len(sys.argv) > 3 else "gaussian"
    meshes = sorted(p for p in MESHES.iterdir()
                    if p.suffix.lower() in (".obj", ".off", ".ply", ".stl"))
    for c in evaluation_clouds(meshes, [resolution], [(kind, s) for s in levels],
                               ["poisson", "scanline"]):
        new = noise.estimate_noise(c.noisy)
        old = previous_estimate(c.noisy)
        flag = ("CHANGED" if abs(new - old) > 0.02 * max(old, 1e-9)
                else "changed" if new != old else "")
        truth = c.scale * c.radius / unit_sphere(c.noisy).scale
        print(f"{c.shape:18s} {c.sampling:8s} {c.kind} {c.scale * 100:.2f}% old {old * 100:.3f} "
              f"new {new * 100:.3f} true {truth * 100:.3f} {flag}", flush=True)


if __name__ == "__main__":
    main()
