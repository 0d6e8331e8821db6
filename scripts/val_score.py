"""The training validation score of any weights, on a run's validation settings.

    python scripts/val_score.py --weights lownoise --settings poisson:0.005,scanline:0.0025

Exactly what ``Trainer.validate`` computes (the same validation clouds, noise seeds and
raw-network ``denoise``), so a run's log can be read against the weights it started from.
"""

import argparse
import sys
from pathlib import Path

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
    from ipfn_fast.train.data import CloudBank
    from ipfn_fast.train.trainer import validation_score

    model = ipfn_fast.load_model(args.weights) if Path(args.weights).exists() else args.weights
    settings = [(item.split(":")[0], float(item.split(":")[1]))
                for item in args.settings.split(",")]
    banks = {sampling: CloudBank([Path(v) for v in args.val], (10000,), cache_dir=args.cache,
                                 seed=args.seed + 1, samplings=(sampling,))
             for sampling in {s for s, _ in settings}}
    score, per_setting = validation_score(model, banks, settings, args.seed)
    for name, cd in per_setting.items():
        print(f"{name}: mean CD {cd:.4g}")
    print(f"validation score {score:.4f}")


if __name__ == "__main__":
    sys.exit(main())
