"""The policy's quadric half at a resolution: v0.4's ``denoise`` against the same policy
without it (``QUADRIC_SHARE`` 0) and CGAL's jet (k = 12, 24), low-noise Poisson-disk and
scan-line clouds of the given meshes (training or validation meshes: the constants were
chosen on them). Mean CD x 1e5 (clouds worse than their input).

    python scripts/eval_quadric_half.py --meshes fixed_top.ply,rabbit.obj,m60.off,trim-star.obj \\
        --resolution 30000
"""

import argparse
from pathlib import Path

import ipfn_fast
import numpy as np
from ipfn_fast import pipeline
from ipfn_fast.evaluate import evaluation_clouds, jet_method
from ipfn_fast.metrics import chamfer_distance

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", required=True, help="comma list of file names")
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared/data/meshes")
    parser.add_argument("--noise", default="0.001,0.0025,0.005")
    parser.add_argument("--resolution", type=int, default=30000)
    args = parser.parse_args()
    meshes = [args.data / m for m in args.meshes.split(",")]
    specs = [("gaussian", float(s)) for s in args.noise.split(",")]
    jets = {k: jet_method(k) for k in (12, 24)}
    shares = (pipeline.QUADRIC_SHARE, pipeline.QUADRIC_SHARE_CLEANEST)
    rows: dict[tuple, list[tuple[float, float]]] = {}
    for c in evaluation_clouds(meshes, [args.resolution], specs, ["poisson", "scanline"]):
        cd_in = chamfer_distance(c.noisy, c.clean)
        values = {"noisy": cd_in}
        for k, jet in jets.items():
            values[f"jet k={k}"] = chamfer_distance(jet(c.noisy), c.clean)
        try:
            pipeline.QUADRIC_SHARE = pipeline.QUADRIC_SHARE_CLEANEST = 0.0
            values["no quadric half"] = chamfer_distance(ipfn_fast.denoise(c.noisy), c.clean)
        finally:
            pipeline.QUADRIC_SHARE, pipeline.QUADRIC_SHARE_CLEANEST = shares
        values["v0.4"] = chamfer_distance(ipfn_fast.denoise(c.noisy), c.clean)
        for name, value in values.items():
            rows.setdefault((c.sampling, c.scale, name), []).append((value, cd_in))
        print(c.shape, c.sampling, c.scale, {n: round(v * 1e5, 3) for n, v in values.items()},
              flush=True)
    names = list(values)
    print(f"\n{args.resolution} points, mean CD x 1e5 (clouds worse than their input)\n")
    print("| setting | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for sampling, scale in sorted({(s, n) for s, n, _ in rows}):
        cells = []
        for name in names:
            pairs = np.array(rows[(sampling, scale, name)])
            cells.append(f"{pairs[:, 0].mean() * 1e5:.3f} ({int((pairs[:, 0] > pairs[:, 1]).sum())})")
        print(f"| {sampling} {scale * 100:g}% | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
