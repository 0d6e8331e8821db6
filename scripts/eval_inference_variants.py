"""Inference-time variants of the raw network on a run's validation settings.

    python scripts/eval_inference_variants.py --weights default \
        --settings poisson:0.01,poisson:0.02,scanline:0.015 --seed 7 --rotations 1,2,4

Prints the validation score (mean CD(filtered) / CD(noisy), as ``scripts/val_score.py``:
the same clouds, noise and raw-network ``denoise``) of
  - argmax stitching (the paper's, what ``denoise`` does),
  - a weighted mean over every patch that holds a point, with the Gaussian weights
    ``exp(-d^2 / (s r)^2)`` for several supports s (no extra network work),
  - a rotation ensemble: the mean of ``denoise`` on R randomly rotated copies, rotated back
    (R times the network work; the first copy is not rotated).
A one-off measurement for the model card, not a feature of ``denoise``.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SUPPORTS = (0.25, 1 / 3, 0.5, 1.0)


def weighted_mean_stitch(plan, values: np.ndarray, n_points: int, support: float) -> np.ndarray:
    """``(N, 3)``: each point's Gaussian-weighted mean over the patches that hold it.

    Args:
        plan: the cloud's :class:`ipfn_fast.pipeline.PatchPlan`.
        values: ``(R, P, 3)`` filtered patch members (``filter_patches``).
        support: s in ``exp(-d^2 / (s r)^2)``, r = each patch's radius.
    """
    sq = plan.sq_dists.astype(np.float64)  # float32 exp would underflow for small s
    weights = np.exp(-sq / (support ** 2 * sq.max(axis=1, keepdims=True))).ravel()
    flat = plan.indices.ravel()
    total = np.bincount(flat, weights, minlength=n_points)
    out = np.stack([np.bincount(flat, weights * values[..., c].ravel(), minlength=n_points)
                    for c in range(3)], axis=1)
    return out / total[:, None]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", required=True, help="a shipped name or .safetensors")
    parser.add_argument("--settings", default="poisson:0.01,poisson:0.02,scanline:0.015")
    parser.add_argument("--val", nargs="+", default=[str(ROOT.parent / "shared/data/meshes" / m)
                                                     for m in ("m60.off", "trim-star.obj")])
    parser.add_argument("--cache", default=str(ROOT / "runs/v2/cache"))
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--rotations", default="1,2,4", help="ensemble sizes to score")
    args = parser.parse_args()
    import ipfn_fast
    from ipfn_fast import pipeline
    from ipfn_fast.metrics import chamfer_distance
    from ipfn_fast.noise import add_noise
    from ipfn_fast.train.data import CloudBank
    from ipfn_fast.train.trainer import RNG_VAL, rng_for
    from scipy.spatial.transform import Rotation

    model = ipfn_fast.load_model(args.weights) if Path(args.weights).exists() else args.weights
    network = pipeline.resolve_model(model)
    settings = [(item.split(":")[0], float(item.split(":")[1]))
                for item in args.settings.split(",")]
    banks = {sampling: CloudBank([Path(v) for v in args.val], (10000,), cache_dir=args.cache,
                                 seed=args.seed + 1, samplings=(sampling,))
             for sampling in {s for s, _ in settings}}
    sizes = sorted({int(r) for r in args.rotations.split(",")})
    rotations = Rotation.random(max(sizes), random_state=123).as_matrix()
    rotations[0] = np.eye(3)
    variants = ["argmax"] + [f"mean s={s:.3g}" for s in SUPPORTS] + [f"rotations x{r}"
                                                                      for r in sizes]
    ratios = {v: [] for v in variants}
    cds = {v: {} for v in variants}
    for s_index, (sampling, noise) in enumerate(settings):
        for i, clean in enumerate(banks[sampling].all_clouds()):
            # the clouds and noise of Trainer.validate / scripts/val_score.py
            cloud_seed = int(rng_for(args.seed, RNG_VAL, 1000 * s_index + i).integers(2**31))
            noisy = add_noise(clean, "gaussian", noise, seed=cloud_seed)
            unit, norm = pipeline.normalize(noisy)
            plan = pipeline.plan_patches(unit)
            values = pipeline.filter_patches(network, unit, plan)
            outs = {"argmax": norm.restore(pipeline.stitch_patches(
                plan, pipeline.patch_weights_for(plan), values, len(unit)))}
            for s in SUPPORTS:
                outs[f"mean s={s:.3g}"] = norm.restore(
                    weighted_mean_stitch(plan, values, len(unit), s))
            center = noisy.mean(axis=0)
            copies = [outs["argmax"]] + [
                pipeline.denoise((noisy - center) @ rot.T, model=model, guard=None, niters=1)
                @ rot + center for rot in rotations[1:]]
            for r in sizes:
                outs[f"rotations x{r}"] = np.mean(copies[:r], axis=0)
            base = chamfer_distance(noisy, clean)
            for v in variants:
                cd = chamfer_distance(outs[v], clean)
                ratios[v].append(cd / base)
                cds[v].setdefault(f"{sampling}@{noise:g}", []).append(cd)
    names = list(cds["argmax"])
    print(f"| variant | validation score | CD x 1e-5 ({' / '.join(names)}) |")
    print("|---|---|---|")
    for v in variants:
        per = " / ".join(f"{np.mean(cds[v][n]) * 1e5:.2f}" for n in names)
        print(f"| {v} | {np.mean(ratios[v]):.4f} | {per} |")


if __name__ == "__main__":
    sys.exit(main())
