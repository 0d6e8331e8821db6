"""Inference guard experiment: cap each point's displacement at c x the estimated noise.

    python scripts/eval_guard.py     # 6 evaluation meshes, 10K points, ~10 min on 2 cores

One float32 denoise per cloud (shipped weights), then the cap at c = 1.5, 2, 3 applied to
its displacements; prints the CD of each variant and a table of means (x 1e5)."""
from pathlib import Path

import ipfn_fast
import numpy as np
from ipfn_fast.evaluate import _stable_seed, jet_method
from ipfn_fast.geometry import unit_sphere
from ipfn_fast.metrics import chamfer_distance
from ipfn_fast.noise import add_noise, estimate_noise
from ipfn_fast.sampling import load_mesh, sample_surface

shapes = ("fertility", "m355", "cycloidal", "chair_model", "ADIS16480", "busted")
meshes = sorted(p for p in Path("../shared/data/meshes").iterdir() if p.stem in shapes)
caps = (1.5, 2.0, 3.0)
rows = {}
jet = jet_method(12)
for mesh in meshes:
    v, f = load_mesh(mesh)
    for sampling in ("poisson", "scanline"):
        parts = (0, mesh.stem, 10000) if sampling == "poisson" else (0, mesh.stem, 10000, sampling)
        clean = sample_surface(v, f, 10000, sampling, seed=_stable_seed(*parts))
        for noise in (0.001, 0.0025, 0.01):
            noisy = add_noise(clean, "gaussian", noise, seed=_stable_seed(*parts, "gaussian", repr(noise)))
            out = ipfn_fast.denoise(noisy, precision="float32")
            sigma = estimate_noise(noisy) * unit_sphere(noisy).scale
            d = out - noisy
            mag = np.linalg.norm(d, axis=1, keepdims=True)
            variants = {"noisy": noisy, "jet k=12": jet(noisy), "ipfn": out}
            for c in caps:
                variants[f"cap {c}"] = noisy + d * np.minimum(1.0, c * sigma / np.maximum(mag, 1e-300))
            key = f"{sampling} {noise*100:g}%"
            for name, pts in variants.items():
                rows.setdefault((key, name), []).append(chamfer_distance(pts, clean))
            print(mesh.stem, key, {n: round(chamfer_distance(p, clean) * 1e5, 2) for n, p in variants.items()}, f"est {estimate_noise(noisy)*100:.3f}%", flush=True)
print("\n| setting | " + " | ".join(["noisy", "jet k=12", "ipfn"] + [f"cap {c}" for c in caps]) + " |")
keys = sorted({k for k, _ in rows})
for key in keys:
    names = ["noisy", "jet k=12", "ipfn"] + [f"cap {c}" for c in caps]
    noisy = np.array(rows[(key, "noisy")])
    cells = [f"{np.mean(rows[(key, n)])*1e5:.2f} ({int((np.array(rows[(key, n)]) > noisy).sum())} worse)" for n in names]
    print(f"| {key} | " + " | ".join(cells) + " |")
