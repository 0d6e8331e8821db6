"""Does a network trained on its own outputs (``ipfn-fast train --self-pass``) make a
better second pass than the policy's, which was tuned for v0.1?

For each cloud this runs ``WEIGHTS`` (a noise-conditioned network) in these arms, CD x 1e5:

- ``raw1``: the network alone, one pass, told the cloud's noise reading
  (``denoise(model=W, guard=None)``);
- ``raw2``: the network alone, two passes, the second told the residual's reading
  (``niters=2``: what ``--val-passes 2`` scores);
- ``policy``: the whole policy with ``W`` as its ``default`` (``--default-weights``) and
  the policy's own second pass (``OWN_SECOND_PASS = False``): where the repeat test asks
  for one, ``lownoise`` or ``W`` with the policy's projection and caps;
- ``own``: the same with the network's own second pass (``OWN_SECOND_PASS = True``, what
  weights trained with ``--self-pass`` get): where the repeat test asks for one, ``W``
  alone on the first pass's output, told the residual's reading;
- ``pol1``: the policy's first pass only (``AUTO_MAX_PASSES = 1``);
- ``pol1+all``: ``pol1``, then ``W`` alone told the residual's reading on every cloud (no
  repeat test).

Prints one JSON line per cloud and a table of the mean CD per setting and arm.

    python scripts/eval_self_pass.py --weights runs/v29_self_pass/best_weights.safetensors \
        --shapes m60.off,trim-star.obj --resolutions 10000,50000
"""

import argparse
import collections
import json

import ipfn_fast
import numpy as np
from eval_conditioned_passes import clouds, print_table  # this folder: run as a script
from ipfn_fast import pipeline
from ipfn_fast.metrics import chamfer_distance

ARMS = ("raw1", "raw2", "policy", "own", "pol1", "pol1+all")


def policy_with_repeat(points: np.ndarray, passes: int,
                       own: bool = False) -> tuple[np.ndarray, bool]:
    """``denoise(points)`` under the policy with at most ``passes`` passes (the network's own
    second pass with ``own``), and whether its repeat test asked for a second pass (on
    either side of the blend band)."""
    repeated = []
    inner, before, own_before = (pipeline._repeat_test, pipeline.AUTO_MAX_PASSES,
                                 pipeline.OWN_SECOND_PASS)

    def spy(*args, **kwargs):
        out = inner(*args, **kwargs)
        repeated.append(out is not None)
        return out

    pipeline._repeat_test, pipeline.AUTO_MAX_PASSES, pipeline.OWN_SECOND_PASS = spy, passes, own
    try:
        out = np.asarray(ipfn_fast.denoise(points))
    finally:
        pipeline._repeat_test, pipeline.AUTO_MAX_PASSES = inner, before
        pipeline.OWN_SECOND_PASS = own_before
    return out, any(repeated)


def self_pass(points: np.ndarray, model) -> np.ndarray:
    """One pass of the network alone on ``points``, told the residual's reading as the
    policy reads it (:func:`ipfn_fast.pipeline._residual_noise`)."""
    told = pipeline._residual_noise(points, -1)
    return np.asarray(ipfn_fast.denoise(points, model=model, guard=None, noise=told))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", required=True, help="a noise-conditioned weights file")
    ap.add_argument("--shapes", required=True,
                    help="comma-separated files of ../shared/data/meshes")
    ap.add_argument("--resolutions", default="10000,50000")
    ap.add_argument("--noise", default="0.01,0.02,0.025")
    ap.add_argument("--samplings", default="poisson")
    ap.add_argument("--arms", default=",".join(ARMS))
    args = ap.parse_args()
    model = ipfn_fast.load_model(args.weights)
    if not model.config.noise_input:
        ap.error(f"--weights {args.weights} is not a noise-conditioned network")
    arms = args.arms.split(",")
    if unknown := set(arms) - set(ARMS):
        ap.error(f"--arms: unknown {', '.join(sorted(unknown))} (choose from {', '.join(ARMS)})")
    pipeline.DEFAULT_MODEL = args.weights
    sums: dict = collections.defaultdict(lambda: collections.defaultdict(list))
    for c, noisy in clouds(args):
        def cd(points, clean=c.clean):
            return chamfer_distance(points, clean) * 1e5

        cds = {"input": cd(noisy)}
        if "raw1" in arms:
            cds["raw1"] = cd(ipfn_fast.denoise(noisy, model=model, guard=None))
        if "raw2" in arms:
            cds["raw2"] = cd(ipfn_fast.denoise(noisy, model=model, guard=None, niters=2))
        repeat = False
        if "policy" in arms:
            out, repeat = policy_with_repeat(noisy, pipeline.AUTO_MAX_PASSES)
            cds["policy"] = cd(out)
        if "own" in arms:
            out, repeat = policy_with_repeat(noisy, pipeline.AUTO_MAX_PASSES, own=True)
            cds["own"] = cd(out)
        if {"pol1", "pol1+all"} & set(arms):
            first, _ = policy_with_repeat(noisy, 1)
            cds["pol1"] = cd(first)
            if "pol1+all" in arms:
                cds["pol1+all"] = cd(self_pass(first, model))
        setting = f"{c.sampling} {c.resolution // 1000}K {100 * c.scale:g}%"
        for arm, value in cds.items():
            sums[setting][arm].append(value)
        print(json.dumps({"shape": c.shape, "setting": setting, "repeat": repeat,
                          **{k: round(v, 3) for k, v in cds.items()}}), flush=True)
    print_table(sums, [a for a in ARMS if a in arms])

if __name__ == "__main__":
    main()
