"""Inference guard experiment: cap each point's displacement at c x the estimated noise.

    python scripts/eval_guard.py     # 6 evaluation meshes, 10K points, ~10 min on 2 cores

The protocol's clouds (ipfn_fast.evaluate.evaluation_clouds), one float32 denoise per cloud
(shipped weights), then ``denoise``'s own cap (pipeline.cap_displacement) at c = 1.5, 2, 3
applied to its displacements; prints the CD of each variant and a table of means (x 1e5),
with the number of shapes that came out worse than their input.
"""

from pathlib import Path

import ipfn_fast
import numpy as np
from ipfn_fast.evaluate import evaluation_clouds, jet_method
from ipfn_fast.geometry import unit_sphere
from ipfn_fast.metrics import chamfer_distance
from ipfn_fast.noise import estimate_noise
from ipfn_fast.pipeline import cap_displacement

SHAPES = ("fertility", "m355", "cycloidal", "chair_model", "ADIS16480", "busted")
CAPS = (1.5, 2.0, 3.0)
NAMES = ["noisy", "jet k=12", "ipfn", *(f"cap {c}" for c in CAPS)]


def main() -> None:
    meshes = sorted(p for p in (Path(__file__).resolve().parents[2] / "shared/data/meshes").iterdir()
                    if p.stem in SHAPES)
    specs = [("gaussian", 0.001), ("gaussian", 0.0025), ("gaussian", 0.01)]
    jet = jet_method(12)
    rows: dict[tuple[str, str], list[float]] = {}
    for c in evaluation_clouds(meshes, [10000], specs, ("poisson", "scanline")):
        out = ipfn_fast.denoise(c.noisy, precision="float32")
        sigma = estimate_noise(c.noisy) * unit_sphere(c.noisy).scale
        variants = {"noisy": c.noisy, "jet k=12": jet(c.noisy), "ipfn": out}
        for cap in CAPS:
            variants[f"cap {cap}"] = cap_displacement(c.noisy, out, cap * sigma)
        key = f"{c.sampling} {c.scale * 100:g}%"
        cds = {name: chamfer_distance(pts, c.clean) for name, pts in variants.items()}
        for name, cd in cds.items():
            rows.setdefault((key, name), []).append(cd)
        print(c.shape, key, {n: round(v * 1e5, 2) for n, v in cds.items()}, flush=True)
    print("\n| setting | " + " | ".join(NAMES) + " |")
    for key in sorted({k for k, _ in rows}):
        noisy = np.array(rows[(key, "noisy")])
        cells = [f"{np.mean(rows[(key, n)]) * 1e5:.2f} ({int((np.array(rows[(key, n)]) > noisy).sum())} worse)"
                 for n in NAMES]
        print(f"| {key} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
