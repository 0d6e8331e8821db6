"""The coherence step of ``guard="auto"`` (``pipeline.coherence_revert``): time and memory
against the policy's other per-point step, the normal projection, in the same run.

Usage: python benches/bench_coherence.py [--sizes 50000,1000000] [--repeats 3]

Cloud: N points on a unit sphere with 0.1 % Gaussian noise as ``before`` and a smoothed copy
as ``after`` (float64). Both steps take one kNN of every point (k = 16) and a little
per-point algebra; the projection runs wholly in the Rust core, the coherence step is a
Rust kNN plus chunked numpy gathers. Each size runs in a child process, so that its peak
RSS (``ru_maxrss`` of that child, minus the child's RSS with the inputs built) is its own.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = """
import json, resource, sys
import numpy as np
sys.path.insert(0, {benches!r})
from _paths import median_time
from ipfn_fast.pipeline import coherence_revert, project_on_normals
n, repeats = {n}, {repeats}
rng = np.random.default_rng(0)
before = rng.normal(size=(n, 3)); before /= np.linalg.norm(before, axis=1, keepdims=True)
after = before * 1.0005
before = before + rng.normal(0, 0.001, before.shape)
b32, a32 = before.astype(np.float32), after.astype(np.float32)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t_proj = median_time(lambda: project_on_normals(b32, a32), repeats, warmup=1)
mid = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t_coh = median_time(lambda: coherence_revert(before, after), repeats, warmup=1)
top = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(dict(n=n, proj=t_proj, coh=t_coh, proj_mb=mid - base, coh_mb=top - mid)))
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="50000,1000000")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    try:
        sizes = [int(float(s)) for s in args.sizes.split(",")]
    except ValueError:
        parser.error(f"--sizes: comma-separated point counts; got {args.sizes!r}")
    if args.repeats < 1 or min(sizes) < 100:
        parser.error("--repeats must be >= 1 and every size >= 100")
    benches = str(__import__("pathlib").Path(__file__).resolve().parent)
    print("| points | projection s | coherence step s | ratio | projection +MB | coherence +MB |")
    print("|---|---|---|---|---|---|")
    for n in sizes:
        code = CHILD.format(benches=benches, n=n, repeats=args.repeats)
        out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                             text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"| {n:,} | {r['proj']:.3f} | {r['coh']:.3f} | {r['coh'] / r['proj']:.2f}x | "
              f"{r['proj_mb']:.0f} | {r['coh_mb']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
