"""Training speed on the CPU: float32 against bfloat16 autocast, per preset, side by side.

    python benches/bench_train.py                         # lite and paper, ~5 minutes
    python benches/bench_train.py --presets lite --steps 6

One optimiser step = a batch of 8 noisy 1000-point patches (the training default), forward
through the T modules, the adaptive-target loss, backward, Adam. The two precisions run on
the same data stream (procedural surfaces: no data files needed), interleaved step by step
so that a shared machine's load hits both alike. Prints seconds per step (median),
steps per hour, and the bf16 speed-up. bf16 only helps where the CPU has AMX or
AVX512-BF16 (``ipfn_fast.train.bf16_supported``); elsewhere it emulates and is slower.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
import trimesh
from ipfn_fast.nn import config_from_preset
from ipfn_fast.train import CloudBank, TrainConfig, Trainer, bf16_supported


def _bank(folder: Path) -> CloudBank:
    torus = folder / "torus.obj"
    trimesh.creation.torus(1.0, 0.35, major_sections=96, minor_sections=48).export(torus)
    capsule = folder / "capsule.obj"
    trimesh.creation.capsule(height=1.0, radius=0.4, count=[32, 32]).export(capsule)
    return CloudBank([torus, capsule], (10000, 30000), cache_dir=folder / "cache",
                     samplings=("poisson", "scanline"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="lite,paper")
    parser.add_argument("--steps", type=int, default=8, help="timed steps per precision")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default all)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"bf16 native on this CPU: {bf16_supported(torch.device('cpu'))}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        bank = _bank(Path(tmp))
        for preset in args.presets.split(","):
            trainers = {}
            for precision in ("float32", "bfloat16"):
                cfg = TrainConfig(batch_size=args.batch_size, lr=1e-4, precision=precision,
                                  val_every=10**9, checkpoint_every=10**9)
                trainers[precision] = Trainer(config_from_preset(preset), cfg, bank,
                                              Path(tmp) / f"{preset}_{precision}")
                trainers[precision].train_step()  # warm-up: allocations, oneDNN kernels
            times = {p: [] for p in trainers}
            for _ in range(args.steps):
                for precision, trainer in trainers.items():
                    start = time.perf_counter()
                    trainer.train_step()
                    times[precision].append(time.perf_counter() - start)
            med = {p: statistics.median(t) for p, t in times.items()}
            rows.append((preset, med["float32"], med["bfloat16"]))
    print("\n| preset | float32 s/step | bf16 s/step | float32 steps/h | bf16 steps/h | bf16 speed-up |")
    print("|---|---|---|---|---|---|")
    for preset, f32, b16 in rows:
        print(f"| {preset} | {f32:.2f} | {b16:.2f} | {3600 / f32:.0f} | {3600 / b16:.0f} | "
              f"{f32 / b16:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
