"""Where a fine-tune of the shipped ``default`` (v0.1) drifts, and why: short fine-tunes on
v0.1's recipe, one variable changed per arm, each validated as a training run validates.

    python scripts/probe_finetune_drift.py --arms v01,ctrl,f32,m27 --steps 150

Arms (all start from ``default``, lr 3e-5, Poisson-disk only, noise 0.5-2 %, the paper's
loss, the moving average 0.995, BatchNorm re-estimated before validating, seed 7):

- ``v01``: no step, the start itself (validated the same way);
- ``ctrl``: today's training meshes (the 34 of ``scripts/train_default.sh``), bf16;
- ``f32``: the same in float32;
- ``m27``: without the seven organic and character meshes added since v0.1 (v0.1's 27);
- ``noema``: ``ctrl`` without the moving average.

Prints per arm: training meshes, steps, step seconds, the validation score over the
settings and the mean CD of each (x 1e5). One torch thread; a few minutes per arm.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EVAL_AND_VAL = ("fertility.obj", "m355.off", "cycloidal.ply", "chair_model.obj", "ADIS16480.STL",
                "busted.STL", "m60.off", "trim-star.obj")
#: The meshes added from common-3d-test-models after v0.1 was trained (../shared/data/README.md).
ADDED_SINCE_V01 = ("alligator.obj", "beetle.obj", "cheburashka.obj", "homer.obj", "woody.obj",
                   "ogre.obj", "nefertiti.obj")
ARMS = ("v01", "ctrl", "f32", "m27", "noema")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arms", default="v01,ctrl,f32,m27")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--meshes", default=str(ROOT.parent / "shared/data/meshes"))
    parser.add_argument("--settings", default="poisson:0.01,poisson:0.02")
    parser.add_argument("--cache", default=str(ROOT / "runs/v25_noise_ft/cache"))
    args = parser.parse_args()
    arms = [a for a in args.arms.split(",") if a]
    unknown = sorted(set(arms) - set(ARMS))
    if unknown:
        parser.error(f"--arms: unknown {unknown}; choose from {', '.join(ARMS)}")

    import torch
    from ipfn_fast.nn import config_from_preset
    from ipfn_fast.train.config import TrainConfig
    from ipfn_fast.train.data import CloudBank, list_sources, validation_banks
    from ipfn_fast.train.trainer import Trainer

    torch.set_num_threads(1)
    settings = tuple((s.split(":")[0], float(s.split(":")[1])) for s in args.settings.split(","))
    meshes = Path(args.meshes)
    val_banks = validation_banks([meshes / "m60.off", meshes / "trim-star.obj"], settings,
                                 10000, args.cache, 7)
    for arm in arms:
        skip = set(EVAL_AND_VAL) | (set(ADDED_SINCE_V01) if arm == "m27" else set())
        sources = [s for s in list_sources([str(meshes)]) if s.name not in skip]
        bank = CloudBank(sources, (10000, 30000, 50000), cache_dir=args.cache, seed=7,
                         samplings=("poisson",))
        config = TrainConfig(sigma_range=(0.005, 0.02), range_noise_share=0.0, low_share=0.0,
                             clean_share=0.0, seed=7, norm_batches=32,
                             sampling_weights={"poisson": 1.0}, lr=3e-5,
                             precision="float32" if arm == "f32" else "bfloat16",
                             ema_decay=0.0 if arm == "noema" else 0.995, val_settings=settings,
                             val_every=10**6, checkpoint_every=10**6)
        trainer = Trainer(config_from_preset("lite", patch_radius=None), config, bank,
                          f"/tmp/probe_finetune_drift_{arm}", val_banks=val_banks)
        trainer.init_weights_from(ROOT / "python/ipfn_fast/weights/default.safetensors")
        steps = 0 if arm == "v01" else args.steps
        start = time.perf_counter()
        for _ in range(steps):
            trainer.train_step()
        seconds = time.perf_counter() - start
        score, cds = trainer.validate()
        print(f"{arm:6s} meshes {len(sources)}  steps {steps}  {seconds:6.0f} s  score {score:.4f}  "
              + "  ".join(f"{name} {cd * 1e5:.2f}" for name, cd in cds.items()), flush=True)


if __name__ == "__main__":
    main()
