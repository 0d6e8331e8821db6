"""Training steps with glibc's allocator as it is against ``retain_freed_memory`` (the
trainer's default on glibc), side by side.

    python benches/bench_train_malloc.py                    # lite and medium, ~6 minutes
    python benches/bench_train_malloc.py --presets medium --steps 5 --rounds 3

The allocator's options are per process and cannot be undone, so every measurement is a
fresh worker process (this file with ``--worker``), ``IPFN_FAST_MALLOC=system`` for glibc's
defaults; the two variants alternate round by round, so that a shared machine's load hits
both alike. A worker builds the bench's training clouds (``bench_train._bank``), takes one
warm-up step and times ``--steps`` more (batch 8, ``--precision``, the Rust edge passes),
counting its minor page faults and kernel time (``getrusage``). Prints per preset and
variant the median of the workers' median seconds per step, steps per hour, faults and
kernel seconds per step, and the speed-up; every variant must end on the same loss (the
allocator changes where tensors live, not what is computed).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VARIANTS = (("glibc defaults", "system"), ("retain_freed_memory", "retain"))


def worker(preset: str, steps: int, precision: str) -> dict:
    """One process's timing of ``steps`` training steps (after one warm-up step)."""
    import torch
    from bench_train import _bank
    from ipfn_fast.nn import config_from_preset
    from ipfn_fast.train import TrainConfig, Trainer
    from ipfn_fast.train.trainer import retain_freed_memory

    with tempfile.TemporaryDirectory() as tmp:
        bank = _bank(Path(tmp))
        torch.manual_seed(0)
        cfg = TrainConfig(batch_size=8, lr=1e-4, precision=precision, val_every=10**9,
                          checkpoint_every=10**9)
        trainer = Trainer(config_from_preset(preset, k=16), cfg, bank, Path(tmp) / "run")
        trainer.train_step()
        before = resource.getrusage(resource.RUSAGE_SELF)
        times, loss = [], None
        for _ in range(steps):
            start = time.perf_counter()
            loss, _ = trainer.train_step()
            times.append(time.perf_counter() - start)
        after = resource.getrusage(resource.RUSAGE_SELF)
    return {"seconds": statistics.median(times), "loss": float(loss),
            "faults": (after.ru_minflt - before.ru_minflt) / steps,
            "kernel": (after.ru_stime - before.ru_stime) / steps,
            "tuned": retain_freed_memory()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="lite,medium")
    parser.add_argument("--steps", type=int, default=4, help="timed steps per worker")
    parser.add_argument("--rounds", type=int, default=2, help="workers per variant")
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--worker", metavar="PRESET", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.steps, args.precision)))
        return 0

    rows = []
    for preset in args.presets.split(","):
        results = {name: [] for name, _ in VARIANTS}
        for _ in range(args.rounds):
            for name, mode in VARIANTS:
                env = dict(os.environ)
                if mode == "system":
                    env["IPFN_FAST_MALLOC"] = "system"
                else:
                    env.pop("IPFN_FAST_MALLOC", None)
                out = subprocess.run(
                    [sys.executable, __file__, "--worker", preset, "--steps", str(args.steps),
                     "--precision", args.precision],
                    env=env, check=True, capture_output=True, text=True,
                    cwd=Path(__file__).parent).stdout
                results[name].append(json.loads(out.strip().splitlines()[-1]))
        losses = {r["loss"] for rs in results.values() for r in rs}
        if len(losses) != 1:
            raise SystemExit(f"{preset}: the variants ended on different losses: {sorted(losses)}")
        base = statistics.median(r["seconds"] for r in results[VARIANTS[0][0]])
        for name, _ in VARIANTS:
            rs = results[name]
            seconds = statistics.median(r["seconds"] for r in rs)
            rows.append((preset, name, seconds, statistics.median(r["faults"] for r in rs),
                         statistics.median(r["kernel"] for r in rs), base / seconds,
                         rs[0]["tuned"]))
    print(f"{args.rounds} workers per variant, {args.steps} timed steps each, precision "
          f"{args.precision}, batch 8\n")
    print("| preset (k = 16) | allocator | s/step | steps/h | minor faults/step | "
          "kernel s/step | speed-up | tuned |")
    print("|---|---|---|---|---|---|---|---|")
    for preset, name, seconds, faults, kernel, speedup, tuned in rows:
        print(f"| {preset} | {name} | {seconds:.2f} | {3600 / seconds:.0f} | {faults:,.0f} | "
              f"{kernel:.2f} | {speedup:.2f}x | {tuned} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
