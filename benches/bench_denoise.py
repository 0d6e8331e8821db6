"""End-to-end ``denoise`` on the CPU: float32 against bfloat16 side by side, the matmul floor,
the pre/post-processing share, and stitching against numpy in the same run.

    python benches/bench_denoise.py                           # lite 50K + paper 50K (~10 min)
    python benches/bench_denoise.py --presets lite --rounds 3 # lite only (~2 min)
    python benches/bench_denoise.py --points 10000 --seed-k 3
    python benches/bench_denoise.py --presets lite,medium:k=16,runs/v8/w.safetensors --paper-rounds 2
    python benches/bench_denoise.py --presets lite --rounds 3 --defaults v0.1=old.safetensors

A noisy (1 %) Poisson-disk sample of a procedural torus (no data files needed). ``lite`` runs
the shipped weights, ``paper`` (any preset, ``NAME:k=N`` with another k) random weights of
that architecture (speed does not depend on the values), a ``.safetensors`` path those
weights; all but ``lite`` run ``--paper-rounds`` rounds. ``--defaults NAME=WEIGHTS`` adds
``lite`` rows with those weights in the shipped ``default``'s place under the whole policy
(:data:`ipfn_fast.pipeline.DEFAULT_MODEL`), e.g. a former default against today's. The
precisions (and the defaults) alternate round by round so that a shared machine's load hits
all alike; times are medians.

Columns: seconds and points/s of the whole call; ``pre/post`` = the share of the wall time
outside :func:`ipfn_fast.pipeline.filter_patches` (normalisation, FPS seeds, kNN patches,
weights, argmax stitching); ``floor`` = the network's FLOPs (graphs' distance products
included, counted analytically) over the matmul rate measured here on all cores in that
precision (the faster of lite's and the paper's edge-layer shapes; the graphs' distance
products at the float32 rate: they stay float32); ``of floor`` = floor / time in the
network.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time

import ipfn_fast
import numpy as np
import torch
import trimesh
from _paths import numpy_stitch
from ipfn_fast import pipeline
from ipfn_fast.nn import IterativePFN, config_from_preset
from ipfn_fast.noise import add_noise
from ipfn_fast.sampling import poisson_disk_sample


def network_flops(config, num_points: int) -> tuple[float, float]:
    """FLOPs (multiply-add = 2) of one fused forward on one patch: ``(graphs, layers)``, the
    kNN distance products (always float32) and the layers' matmuls (the network's dtype)."""
    n, k = num_points, config.k
    graphs = layers = 0.0
    for _ in range(config.num_modules):
        widths = (3, *config.encoder_widths)
        convs = [*itertools.pairwise(widths)]
        convs.append((sum(config.encoder_widths), config.embed_dim))
        graph_dims = [*widths[:-1], config.encoder_widths[-1]]
        for (f_in, f_out), dim in zip(convs, graph_dims, strict=True):
            graphs += 2 * n * n * dim
            layers += 2 * n * f_in * 3 * f_out + 2 * n * k * f_out * f_out
        sizes = (config.embed_dim, *config.decoder_widths, 3)
        layers += sum(2 * n * a * b for a, b in itertools.pairwise(sizes))
    return graphs, layers


#: Matmul shapes ``(rows, inner, cols)`` whose rate is measured: lite's last edge layer
#: (8 patches' worth) and the paper's dominant edge layer (2 patches' worth). The floor uses
#: the faster of the two in each precision: the machine's rate, not one shape's.
FLOOR_SHAPES = ((16000, 128, 128), (32000, 512, 512))


def matmul_rate(dtype: torch.dtype, threads: int, shape: tuple[int, int, int]) -> float:
    """GFLOP/s of a ``(rows x inner) @ (inner x cols)`` product on ``threads`` threads running
    side by side, one torch thread each, as denoise runs its batches."""
    import concurrent.futures as cf

    rows, inner, cols = shape
    a = torch.randn(rows, inner).to(dtype)
    b = torch.randn(inner, cols).to(dtype)
    flops = 2 * rows * inner * cols
    reps = max(1, int(4e9 // flops))

    def run(reps: int) -> None:
        torch.set_num_threads(1)
        for _ in range(reps):
            torch.mm(a, b)

    with cf.ThreadPoolExecutor(threads) as pool:
        list(pool.map(run, [1] * threads))  # warm-up
        best = []
        for _ in range(5):
            start = time.perf_counter()
            list(pool.map(run, [reps] * threads))
            best.append(time.perf_counter() - start)
    return threads * reps * flops / min(best) / 1e9  # the best of 5: the machine's rate


def stitch_vs_numpy(n: int, repeats: int = 101) -> tuple[float, float]:
    """(ours, numpy maximum.at scatter + gather) seconds for one argmax stitch of n points."""
    rng = np.random.default_rng(0)
    pts = rng.standard_normal((n, 3)).astype(np.float32)
    seeds = ipfn_fast.farthest_point_sampling(pts, 6 * n // 1000, start=0)
    idx, d = ipfn_fast.build_patches(pts, seeds, 1000)
    w = ipfn_fast.patch_weights(d)
    vals = pts[idx] + np.float32(0.01)

    def scatter():
        return numpy_stitch(idx, w, vals, n)

    ours = lambda: ipfn_fast.stitch(idx, w, vals, n)
    np.testing.assert_array_equal(ours()[0], scatter())
    # Alternate the two within each repeat, so that a shared machine's load hits both alike.
    times: tuple[list[float], list[float]] = ([], [])
    for _ in range(repeats):
        for fn, runs in zip((ours, scatter), times, strict=True):
            start = time.perf_counter()
            fn()
            runs.append(time.perf_counter() - start)
    return statistics.median(times[0]), statistics.median(times[1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=50000)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--presets", default="lite,paper")
    parser.add_argument("--paper-rounds", type=int, default=1, help="rounds for the paper model")
    parser.add_argument("--seed-k", type=float, default=None, help="default: denoise's")
    parser.add_argument("--defaults", default="",
                        help="comma list of NAME=WEIGHTS: lite rows with these weights as the "
                             "policy's default, alternated with the shipped one")
    args = parser.parse_args()
    defaults = {"lite": pipeline.DEFAULT_MODEL}
    for item in (i.strip() for i in args.defaults.split(",") if i.strip()):
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--defaults: expected NAME=WEIGHTS, got {item!r}")
        try:  # a bad file fails here, naming the option and the file, before any timing
            ipfn_fast.load_model(path)
        except (FileNotFoundError, ValueError, KeyError) as error:
            raise SystemExit(f"--defaults: {name}={path}: {error}") from None
        defaults[f"lite, {name} as default"] = path
    threads = torch.get_num_threads()
    mesh = trimesh.creation.torus(1.0, 0.35, major_sections=96, minor_sections=48)
    clean = poisson_disk_sample(np.asarray(mesh.vertices), np.asarray(mesh.faces), args.points)
    noisy = add_noise(clean, "gaussian", 0.01, seed=1)
    options = {} if args.seed_k is None else {"seed_k": args.seed_k}
    seed_k = options.get("seed_k", pipeline.DEFAULT_SEED_K)

    # Stitching first: after the denoise runs, PyTorch's idle OpenMP threads may still spin.
    # Three rounds of 101 alternating repeats; the round with the median ratio is reported.
    stitch_rounds = sorted((stitch_vs_numpy(args.points) for _ in range(3)),
                           key=lambda r: r[1] / r[0])
    ours, numpy_time = stitch_rounds[1]
    inside = [0.0]
    patches = [0]
    filter_patches = pipeline.filter_patches

    def timed_filter(network, unit, plan, *a, **kw):
        patches[0] += plan.indices.shape[0]  # every pass of the call (a second pass too)
        start = time.perf_counter()
        try:
            return filter_patches(network, unit, plan, *a, **kw)
        finally:
            inside[0] += time.perf_counter() - start

    pipeline.filter_patches = timed_filter
    shape_rates = {(p, shape): matmul_rate(d, threads, shape)
                   for p, d in (("float32", torch.float32), ("bfloat16", torch.bfloat16))
                   for shape in FLOOR_SHAPES}
    rates = {p: max(r for (q, _), r in shape_rates.items() if q == p)
             for p in ("float32", "bfloat16")}
    print(f"torch {torch.__version__}, {threads} cores, matmul GFLOP/s with {threads} side by "
          "side: " + "; ".join(f"{p} {'x'.join(map(str, (m, k)))}@{k}x{n} {r:.0f}"
                              for (p, (m, k, n)), r in shape_rates.items())
          + f"; floor rates float32 {rates['float32']:.0f}, bfloat16 {rates['bfloat16']:.0f}",
          flush=True)
    rows = []
    shipped = pipeline.DEFAULT_MODEL
    for preset in args.presets.split(","):
        arms = {preset: shipped}
        if preset == "lite":
            model = None
            config = pipeline.resolve_model(None).config
            arms = defaults
        elif preset.endswith(".safetensors"):
            model = ipfn_fast.load_model(preset).eval().fuse()
            config = model.config
        else:  # random weights: "medium" or "medium:k=16"
            name, _, k = preset.partition(":k=")
            torch.manual_seed(0)
            if k and not k.isdigit():
                raise SystemExit(f"--presets: {preset!r}: k must be a whole number")
            overrides = {"k": int(k)} if k else {}
            model = IterativePFN(config_from_preset(name, **overrides)).eval().fuse()
            config = model.config
        times: dict[tuple[str, str], list[tuple[float, float]]] = {
            (arm, precision): [] for arm in arms for precision in ("float32", "auto")}
        for arm, weights in arms.items():  # warm-up: weights, pools, kernels
            pipeline.DEFAULT_MODEL = weights
            ipfn_fast.denoise(noisy[:3000], model, **options)
        rounds = args.rounds if preset == "lite" else args.paper_rounds
        try:
            for _ in range(rounds):
                for (arm, precision), runs in times.items():
                    pipeline.DEFAULT_MODEL = arms[arm]
                    inside[0], patches[0] = 0.0, 0
                    start = time.perf_counter()
                    ipfn_fast.denoise(noisy, model, precision=precision, **options)
                    runs.append((time.perf_counter() - start, inside[0], patches[0]))
                    print(f"  {arm} {precision}: {runs[-1][0]:.1f} s", flush=True)
        finally:
            pipeline.DEFAULT_MODEL = shipped
        graph_flops, layer_flops = network_flops(config, 1000)
        for (arm, precision), runs in times.items():
            total = statistics.median(r[0] for r in runs)
            net = statistics.median(r[1] for r in runs)
            ran = str(pipeline.resolve_precision(precision, "cpu")).replace("torch.", "")
            filtered = statistics.median(r[2] for r in runs)
            floor = filtered * (graph_flops / rates["float32"] + layer_flops / rates[ran]) / 1e9
            rows.append((arm, precision, ran, total, args.points / total,
                         (total - net) / total, filtered, floor, floor / net,
                         (graph_flops + layer_flops) / 1e9))
    print(f"\n{args.points // 1000}K points, seed_k {seed_k:g} (patches of 1000 per call: "
          f"every pass's), medians of {args.rounds} (lite) / {args.paper_rounds} (paper) rounds\n")
    print("| preset | precision | runs as | seconds | points/s | pre/post | patches | "
          "GFLOP/patch | floor (s) | of floor |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for preset, precision, ran, total, rate, share, filtered, floor, of_floor, gflop in rows:
        print(f"| {preset} | {precision} | {ran} | {total:.1f} | {rate:,.0f} | {share:.1%} | "
              f"{filtered:.0f} | {gflop:.2f} | {floor:.2f} | {of_floor:.0%} |")
    print(f"\nargmax stitching at {args.points // 1000}K points: ours {ours * 1e3:.2f} ms, "
          f"numpy maximum.at scatter + gather {numpy_time * 1e3:.2f} ms: "
          f"{numpy_time / ours:.2f}x (median of 3 rounds: "
          f"{', '.join(f'{b / a:.2f}x' for a, b in stitch_rounds)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
