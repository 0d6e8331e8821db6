"""What should a noise-conditioned ``default`` be told on the policy's second pass?

``niters="auto"`` runs the whole policy again on its own output where the output's residual
noise still reads 0.4-1.6 % (``pipeline._repeat_test``). A plain network finds the noise
left in each patch itself; a conditioned one (``ModelConfig.noise_input``) is told it, and
today it is told the reading that decides the repeat: ``estimate_noise`` without the
structure tests, which on a smoothed output also reads edges and facets as noise.

For each cloud this runs ``denoise`` with ``WEIGHTS`` in place of the shipped ``default``
(as ``ipfn-fast eval --default-weights`` does) once per arm, the arms differing only in the
noise the conditioned network is told on its second pass (the decision to repeat, the
caps and the choice of weights stay today's):

- ``one``: no second pass (``AUTO_MAX_PASSES = 1``);
- ``auto``: today's, the residual reading r;
- ``rF``: F times r (e.g. ``r0.5``);
- ``full``: the output's ``estimate_noise`` with every structure test.

The arm's noise replaces the second conditioned call's within one ``denoise``: for a cloud
that reads inside the blend band (0.6-0.9 %), whose low side runs the plain ``lownoise``,
that is the high side's second pass unless the low side's second pass takes the conditioned
weights. Prints one JSON line per cloud (CD x 1e5 of the input and of every arm) and, at the end, the
mean CD per arm and setting. Clouds without a second pass are run once (every arm equals it).

    python scripts/eval_conditioned_passes.py --weights runs/v26_noise_scratch27/best_weights.safetensors \
        --shapes m60.off,trim-star.obj --resolutions 10000,50000 --noise 0.01,0.015,0.02,0.025
"""

import argparse
import collections
import json
from pathlib import Path

import ipfn_fast
import numpy as np
from ipfn_fast import pipeline
from ipfn_fast.evaluate import evaluation_clouds
from ipfn_fast.geometry import unit_sphere
from ipfn_fast.metrics import chamfer_distance
from ipfn_fast.noise import estimate_noise

MESHES = Path(__file__).resolve().parents[2] / "shared/data/meshes"


class SecondTold:
    """Wraps ``pipeline._denoise_unit``: counts the conditioned network's calls within one
    ``denoise`` and, on the second, replaces the noise it is told (unit coordinates of the
    pass) by the arm's."""

    def __init__(self, arm: str):
        self.arm, self.calls, self.inner = arm, 0, pipeline._denoise_unit

    def __call__(self, network, unit, **kwargs):
        noise = kwargs.get("noise")
        if noise is not None:
            self.calls += 1
            if self.calls == 2 and self.arm == "full":
                kwargs["noise"] = float(estimate_noise(unit) * unit_sphere(unit).scale)
            elif self.calls == 2 and self.arm.startswith("r"):
                kwargs["noise"] = float(self.arm[1:]) * noise
        return self.inner(network, unit, **kwargs)


def run_arm(points: np.ndarray, arm: str) -> tuple[np.ndarray, int]:
    """``denoise(points)`` under the policy in arm ``arm``; returns the output and the
    number of conditioned network calls."""
    wrapper = SecondTold(arm)
    passes = pipeline.AUTO_MAX_PASSES
    pipeline._denoise_unit = wrapper
    if arm == "one":
        pipeline.AUTO_MAX_PASSES = 1
    try:
        out = np.asarray(ipfn_fast.denoise(points))
    finally:
        pipeline._denoise_unit, pipeline.AUTO_MAX_PASSES = wrapper.inner, passes
    return out, wrapper.calls


def clouds(args: argparse.Namespace):
    """The clouds of ``--shapes``, ``--resolutions``, ``--noise`` (Gaussian) and
    ``--samplings`` (:func:`ipfn_fast.evaluate.evaluation_clouds`): ``(cloud, noisy as
    float64)`` pairs. Also used by ``scripts/eval_self_pass.py``."""
    specs = [("gaussian", float(s)) for s in args.noise.split(",")]
    for c in evaluation_clouds([MESHES / s for s in args.shapes.split(",")],
                               [int(r) for r in args.resolutions.split(",")], specs,
                               args.samplings.split(",")):
        yield c, np.asarray(c.noisy, np.float64)


def print_table(sums: dict, arms: list[str]) -> None:
    """The mean CD per setting (rows) and arm (columns, after the input's), and the mean
    ratio to the input over the settings. ``sums``: ``{setting: {arm: [CD, ...]}}``."""
    print("| setting | input | " + " | ".join(arms) + " |")
    print("|---|---|" + "---|" * len(arms))
    for setting, by_arm in sums.items():
        cells = [f"{np.mean(by_arm[a]):.2f}" for a in ["input", *arms]]
        print(f"| {setting} | " + " | ".join(cells) + " |")
    total = {a: np.mean([np.mean(s[a]) / np.mean(s["input"]) for s in sums.values()])
             for a in arms}
    print("mean ratio to input over settings: "
          + ", ".join(f"{a} {v:.4f}" for a, v in total.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", required=True, help="a noise-conditioned weights file")
    ap.add_argument("--shapes", required=True, help="comma-separated files of ../shared/data/meshes")
    ap.add_argument("--resolutions", default="10000,50000")
    ap.add_argument("--noise", default="0.01,0.015,0.02,0.025")
    ap.add_argument("--samplings", default="poisson,scanline")
    ap.add_argument("--arms", default="one,auto,r0.5,r0.7,full")
    args = ap.parse_args()
    if not ipfn_fast.load_model(args.weights).config.noise_input:
        ap.error(f"--weights {args.weights} is not a noise-conditioned network")
    arms = args.arms.split(",")
    pipeline.DEFAULT_MODEL = args.weights
    sums: dict = collections.defaultdict(lambda: collections.defaultdict(list))
    for c, noisy in clouds(args):
        cds = {"input": chamfer_distance(noisy, c.clean) * 1e5}
        out, calls = run_arm(noisy, "auto")
        cds["auto"] = chamfer_distance(out, c.clean) * 1e5
        for arm in arms:
            if arm != "auto":
                cds[arm] = (cds["auto"] if calls < 2 else
                            chamfer_distance(run_arm(noisy, arm)[0], c.clean) * 1e5)
        setting = f"{c.sampling} {c.resolution // 1000}K {100 * c.scale:g}%"
        for arm, cd in cds.items():
            sums[setting][arm].append(cd)
        print(json.dumps({"shape": c.shape, "setting": setting, "second_pass": calls >= 2,
                          **{k: round(v, 3) for k, v in cds.items()}}), flush=True)
    print_table(sums, arms)


if __name__ == "__main__":
    main()
