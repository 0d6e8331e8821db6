"""Inference-time variants of the raw network on a run's validation settings.

    python scripts/eval_inference_variants.py --weights default \
        --settings poisson:0.01,poisson:0.02,scanline:0.015 --seed 7 --rotations 2,4

Prints the validation score (mean CD(filtered) / CD(noisy), as ``scripts/val_score.py``:
the same clouds, noise and raw-network ``denoise``) of
  - argmax stitching (the paper's, what ``denoise`` does),
  - a weighted mean over every patch that holds a point, with the Gaussian weights
    ``exp(-d^2 / (s r)^2)`` for several supports s (no extra network work),
  - a rotation ensemble: the mean of ``denoise`` on R randomly rotated copies, rotated back
    (R times the network work; the first copy is the unrotated argmax).
A one-off measurement for the model card, not a feature of ``denoise``.
"""

import argparse
import sys

import numpy as np
from val_score import add_validation_args, validation_setup  # this folder: run as a script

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
    add_validation_args(parser, "poisson:0.01,poisson:0.02,scanline:0.015", 7)
    parser.add_argument("--rotations", default="2,4",
                        help="ensemble sizes to score (>= 2; one copy is the argmax row)")
    args = parser.parse_args()
    try:
        sizes = sorted({int(r) for r in args.rotations.split(",")})
    except ValueError:
        parser.error(f"--rotations: expected integers >= 2, got {args.rotations!r}")
    if sizes[0] < 2:
        parser.error(f"--rotations: expected integers >= 2, got {args.rotations!r}")
    from ipfn_fast import pipeline
    from ipfn_fast.metrics import chamfer_distance
    from ipfn_fast.train.trainer import validation_clouds
    from scipy.spatial.transform import Rotation

    model, settings, banks = validation_setup(args)
    network = pipeline.resolve_model(model)
    # copy 0 is the unrotated argmax; the rotations are the rest of a seeded draw of R
    rotations = Rotation.random(max(sizes), random_state=123).as_matrix()[1:]
    variants = ["argmax", *(f"mean s={s:.3g}" for s in SUPPORTS),
                *(f"rotations x{r}" for r in sizes)]
    ratios = {v: [] for v in variants}
    cds = {v: {} for v in variants}
    for name, clean, noisy in validation_clouds(banks, settings, args.seed):
        # denoise's first pass with its parts kept: the argmax is what denoise returns
        unit, norm = pipeline.normalize(noisy)
        plan = pipeline.plan_patches(unit)
        values = pipeline.filter_patches(network, unit, plan)
        outs = {"argmax": norm.restore(pipeline.stitch_patches(
            plan, pipeline.patch_weights_for(plan), values, len(unit)))}
        for s in SUPPORTS:
            outs[f"mean s={s:.3g}"] = norm.restore(weighted_mean_stitch(plan, values, len(unit), s))
        center = noisy.mean(axis=0)
        copies = [outs["argmax"]] + [
            pipeline.denoise((noisy - center) @ rot.T, model=model, guard=None, niters=1)
            @ rot + center for rot in rotations]
        for r in sizes:
            outs[f"rotations x{r}"] = np.mean(copies[:r], axis=0)
        base = chamfer_distance(noisy, clean)
        for v in variants:
            cd = chamfer_distance(outs[v], clean)
            ratios[v].append(cd / base)
            cds[v].setdefault(name, []).append(cd)
    names = list(cds["argmax"])
    print(f"| variant | validation score | CD x 1e-5 ({' / '.join(names)}) |")
    print("|---|---|---|")
    for v in variants:
        per = " / ".join(f"{np.mean(cds[v][n]) * 1e5:.2f}" for n in names)
        print(f"| {v} | {np.mean(ratios[v]):.4f} | {per} |")


if __name__ == "__main__":
    sys.exit(main())
