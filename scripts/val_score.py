"""The training validation score of any weights, on a run's validation settings.

    python scripts/val_score.py --weights lownoise --settings poisson:0.005,scanline:0.0025

Exactly what ``Trainer.validate`` computes (the same validation clouds, noise seeds and
raw-network ``denoise``), so a run's log can be read against the weights it started from.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", required=True, help="a shipped name or .safetensors")
    parser.add_argument("--settings", default="poisson:0.015,scanline:0.0025")
    parser.add_argument("--val", nargs="+", default=[str(ROOT.parent / "shared/data/meshes" / m)
                                                     for m in ("m60.off", "trim-star.obj")])
    parser.add_argument("--cache", default=str(ROOT / "runs/v2/cache"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    import ipfn_fast
    from ipfn_fast.metrics import chamfer_distance
    from ipfn_fast.noise import add_noise
    from ipfn_fast.train.data import RNG_VAL, CloudBank, rng_for

    model = ipfn_fast.load_model(args.weights) if Path(args.weights).exists() else args.weights
    ratios = []
    for s_index, item in enumerate(args.settings.split(",")):
        sampling, noise = item.split(":")
        bank = CloudBank([Path(v) for v in args.val], (10000,), cache_dir=args.cache,
                         seed=args.seed + 1, samplings=(sampling,))
        cds = []
        for i, clean in enumerate(bank.all_clouds()):
            seed = int(rng_for(args.seed, RNG_VAL, 1000 * s_index + i).integers(2**31))
            noisy = add_noise(clean, "gaussian", float(noise), seed=seed)
            filtered = ipfn_fast.denoise(noisy, model, guard=None)
            cd = chamfer_distance(filtered, clean)
            ratios.append(cd / chamfer_distance(noisy, clean))
            cds.append(cd)
        print(f"{sampling}@{noise}: mean CD {np.mean(cds):.4g}", flush=True)
    print(f"validation score {np.mean(ratios):.4f}")


if __name__ == "__main__":
    sys.exit(main())
