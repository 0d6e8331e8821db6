"""Which noise reading should decide the second pass of ``niters="auto"``?

For each cloud: the policy's first pass (``niters=1``), three readings of its output's
residual noise (% of the network's scale, as the repeat test compares them):

- ``v03``: ``estimate_noise(structure_tests=False)``, what ``denoise`` reads today;
- ``sheet``: the same with only the thin-wall test (the residuals' kurtosis, the two-sheet
  share ``noise._sheet_factor``), the other structure tests left out;
- ``full``: every structure test (``estimate_noise``'s default);

then, where today's rule takes a second pass (``pipeline._repeat_test``, the test ``denoise``
runs), that pass (exactly as ``denoise`` runs it;
checked bit-identical against ``denoise(niters="auto")`` on the first such cloud) and the
``v03`` reading of its output (``after``). Prints one
line per cloud with the CDs (x 1e5) of the input, one pass and ``auto``, so that any rule
on the readings can be scored from the log without running the network again.

    python scripts/eval_repeat_test.py --shapes m60.off,trim-star.obj --resolutions 10000,50000 \
        --noise 0.01,0.015,0.02,0.025 > docs/results/repeat_test_validation_v012.log
    python scripts/eval_repeat_test.py --shapes box.STL,1002_tray_bottom.STL,octagonal_pocket.stl \
        --resolutions 10000,50000 --noise 0.005,0.01,0.02 > docs/results/repeat_test_cad_v012.log

(The validation log was printed before ``after`` was added: it has no ``after`` field.)
``--summarize LOG ...`` prints the table of the clouds that took a second pass.
"""

import argparse
import functools
import json
from pathlib import Path

import ipfn_fast
import numpy as np
import torch
from ipfn_fast import noise as noise_mod
from ipfn_fast import pipeline
from ipfn_fast.evaluate import evaluation_clouds
from ipfn_fast.geometry import network_normalization, unit_sphere
from ipfn_fast.metrics import chamfer_distance

MESHES = Path(__file__).resolve().parents[2] / "shared/data/meshes"


def sheet_only(points: np.ndarray, num_queries: int) -> float:
    """``estimate_noise(structure_tests=False)`` with the thin-wall (kurtosis) test only
    (fraction of the unit-sphere radius)."""
    unit = unit_sphere(points).apply(points).astype(np.float32)
    raw = noise_mod._raw_noise_estimate(unit, (0.1, 0.05), 0.25, num_queries, 0, -1)
    (raw_full, raw_half), kurtosis = raw.balls, raw.kurtosis
    full = noise_mod._calibrated(raw_full * noise_mod._sheet_factor(kurtosis))
    half = noise_mod._calibrated(raw_half) / noise_mod._HALF_RATIO
    if half * noise_mod._THIN_RATIO < full:
        return half if half < noise_mod._THIN_MAX else full
    return full


def summarize(logs: list[Path]) -> None:
    """The clouds of these logs that took a second pass: readings and CD ratios."""
    print("| cloud | first level | v03 | full | after | 1 pass / input | auto / 1 pass |")
    print("|---|---|---|---|---|---|---|")
    for log in logs:
        for r in map(json.loads, log.read_text().splitlines()):
            if r["repeat"]:
                after = f"{r['after']:.2f}" if "after" in r else ""
                print(f"| {r['shape']} {r['sampling']} {r['points'] // 1000}K {100 * r['noise']:g} % "
                      f"| {r['level']:.2f} | {r['v03']:.2f} | {r['full']:.2f} | {after} "
                      f"| {r['cd_1'] / r['cd_in']:.3f} | {r['cd_auto'] / r['cd_1']:.3f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shapes", help="comma-separated mesh files of ../shared/data/meshes")
    ap.add_argument("--summarize", type=Path, nargs="+",
                    help="print the table of the clouds with a second pass in these logs")
    ap.add_argument("--resolutions", default="10000,50000")
    ap.add_argument("--noise", default="0.01,0.015,0.02,0.025")
    ap.add_argument("--samplings", default="poisson,scanline")
    ap.add_argument("--repeated-in", type=Path, action="append", default=[],
                    help="a log of this script: only the clouds that took a second pass there")
    args = ap.parse_args()
    if args.summarize:
        summarize(args.summarize)
        return
    if not args.shapes:
        ap.error("--shapes is required (or --summarize LOG ...)")
    wanted = {(r["shape"], r["sampling"], r["points"], r["noise"])
              for log in args.repeated_in for r in map(json.loads, log.read_text().splitlines())
              if r["repeat"]}
    meshes = [MESHES / s for s in args.shapes.split(",")]
    specs = [("gaussian", float(s)) for s in args.noise.split(",")]
    network = pipeline.resolve_model(None, fast=True)
    run = functools.partial(
        pipeline._policy_passes, network=network, model=None, policy=True, guard="auto",
        patch_size=1000, seed_k=pipeline.DEFAULT_SEED_K, stitching=True,
        weight_support=pipeline.PAPER_SUPPORT, device=torch.device("cpu"), batch_size=None,
        num_threads=-1, progress=False, precision="auto", fast=True)
    checked = False
    for c in evaluation_clouds(meshes, [int(r) for r in args.resolutions.split(",")], specs,
                               args.samplings.split(",")):
        if args.repeated_in and (c.shape, c.sampling, c.resolution, c.scale) not in wanted:
            continue
        o1, level = run(np.asarray(c.noisy, np.float64), noise=None, niters=1,
                        normalization=None)
        norm = network_normalization(o1)
        to_net = unit_sphere(o1).scale / norm.scale
        q = pipeline.RESIDUAL_QUERIES
        readings = {
            "v03": noise_mod.estimate_noise(o1, num_queries=q, structure_tests=False) * to_net,
            "sheet": sheet_only(o1, q) * to_net,
            "full": noise_mod.estimate_noise(o1, num_queries=q) * to_net,
        }
        repeat = pipeline._repeat_test(o1, level, None, -1)  # denoise's own test
        cd_in = chamfer_distance(c.noisy, c.clean)
        cd1 = chamfer_distance(o1, c.clean)
        cd_auto = cd1
        if repeat is not None:
            sigma, norm2 = repeat
            o2, _ = run(o1, noise=sigma, niters=1, normalization=norm2, quadric_half=False)
            if not checked:  # the replica is today's niters="auto"
                auto = ipfn_fast.denoise(c.noisy)
                assert np.array_equal(o2.astype(auto.dtype), auto), "replica differs"
                checked = True
            cd_auto = chamfer_distance(o2, c.clean)
            after = noise_mod.estimate_noise(o2, num_queries=q, structure_tests=False)
            readings["after"] = after * unit_sphere(o2).scale / network_normalization(o2).scale
        print(json.dumps({
            "shape": c.shape, "sampling": c.sampling, "points": c.resolution, "noise": c.scale,
            "level": round(100 * level, 4), **{k: round(100 * v, 4) for k, v in readings.items()},
            "repeat": repeat is not None, "cd_in": round(cd_in * 1e5, 3), "cd_1": round(cd1 * 1e5, 3),
            "cd_auto": round(cd_auto * 1e5, 3)}), flush=True)


if __name__ == "__main__":
    main()
