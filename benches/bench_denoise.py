"""End-to-end ``denoise`` throughput on the CPU: float32 against bfloat16, side by side.

    python benches/bench_denoise.py                     # 50K points, 2 rounds, ~3 minutes
    python benches/bench_denoise.py --points 10000 --rounds 3

A noisy (1 %) Poisson-disk sample of a procedural torus (no data files needed), the shipped
weights, default settings; the precisions alternate round by round so that a shared
machine's load hits both alike. Prints seconds and points/s (medians) per precision.
"""

from __future__ import annotations

import argparse
import statistics
import time

import ipfn_fast
import numpy as np
import trimesh
from ipfn_fast.noise import add_noise
from ipfn_fast.sampling import poisson_disk_sample


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=50000)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    mesh = trimesh.creation.torus(1.0, 0.35, major_sections=96, minor_sections=48)
    clean = poisson_disk_sample(np.asarray(mesh.vertices), np.asarray(mesh.faces), args.points)
    noisy = add_noise(clean, "gaussian", 0.01, seed=1)
    ipfn_fast.denoise(noisy[:3000])  # warm-up: weights, thread pools, kernels
    times: dict[str, list[float]] = {"float32": [], "bfloat16": []}
    for _ in range(args.rounds):
        for precision, runs in times.items():
            start = time.perf_counter()
            ipfn_fast.denoise(noisy, precision=precision)
            runs.append(time.perf_counter() - start)
    print(f"\n| precision | {args.points // 1000}K points, s (median) | points/s |")
    print("|---|---|---|")
    for precision, runs in times.items():
        sec = statistics.median(runs)
        print(f"| {precision} | {sec:.1f} | {args.points / sec:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
