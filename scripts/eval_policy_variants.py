"""Variants of the default policy's constants side by side, per cloud, on development meshes.

    python scripts/eval_policy_variants.py --shapes box,round,m60 --noise 0.001,0.0025 \\
        --variant v06: --variant wide:STRUCTURE_KURTOSIS_FREEZE=2.0,STRUCTURE_KURTOSIS_FULL=2.6

Each ``--variant NAME:CONST=VALUE,...`` is ``denoise`` with its defaults after setting those
``ipfn_fast.pipeline`` constants (restored after each cloud); ``NAME:`` alone is the policy as
shipped. The protocol's clouds (``ipfn_fast.evaluate.evaluation_clouds``) at 10K points;
prints, per cloud, the CD against the input's (below 1 = better; at noise 0 the mean move in %
of the radius), then per setting the geometric mean ratio and the clouds worse than their
input. The meshes named must not be evaluation meshes when constants are being chosen.
"""

import argparse
import ast
from pathlib import Path

import ipfn_fast
import numpy as np
from ipfn_fast import pipeline
from ipfn_fast.evaluate import evaluation_clouds
from ipfn_fast.metrics import chamfer_distance


def _variant(text: str) -> tuple[str, dict]:
    name, _, settings = text.partition(":")
    values = {}
    for item in filter(None, (s.strip() for s in settings.split(","))):
        key, _, value = item.partition("=")
        if not hasattr(pipeline, key):
            raise argparse.ArgumentTypeError(f"ipfn_fast.pipeline has no constant {key!r}")
        values[key] = ast.literal_eval(value)
    return name, values


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared/data/meshes")
    parser.add_argument("--shapes", required=True, help="comma list of mesh names (file stems)")
    parser.add_argument("--noise", default="0,0.001,0.0025,0.005,0.01")
    parser.add_argument("--samplings", default="poisson,scanline")
    parser.add_argument("--resolution", type=int, default=10000)
    parser.add_argument("--variant", type=_variant, action="append", required=True)
    args = parser.parse_args()
    wanted = {s.strip() for s in args.shapes.split(",") if s.strip()}
    meshes = [p for p in sorted(args.meshes.iterdir()) if p.stem in wanted]
    missing = wanted - {p.stem for p in meshes}
    if missing:
        parser.error(f"--shapes: no mesh named {', '.join(sorted(missing))} in {args.meshes}")
    specs = [("gaussian", float(s)) for s in args.noise.split(",")]
    rows: dict[tuple[str, float, str], list[float]] = {}
    for c in evaluation_clouds(meshes, [args.resolution], specs, args.samplings.split(",")):
        input_cd = chamfer_distance(c.noisy, c.clean)
        scores = {}
        for name, values in args.variant:
            saved = {key: getattr(pipeline, key) for key in values}
            try:
                for key, value in values.items():
                    setattr(pipeline, key, value)
                out = ipfn_fast.denoise(c.noisy)
            finally:
                for key, value in saved.items():
                    setattr(pipeline, key, value)
            scores[name] = (100 * np.linalg.norm(out - c.noisy, axis=1).mean() / c.radius
                            if c.scale == 0 else chamfer_distance(out, c.clean) / input_cd)
            rows.setdefault((c.sampling, c.scale, name), []).append(scores[name])
        print(c.shape, c.sampling, c.scale, {n: round(float(v), 3) for n, v in scores.items()},
              flush=True)
    print("\nper setting: geometric mean of CD / input CD (clouds worse than their input); "
          "noise 0: mean move, % of radius")
    for sampling, scale in sorted({k[:2] for k in rows}):
        cells = []
        for name, _ in args.variant:
            v = np.array(rows[(sampling, scale, name)])
            cells.append(f"{name} {v.mean():.3f}" if scale == 0 else
                         f"{name} {np.exp(np.log(v).mean()):.3f} ({int((v > 1).sum())})")
        print(f"{sampling} {scale * 100:g}%: " + ", ".join(cells))


if __name__ == "__main__":
    main()
