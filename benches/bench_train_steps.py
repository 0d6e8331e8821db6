"""Where the v0.7 training step's speed-up comes from: each change on top of the last, timed
side by side on the same data stream (bf16 autocast, batch 8).

    python benches/bench_train_steps.py --preset lite --steps 10

Each row swaps one more of v0.6's PyTorch formulations (kept here, as the baselines) for
the one the package now uses: the loss's nearest-target search (``torch.cdist`` + argmin
-> a KD-tree per patch), the edge head (BatchNorm + ReLU on every edge, then the max ->
the max first, in Rust), the neighbour gather (``gather`` with an expanded index ->
``index_select`` of rows) and the first edge layer (sums, BatchNorm and ReLU as PyTorch
ops -> Rust passes that never store the sums). The last row is the package as it is.
Steps of all variants are interleaved, so that a shared machine's load hits all alike.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from bench_train import _bank
from ipfn_fast.nn import config_from_preset, layers
from ipfn_fast.train import TrainConfig, Trainer, loss


def v06_head(linear, norm, edges):
    return torch.relu(layers.batch_norm_last(norm, linear(edges))).amax(dim=2)


def v06_nearest(queries, targets):
    with torch.no_grad():
        index = torch.cdist(queries.detach().float(), targets.float()).argmin(dim=-1)
    return targets.gather(1, index.unsqueeze(-1).expand(-1, -1, 3))


def v06_gather(values, index):
    batch, num_points, k = index.shape
    channels = values.shape[-1]
    flat = index.reshape(batch, num_points * k, 1).expand(-1, -1, channels)
    return values.gather(1, flat).reshape(batch, num_points, k, channels)


def v06_first(norm, per_center, per_neighbour, index):
    edges = per_center.unsqueeze(2) + layers.gather_neighbours(per_neighbour, index)
    return torch.relu(layers.batch_norm_last(norm, edges))


NOW = (layers.max_relu_batch_norm, loss._nearest_in_batch, layers.gather_neighbours,
       layers.gather_relu_batch_norm)
VARIANTS = {
    "v0.6 (PyTorch ops)": (v06_head, v06_nearest, v06_gather, v06_first),
    "+ KD-tree in the loss": (v06_head, NOW[1], v06_gather, v06_first),
    "+ max before BatchNorm (Rust passes)": (NOW[0], NOW[1], v06_gather, v06_first),
    "+ row gather": (NOW[0], NOW[1], NOW[2], v06_first),
    "+ first edge layer in Rust (v0.7)": NOW,
}


def use(name: str) -> None:
    (layers.max_relu_batch_norm, loss._nearest_in_batch, layers.gather_neighbours,
     layers.gather_relu_batch_norm) = VARIANTS[name]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="lite")
    parser.add_argument("--steps", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bank = _bank(Path(tmp))
        trainers = {}
        for name in VARIANTS:
            use(name)
            cfg = TrainConfig(batch_size=8, lr=1e-4, precision="bfloat16", val_every=10**9,
                              checkpoint_every=10**9)
            torch.manual_seed(0)
            trainers[name] = Trainer(config_from_preset(args.preset), cfg, bank,
                                     Path(tmp) / str(len(trainers)))
            trainers[name].train_step()  # warm-up
        times = {name: [] for name in VARIANTS}
        losses = {}
        for _ in range(args.steps):
            for name, trainer in trainers.items():
                use(name)
                start = time.perf_counter()
                losses[name], _ = trainer.train_step()
                times[name].append(time.perf_counter() - start)
        use("+ first edge layer in Rust (v0.7)")
    print(f"preset {args.preset}, bf16 autocast, batch 8, {torch.get_num_threads()} threads, "
          f"{args.steps} interleaved steps each")
    print("| variant | median s/step | steps/h | speed-up | loss at the last step |")
    print("|---|---|---|---|---|")
    base = statistics.median(times["v0.6 (PyTorch ops)"])
    for name in VARIANTS:
        med = statistics.median(times[name])
        print(f"| {name} | {med:.2f} | {3600 / med:.0f} | {base / med:.2f}x | "
              f"{losses[name]:.6g} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
