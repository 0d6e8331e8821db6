"""Candidate blend bands around the low-noise threshold (``pipeline.AUTO_BLEND_BAND``), judged
on the same clouds: the switch (an empty band), each candidate band, each side alone and the
better side with hindsight.

    python scripts/eval_blend_band.py --shapes all > docs/results/blend_band_v019_10k.log
    python scripts/eval_blend_band.py --resolution 50000 --noise 0.0075,0.01 --shapes all

The protocol's clouds (``ipfn_fast.evaluate.evaluation_clouds``) of ``--shapes`` (a comma
list of stems, ``train`` or ``all``, as in ``scripts/eval_guard.py``), ``--resolution``
points, ``--samplings``, Gaussian noise of each ``--noise``. Each cloud's noise is estimated
once as ``denoise`` does; "low" is ``denoise`` with ``pipeline.blend_share`` held at 0 (the
policy's low-noise side: ``lownoise`` weights, the kurtosis share and the quadric half,
whatever the level reads), "high" held at 1 (``default``), both with the cloud's own
estimate. A band's output is ``(1 - s) low + s high`` with ``s`` the band's share at that
estimate (``pipeline.blend_share``), so every band is scored on the same two outputs. The
sides are only run where some band needs them (a cloud read outside every band takes the
switch's side alone). Per cloud: the estimate (% of the network's radius) and the CDs
(x 1e5) of the input, low, high and each band; then per noise level and sampling the mean
CD and, in brackets, the clouds worse than their input, for the training meshes and the 6
evaluation meshes apart.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_guard import SHAPES, noise_levels, select_meshes

BANDS = "0.6:0.9,0.55:1.0,0.65:0.85,0.5:1.1,0.6:1.0"


def parse_bands(text: str) -> list[tuple[float, float]]:
    """``LOW:HIGH,...`` in % of the radius as fractions, each around the threshold."""
    from ipfn_fast.pipeline import AUTO_LOW_NOISE_BELOW

    bands = []
    for item in (i.strip() for i in text.split(",") if i.strip()):
        low, sep, high = item.partition(":")
        try:
            band = (float(low) / 100, float(high) / 100)
        except ValueError:
            band = None
        if not sep or band is None or not band[0] <= AUTO_LOW_NOISE_BELOW <= band[1]:
            raise SystemExit(f"error: --bands: expected LOW:HIGH in % around "
                             f"{AUTO_LOW_NOISE_BELOW * 100:g}, got {item!r}")
        bands.append(band)
    return bands


def share_in(band: tuple[float, float], relative: float) -> float:
    """``pipeline.blend_share`` with ``AUTO_BLEND_BAND = band``."""
    from ipfn_fast import pipeline

    saved = pipeline.AUTO_BLEND_BAND
    pipeline.AUTO_BLEND_BAND = band
    try:
        return pipeline.blend_share(relative)
    finally:
        pipeline.AUTO_BLEND_BAND = saved


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", default="all", help="comma list of stems, train or all")
    parser.add_argument("--noise", default="0.005,0.0075,0.01,0.0125",
                        help="comma list of noise stds (fractions of the radius)")
    parser.add_argument("--samplings", default="poisson,scanline")
    parser.add_argument("--resolution", type=int, default=10000)
    parser.add_argument("--bands", default=BANDS, help="LOW:HIGH,... in % of the radius")
    parser.add_argument("--meshes", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared/data/meshes")
    args = parser.parse_args()
    levels = noise_levels(parser, args.noise)
    if args.resolution < 100:
        parser.error(f"--resolution must be at least 100 points; got {args.resolution}")
    bands = parse_bands(args.bands)
    from ipfn_fast.sampling import SAMPLINGS

    samplings = [s.strip() for s in args.samplings.split(",") if s.strip()]
    if not samplings or set(samplings) - set(SAMPLINGS):
        parser.error(f"--samplings must name some of {', '.join(SAMPLINGS)}; got {args.samplings!r}")

    import ipfn_fast
    from ipfn_fast import pipeline
    from ipfn_fast.evaluate import evaluation_clouds
    from ipfn_fast.geometry import network_normalization, unit_sphere
    from ipfn_fast.metrics import chamfer_distance
    from ipfn_fast.noise import estimate_noise

    threshold = pipeline.AUTO_LOW_NOISE_BELOW
    reach = (min(b[0] for b in bands), max(b[1] for b in bands))
    blend_share = pipeline.blend_share

    def side(noisy: np.ndarray, sigma: float, share: float) -> np.ndarray:
        pipeline.blend_share = lambda _relative: share
        try:
            return ipfn_fast.denoise(noisy, noise=sigma)
        finally:
            pipeline.blend_share = blend_share

    names = ["noisy", "low", "high", "switch"] + [f"{b[0] * 100:g}-{b[1] * 100:g}" for b in bands]
    print("shape sampling noise | read % | CD x 1e5: " + " ".join(names), flush=True)
    rows: dict[tuple[str, float, str], list[list[float]]] = {}
    for c in evaluation_clouds(select_meshes(args.meshes, args.shapes), [args.resolution],
                               [("gaussian", x) for x in levels], samplings):
        sigma = estimate_noise(c.noisy) * unit_sphere(c.noisy).scale
        relative = sigma / network_normalization(c.noisy).scale
        both = reach[0] < relative < reach[1]
        low = side(c.noisy, sigma, 0.0) if both or relative < threshold else None
        high = side(c.noisy, sigma, 1.0) if both or relative >= threshold else None
        switch = low if relative < threshold else high
        outputs = [c.noisy, low if low is not None else switch,
                   high if high is not None else switch, switch]
        for band in bands:  # (outside every band s is the switch's side: 0 or 1)
            s = share_in(band, relative)
            outputs.append((1.0 - s) * outputs[1] + s * outputs[2])
        cds = [chamfer_distance(x, c.clean) * 1e5 for x in outputs]
        split = "eval" if c.shape in SHAPES else "train"
        rows.setdefault((split, c.scale, c.sampling), []).append(cds)
        print(f"{c.shape} {c.sampling} {c.scale * 100:g}% | {relative * 100:.3f} | "
              + " ".join(f"{x:.3f}" for x in cds), flush=True)

    print("\nMean CD x 1e5 (clouds worse than their input); best = the better side with hindsight")
    print("| meshes | noise | sampling | clouds | " + " | ".join(names[1:]) + " | best |")
    print("|---" * (len(names) + 4) + "|")
    for (split, level, sampling), values in sorted(rows.items()):
        t = np.array(values)
        cells = [f"{t[:, i].mean():.3f} ({int((t[:, i] > t[:, 0]).sum())})"
                 for i in range(1, len(names))]
        best = np.minimum(t[:, 1], t[:, 2]).mean()
        print(f"| {split} | {level * 100:g} % | {sampling} | {len(t)} | {' | '.join(cells)} "
              f"| {best:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
