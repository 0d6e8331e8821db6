"""Quality against time of denoise's speed options on the development split.

    python scripts/eval_tradeoffs.py --resolutions 10000 --noise 0.01,0.02
    python scripts/eval_tradeoffs.py --options "seed_k=6;seed_k=3;seed_k=2" --resolutions 50000

Every option set is one method of ``ipfn_fast.evaluate.evaluate`` (same clouds for all,
seeded by shape, resolution and noise), so rows compare like for like: CD / P2M x 1e5 (mean
over the 6 held-out meshes) and seconds per shape. The default option sets are the
precisions and the patch oversampling factors ``seed_k`` (the paper's 6 and fewer).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ipfn_fast.evaluate import evaluate, ipfn_method, noisy_method

EVAL_SHAPES = ("fertility", "m355", "cycloidal", "chair_model", "ADIS16480", "busted")
DEFAULT_OPTIONS = ("precision=float32;precision=bfloat16;seed_k=4;seed_k=3;seed_k=2")


def _parse(options: str) -> dict[str, dict]:
    """``"a=1,b=x;c=2"`` -> ``{"ipfn a=1,b=x": {"a": 1, "b": "x"}, "ipfn c=2": {...}}``."""
    methods = {}
    for group in filter(None, (g.strip() for g in options.split(";"))):
        kwargs = {}
        for item in group.split(","):
            key, _, value = item.partition("=")
            try:
                kwargs[key.strip()] = float(value) if "." in value else int(value)
            except ValueError:
                kwargs[key.strip()] = value.strip()
        methods[f"ipfn {group}"] = kwargs
    return methods


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", default=str(Path(__file__).resolve().parents[2] / "shared/data/meshes"))
    parser.add_argument("--resolutions", default="10000")
    parser.add_argument("--noise", default="0.01,0.02,0.025")
    parser.add_argument("--options", default=DEFAULT_OPTIONS,
                        help="';'-separated option sets of ipfn_fast.denoise, e.g. 'seed_k=3'")
    parser.add_argument("--weights", default=None)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    meshes = sorted(p for p in Path(args.meshes).iterdir() if p.stem in EVAL_SHAPES)
    methods = {"noisy": noisy_method()}
    for name, kwargs in _parse(args.options).items():
        methods[name] = ipfn_method(args.weights, **kwargs)
    results = evaluate(meshes, [int(r) for r in args.resolutions.split(",")],
                       [f"gaussian:{n}" for n in args.noise.split(",")], methods,
                       out_dir=args.out, log=lambda line: print(line, flush=True))
    print(results.table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
