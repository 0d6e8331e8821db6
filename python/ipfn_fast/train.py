"""Training IterativePFN with the loss with adaptive ground truth (SPEC section 4).

The data stream is a pure function of ``(seed, step)``: every random choice (which shape,
rotation, scale, noise level, seed point, target noise) is drawn from a numpy generator
seeded with ``[seed, purpose, counter]``. A checkpoint therefore only needs the weights,
the optimiser, the scheduler and the step to resume *exactly*; no data-loader state.

Checkpoints are safetensors (tensors) + JSON (everything else): never pickle.

CLI: ``ipfn-fast train --meshes DIR --out RUN_DIR [--preset lite] [--hours 1.5] ...``
(``python -m ipfn_fast.train --help``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ipfn_fast import ops
from ipfn_fast.nn import IterativePFN, ModelConfig, config_from_preset

__all__ = [
    "CloudBank",
    "PatchSampler",
    "TrainConfig",
    "Trainer",
    "adaptive_loss",
    "export_checkpoint",
    "main",
    "target_sigmas",
]

# Purposes of the seeded generators: keeps the streams independent of each other.
_RNG_CLOUD, _RNG_PATCH, _RNG_TARGET, _RNG_VAL = 1, 2, 3, 4


@dataclass
class TrainConfig:
    """Everything that defines a training run (saved in every checkpoint).

    Attributes:
        patch_size: P, points of a noisy training patch; the clean patch has 1.2 P.
        batch_size: patches per optimiser step.
        lr: Adam learning rate (paper: 1e-4).
        identity_start: zero the last decoder Linear of every module, so the untrained
            network is the identity (d = 0) instead of random tanh displacements of ~0.3;
            saves the first hundreds of steps on a small CPU budget.
        sigma_range: per-cloud Gaussian noise std, fraction of the unit-sphere radius.
        scale_range: random scale augmentation.
        loss: "adaptive" (L_a, paper) or "fixed" (L_b ablation: clean target at every t).
        patches_per_cloud: patches drawn from one noisy instance before it is redrawn.
        streams: noisy instances alive at once (a batch mixes shapes).
        val_every: steps between validations (each followed by a checkpoint).
        checkpoint_every: steps between checkpoints.
        snapshot_every: steps between model-only snapshots ``snapshots/step_NNNNNN.*``
            (0 = none), for :func:`average_checkpoints`.
        val_noise, val_points: Gaussian noise and size of the validation clouds.
        seed: seed of the whole data stream and of the weight initialisation.
    """

    patch_size: int = 1000
    batch_size: int = 8
    lr: float = 1e-4
    identity_start: bool = True
    sigma_range: tuple[float, float] = (0.005, 0.02)
    scale_range: tuple[float, float] = (0.8, 1.2)
    loss: str = "adaptive"
    patches_per_cloud: int = 32
    streams: int = 4
    val_every: int = 200
    checkpoint_every: int = 25
    snapshot_every: int = 0
    val_noise: float = 0.015
    val_points: int = 10000
    plateau_patience: int = 10
    plateau_factor: float = 0.5
    min_lr: float = 1e-7
    seed: int = 0

    def __post_init__(self) -> None:
        if self.loss not in ("adaptive", "fixed"):
            raise ValueError(f"loss must be 'adaptive' or 'fixed', got {self.loss!r}")
        if self.patch_size < 2 or self.batch_size < 1:
            raise ValueError("patch_size must be >= 2 and batch_size >= 1")
        self.sigma_range = tuple(float(s) for s in self.sigma_range)
        self.scale_range = tuple(float(s) for s in self.scale_range)


def unit_sphere(points: np.ndarray) -> np.ndarray:
    """``points`` moved to the bounding-box midpoint and scaled so the farthest point has
    distance 1 (SPEC section 1). ``(N, 3)`` float in, ``(N, 3)`` float64 out."""
    points = np.asarray(points, dtype=np.float64)
    center = (points.min(0) + points.max(0)) / 2
    scale = np.linalg.norm(points - center, axis=1).max()
    if not scale > 0:
        raise ValueError("cloud has zero extent")
    return (points - center) / scale


def _rng(seed: int, purpose: int, counter: int) -> np.random.Generator:
    return np.random.default_rng([seed, purpose, counter])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Rotation about x, then y, then z, each angle uniform in [-180, 180) degrees."""
    ax, ay, az = rng.uniform(-np.pi, np.pi, size=3)
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rot_z @ rot_y @ rot_x


def target_sigmas(sigma0: np.ndarray, num_modules: int, loss: str = "adaptive") -> list[np.ndarray]:
    """Noise std of the target of each IterationModule (SPEC section 4).

    ``sigma_t = sigma_0 / delta^t`` with ``delta = 16 / T`` for ``t = 1 .. T-1`` and 0 for the
    last module; all zeros for the fixed-target ablation. ``sigma0``: ``(B,)``.
    """
    delta = 16.0 / num_modules
    sigmas = []
    for t in range(1, num_modules + 1):
        if loss == "fixed" or t == num_modules:
            sigmas.append(np.zeros_like(sigma0))
        else:
            sigmas.append(sigma0 / delta**t)
    return sigmas


class CloudBank:
    """Clean training clouds in unit-sphere coordinates, sampled once and cached on disk.

    Args:
        sources: mesh files (anything trimesh reads) and/or clean point-cloud files
            (``.xyz``, ``.npy``, ``.ply``, ... read with :func:`ipfn_fast.io.read_points`).
        resolutions: points per Poisson-disk sample of each mesh (paper: 10K, 30K, 50K).
            A point cloud is used as is (one resolution, its own).
        cache_dir: where the samples are cached as ``.npy`` (None: no cache).
    """

    def __init__(self, sources: list[str | Path], resolutions=(10000, 30000, 50000),
                 cache_dir: str | Path | None = None, seed: int = 0):
        self.clouds: list[np.ndarray] = []
        self.names: list[str] = []
        cache = Path(cache_dir) if cache_dir else None
        if cache:
            cache.mkdir(parents=True, exist_ok=True)
        for source in sources:
            source = Path(source)
            if _is_point_file(source):
                if source.suffix.lower() == ".npy":
                    cloud = np.load(source, allow_pickle=False)[:, :3]
                else:
                    from ipfn_fast.io import read_points

                    cloud = read_points(source).xyz
                cloud = cloud[np.isfinite(cloud).all(1)]
                self.clouds.append(unit_sphere(cloud).astype(np.float32))
                self.names.append(source.name)
                continue
            mesh = None
            for n in resolutions:
                cached = cache / f"{source.name}.{n}.{seed}.npy" if cache else None
                if cached is not None and cached.exists():
                    cloud = np.load(cached)
                else:
                    from ipfn_fast.sampling import load_mesh, poisson_disk_sample

                    if mesh is None:
                        vertices, faces = load_mesh(source)
                        mesh = (unit_sphere_mesh(vertices), faces)
                    cloud = poisson_disk_sample(mesh[0], mesh[1], n, seed=seed).astype(np.float32)
                    if cached is not None:
                        tmp = cached.with_suffix(".tmp.npy")
                        np.save(tmp, cloud)
                        os.replace(tmp, cached)
                self.clouds.append(cloud)
                self.names.append(f"{source.name}@{n}")
        if not self.clouds:
            raise ValueError("no training shapes: give at least one mesh or point-cloud file")


_POINT_SUFFIXES = {".xyz", ".txt", ".npy", ".pcd", ".las", ".laz", ".pts"}


def _is_point_file(path: Path) -> bool:
    """Point clouds are told from meshes by extension; a .ply is a mesh if it has faces."""
    suffix = path.suffix.lower()
    if suffix in _POINT_SUFFIXES:
        return True
    if suffix == ".ply":
        import trimesh

        loaded = trimesh.load(path, process=False)
        return not (hasattr(loaded, "faces") and len(loaded.faces) > 0)
    return False


def unit_sphere_mesh(vertices: np.ndarray) -> np.ndarray:
    """Mesh vertices in the unit-sphere transform of the vertices themselves."""
    return unit_sphere(vertices)


@dataclass
class _Instance:
    noisy: np.ndarray  # (N, 3) float32, augmented clean + noise
    clean: np.ndarray  # (N, 3) float32, augmented clean
    sigma0: float  # noise std in the instance's units (already multiplied by its scale)
    noisy_tree: ops.KDTree
    clean_tree: ops.KDTree


class PatchSampler:
    """Noisy / clean training patch pairs as in SPEC section 4, a pure function of the index.

    Patch ``g`` belongs to stream ``g % streams``; each stream redraws its noisy instance
    (random shape, rotation, scale, noise level) every ``patches_per_cloud`` patches.
    """

    def __init__(self, bank: CloudBank, config: TrainConfig):
        self.bank = bank
        self.config = config
        self._instances: dict[int, tuple[int, _Instance]] = {}

    def _instance(self, stream: int, instance_id: int) -> _Instance:
        held = self._instances.get(stream)
        if held is not None and held[0] == instance_id:
            return held[1]
        cfg = self.config
        rng = _rng(cfg.seed, _RNG_CLOUD, instance_id)
        clean = self.bank.clouds[rng.integers(len(self.bank.clouds))].astype(np.float64)
        scale = rng.uniform(*cfg.scale_range)
        clean = (clean @ random_rotation(rng).T) * scale
        sigma0 = rng.uniform(*cfg.sigma_range) * scale
        noisy = clean + rng.normal(0.0, sigma0, size=clean.shape)
        clean32, noisy32 = clean.astype(np.float32), noisy.astype(np.float32)
        inst = _Instance(noisy32, clean32, float(sigma0), ops.KDTree(noisy32), ops.KDTree(clean32))
        self._instances[stream] = (instance_id, inst)
        return inst

    def patch(self, index: int):
        """Patch pair number ``index``: ``(noisy (P,3), clean (1.2P,3), weights (P,), sigma0)``,
        both centred on the seed (a noisy point), weights normalised to sum 1."""
        cfg = self.config
        stream = index % cfg.streams
        instance_id = stream + cfg.streams * ((index // cfg.streams) // cfg.patches_per_cloud)
        inst = self._instance(stream, instance_id)
        rng = _rng(cfg.seed, _RNG_PATCH, index)
        n_points = len(inst.noisy)
        patch_size = min(cfg.patch_size, n_points)
        clean_size = min(round(1.2 * patch_size), n_points)
        seed_point = inst.noisy[rng.integers(n_points)][None, :]
        idx, sq = inst.noisy_tree.query(seed_point, patch_size)
        cidx, _ = inst.clean_tree.query(seed_point, clean_size)
        noisy = inst.noisy[idx[0]] - seed_point
        clean = inst.clean[cidx[0]] - seed_point
        radius_sq = float(sq[0].max())
        support_sq = radius_sq / 9.0 if radius_sq > 0 else 1.0  # r_s = r / 3
        weights = np.exp(-sq[0].astype(np.float64) / support_sq)
        weights /= weights.sum()
        return noisy, clean, weights.astype(np.float32), inst.sigma0

    def batch(self, step: int):
        """Batch of step ``step`` as torch tensors: noisy (B,P,3), clean (B,1.2P,3),
        weights (B,P), sigma0 (B,) float64 numpy."""
        b = self.config.batch_size
        items = [self.patch(step * b + i) for i in range(b)]
        noisy = torch.from_numpy(np.stack([it[0] for it in items]))
        clean = torch.from_numpy(np.stack([it[1] for it in items]))
        weights = torch.from_numpy(np.stack([it[2] for it in items]))
        sigma0 = np.array([it[3] for it in items])
        return noisy, clean, weights, sigma0


def _nearest_in_batch(queries: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """For every query point the nearest target point of the same patch.

    ``queries (B, N, 3)``, ``targets (B, M, 3)`` -> ``(B, N, 3)`` (no gradient to targets'
    choice; the index is a constant of the loss)."""
    with torch.no_grad():
        index = torch.cdist(queries.detach(), targets).argmin(dim=-1)
    return targets.gather(1, index.unsqueeze(-1).expand(-1, -1, 3))


def adaptive_loss(outputs: list[torch.Tensor], noisy: torch.Tensor, clean: torch.Tensor,
                  weights: torch.Tensor, sigma0: np.ndarray, rng: np.random.Generator,
                  loss: str = "adaptive") -> tuple[torch.Tensor, list[float]]:
    r"""Loss with adaptive ground truth, :math:`L_a = \sum_t L^{(t)}` (SPEC section 4).

    :math:`L^{(t)} = \sum_i w_i \| d_i^{(t)} - (NN(x_i^{(t-1)}, Y^{(t)}) - x_i^{(t-1)}) \|^2`
    with :math:`Y^{(t)} = Y + \sigma_t \xi` (fresh :math:`\xi` each time), mean over the batch.
    Note :math:`d^{(t)} - (NN - x^{(t-1)}) = x^{(t)} - NN`; gradients flow through the chain.

    Args:
        outputs: the T patches :math:`x^{(1)}..x^{(T)}`, each ``(B, P, 3)``.
        noisy: :math:`x^{(0)}`, ``(B, P, 3)``.
        clean: Y, ``(B, M, 3)``.
        weights: ``(B, P)``, rows sum to 1.
        sigma0: ``(B,)`` input noise std of every patch.
        rng: source of the target noise :math:`\xi`.
        loss: "adaptive" or "fixed" (:math:`L_b`: Y at every t).

    Returns:
        The scalar loss and the per-module values (floats).
    """
    sigmas = target_sigmas(np.asarray(sigma0, dtype=np.float64), len(outputs), loss)
    previous = noisy
    total = noisy.new_zeros(())
    per_module = []
    for x_t, sigma_t in zip(outputs, sigmas):
        if np.any(sigma_t > 0):
            # Drawn on the CPU from the seeded generator: the same targets on every device.
            xi = torch.from_numpy(rng.standard_normal(clean.shape).astype(np.float32)).to(clean.device)
            sigma = torch.from_numpy(sigma_t.astype(np.float32)).to(clean.device)
            target = clean + sigma[:, None, None] * xi
        else:
            target = clean
        matched = _nearest_in_batch(previous, target)
        module_loss = (weights * (x_t - matched).pow(2).sum(-1)).sum(-1).mean()
        total = total + module_loss
        per_module.append(float(module_loss.detach()))
        previous = x_t
    return total, per_module


def chamfer(pred: np.ndarray, gt: np.ndarray) -> float:
    """Chamfer distance (squared, both directions) after the gt unit-sphere transform."""
    gt64 = np.asarray(gt, dtype=np.float64)
    center = (gt64.min(0) + gt64.max(0)) / 2
    scale = np.linalg.norm(gt64 - center, axis=1).max()
    p = ((np.asarray(pred, dtype=np.float64) - center) / scale).astype(np.float32)
    g = ((gt64 - center) / scale).astype(np.float32)
    _, d_pg = ops.nearest(g, p)
    _, d_gp = ops.nearest(p, g)
    return float(d_pg.astype(np.float64).mean() + d_gp.astype(np.float64).mean())


# --------------------------------------------------------------------------------------
# Checkpoints: safetensors for tensors, JSON for the rest, written atomically.


def _flatten_optimizer(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, meta = {}, {"param_groups": state["param_groups"], "state": {}}
    for pid, pstate in state["state"].items():
        meta["state"][str(pid)] = {}
        for key, value in pstate.items():
            if torch.is_tensor(value):
                tensors[f"optim.{pid}.{key}"] = value.detach().cpu().contiguous()
                meta["state"][str(pid)][key] = "__tensor__"
            else:
                meta["state"][str(pid)][key] = value
    return tensors, meta


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state = {}
    for pid, pstate in meta["state"].items():
        state[int(pid)] = {
            key: tensors[f"optim.{pid}.{key}"] if value == "__tensor__" else value
            for key, value in pstate.items()
        }
    return {"state": state, "param_groups": meta["param_groups"]}


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


class Trainer:
    """Adam + ReduceLROnPlateau on validation Chamfer distance, exact resume.

    Args:
        model_config: architecture to train.
        train_config: data and optimisation settings.
        bank: training clouds; ``val_clouds``: clean validation clouds (unit sphere).
        run_dir: checkpoints (``checkpoint.safetensors`` + ``checkpoint.json``) and ``log.csv``.
    """

    def __init__(self, model_config: ModelConfig, train_config: TrainConfig, bank: CloudBank,
                 run_dir: str | Path, val_clouds: list[np.ndarray] | None = None,
                 val_names: list[str] | None = None, device: str | torch.device | None = None):
        self.model_config = model_config
        self.config = train_config
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(train_config.seed)
        # Patches are built on the CPU (Rust core); the network and the loss run on `device`.
        self.device = torch.device(device or "cpu")
        self.model = IterativePFN(model_config)
        if train_config.identity_start:
            with torch.no_grad():
                for module in self.model.iteration_modules:
                    last = [m for m in module.decoder if isinstance(m, torch.nn.Linear)][-1]
                    last.weight.zero_()
                    last.bias.zero_()
        self.model.to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=train_config.lr)
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.optimizer, mode="min", factor=train_config.plateau_factor,
            patience=train_config.plateau_patience, min_lr=train_config.min_lr)
        self.sampler = PatchSampler(bank, train_config)
        self.val_clouds = val_clouds or []
        self.val_names = val_names or [f"val{i}" for i in range(len(self.val_clouds))]
        self.step = 0
        self.train_seconds = 0.0
        self.best_val = math.inf

    # -- one optimiser step ------------------------------------------------------------
    def train_step(self) -> tuple[float, list[float]]:
        self.model.train()
        noisy, clean, weights, sigma0 = self.sampler.batch(self.step)
        noisy, clean, weights = (t.to(self.device, non_blocking=True) for t in (noisy, clean, weights))
        outputs = self.model(noisy, return_all=True)
        rng = _rng(self.config.seed, _RNG_TARGET, self.step)
        loss, per_module = adaptive_loss(outputs, noisy, clean, weights, sigma0, rng, self.config.loss)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.step += 1
        return float(loss.detach()), per_module

    def validate(self) -> float:
        """Mean Chamfer distance of the denoised validation clouds (fixed noise and seeds)."""
        if not self.val_clouds:
            return math.nan
        from ipfn_fast.pipeline import denoise

        self.model.eval()
        scores = []
        for i, clean in enumerate(self.val_clouds):
            rng = _rng(self.config.seed, _RNG_VAL, i)
            noisy = (clean + rng.normal(0, self.config.val_noise, size=clean.shape)).astype(np.float32)
            filtered = denoise(noisy, model=self.model, device=self.device)
            scores.append(chamfer(filtered, clean))
        return float(np.mean(scores))

    # -- checkpoints ---------------------------------------------------------------------
    def save(self, name: str = "checkpoint", model_only: bool = False) -> Path:
        """Write ``run_dir/name.safetensors`` + ``.json`` atomically; ``model_only`` leaves
        out the optimiser (a snapshot: exportable, not resumable)."""
        tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        opt_meta = None
        if not model_only:
            opt_tensors, opt_meta = _flatten_optimizer(self.optimizer.state_dict())
            tensors.update(opt_tensors)
        meta = {
            "model_config": self.model_config.to_dict(),
            "train_config": dataclasses.asdict(self.config),
            "step": self.step,
            "samples_seen": self.step * self.config.batch_size,
            "train_seconds": self.train_seconds,
            "best_val": self.best_val,
            "optimizer": opt_meta,
            "scheduler": self.scheduler.state_dict(),
            "torch_rng": None,  # all randomness of the run is drawn from seeded numpy generators
        }
        weights_path = self.run_dir / f"{name}.safetensors"
        weights_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = weights_path.with_name(weights_path.name + ".tmp")
        save_file(tensors, str(tmp))
        os.replace(tmp, weights_path)
        _atomic_write_text(self.run_dir / f"{name}.json", json.dumps(meta, indent=1))
        return weights_path

    def load(self, name: str = "checkpoint") -> bool:
        """Resume from ``run_dir/name.*`` if present; True when resumed."""
        weights_path = self.run_dir / f"{name}.safetensors"
        meta_path = self.run_dir / f"{name}.json"
        if not (weights_path.exists() and meta_path.exists()):
            return False
        meta = json.loads(meta_path.read_text())
        if meta.get("optimizer") is None:
            raise ValueError(f"{meta_path} is a model-only snapshot; it cannot resume a run")
        saved_config = ModelConfig.from_dict(meta["model_config"])
        if saved_config != self.model_config:
            raise ValueError(f"checkpoint {weights_path} has model config {saved_config}, "
                             f"not the requested {self.model_config}")
        tensors = load_file(str(weights_path), device=str(self.device))
        self.model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        self.optimizer.load_state_dict(_unflatten_optimizer(
            {k: v for k, v in tensors.items() if k.startswith("optim.")}, meta["optimizer"]))
        self.scheduler.load_state_dict(meta["scheduler"])
        self.step = int(meta["step"])
        self.train_seconds = float(meta["train_seconds"])
        self.best_val = float(meta["best_val"])
        return True

    def set_lr(self, lr: float) -> None:
        """Set the learning rate by hand (a manual step of the schedule, e.g. on resume).

        ReduceLROnPlateau keeps its best value and patience counter; it goes on reducing from
        ``lr``. The change shows in ``log.csv``'s ``lr`` column from the next row on."""
        if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
            raise ValueError(f"lr must be a positive number, got {lr!r}")
        for group in self.optimizer.param_groups:
            group["lr"] = float(lr)
        self.scheduler._last_lr = [float(lr)] * len(self.optimizer.param_groups)

    def export(self, path: str | Path, extra: dict | None = None) -> None:
        """Write the model alone (eval weights) with :func:`ipfn_fast.save_model`."""
        from ipfn_fast.weights import save_model

        facts = {
            "samples_seen": self.step * self.config.batch_size,
            "steps": self.step,
            "cpu_hours": self.train_seconds / 3600.0,
            "threads": torch.get_num_threads(),
            "best_val_cd": self.best_val,
            "train_config": dataclasses.asdict(self.config),
        }
        facts.update(extra or {})
        save_model(self.model, path, training=facts)

    # -- the loop --------------------------------------------------------------------------
    def run(self, max_steps: int, max_seconds: float | None = None, progress: bool = True,
            log_every: int = 10) -> None:
        """Train until ``max_steps`` total steps or ``max_seconds`` of this call; validate and
        checkpoint every ``val_every`` steps and at the end."""
        log_path = self.run_dir / "log.csv"
        new_log = not log_path.exists()
        log = open(log_path, "a", newline="")  # noqa: SIM115 - closed in the finally below
        writer = csv.writer(log)
        if new_log:
            writer.writerow(["step", "samples_seen", "train_seconds", "lr", "loss",
                             *[f"loss_t{t + 1}" for t in range(self.model_config.num_modules)],
                             "val_cd"])
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=max_steps, initial=self.step, desc="train", dynamic_ncols=True)
        start = time.monotonic()
        running = None
        # SIGTERM (a scheduler's preemption, `kill`) ends the run after the current step with
        # a checkpoint, like Ctrl-C; background jobs ignore SIGINT, so both are needed.
        stop = {"requested": False}
        previous_handler = None
        if threading.current_thread() is threading.main_thread():
            previous_handler = signal.signal(signal.SIGTERM, lambda *_: stop.update(requested=True))
        try:
            while self.step < max_steps and not stop["requested"]:
                if max_seconds is not None and time.monotonic() - start > max_seconds:
                    break
                t0 = time.monotonic()
                loss, per_module = self.train_step()
                self.train_seconds += time.monotonic() - t0
                running = loss if running is None else 0.98 * running + 0.02 * loss
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{running:.3e}", lr=self.optimizer.param_groups[0]["lr"])
                val = ""
                if self.step % self.config.val_every == 0:
                    val_cd = self.validate()
                    if not math.isnan(val_cd):
                        self.scheduler.step(val_cd)
                        if val_cd < self.best_val:
                            self.best_val = val_cd
                            self.save("best")
                    val = val_cd
                if self.step % self.config.val_every == 0 or self.step % self.config.checkpoint_every == 0:
                    self.save()
                if self.config.snapshot_every and self.step % self.config.snapshot_every == 0:
                    self.save(f"snapshots/step_{self.step:06d}", model_only=True)
                if self.step % log_every == 0 or val != "":
                    writer.writerow([self.step, self.step * self.config.batch_size,
                                     round(self.train_seconds, 2),
                                     self.optimizer.param_groups[0]["lr"], loss, *per_module, val])
                    log.flush()
        finally:
            if previous_handler is not None:
                signal.signal(signal.SIGTERM, previous_handler)
            if bar is not None:
                bar.close()
            self.save()
            log.close()


def export_checkpoint(run_dir: str | Path, out_path: str | Path, name: str = "checkpoint",
                      extra: dict | None = None) -> Path:
    """Write the model of ``run_dir/name.*`` (a training checkpoint) as shippable weights
    (``out_path`` .safetensors + .json, :func:`ipfn_fast.save_model`), without touching the
    run: safe while training goes on."""
    from ipfn_fast.weights import save_model

    run_dir = Path(run_dir)
    meta = json.loads((run_dir / f"{name}.json").read_text())
    tensors = load_file(str(run_dir / f"{name}.safetensors"))
    model = IterativePFN(ModelConfig.from_dict(meta["model_config"]))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    facts = {
        "steps": meta["step"],
        "samples_seen": meta["samples_seen"],
        "cpu_hours": meta["train_seconds"] / 3600.0,
        "best_val_cd": meta["best_val"],
        "train_config": meta["train_config"],
        "checkpoint": f"{run_dir.name}/{name}",
    }
    facts.update(extra or {})
    save_model(model, out_path, training=facts)
    return Path(out_path)


def average_checkpoints(checkpoints: Sequence[str | Path], out_path: str | Path,
                        extra: dict | None = None) -> Path:
    """Uniform average of the model weights of several checkpoints or snapshots of one run
    (stochastic weight averaging over the last steps), written as shippable weights.

    With a constant learning rate the weights of a small-batch run wander around a minimum;
    their mean sits nearer its centre than any one of them (Izmailov et al. 2018). BatchNorm
    running statistics are averaged like the weights.

    Args:
        checkpoints: paths without suffix (``runs/x/snapshots/step_001800``) or with
            ``.safetensors``; each needs its ``.json``. Same architecture for all.
        out_path: the ``.safetensors`` to write (+ ``.json``), see :func:`ipfn_fast.save_model`.
        extra: more facts for the JSON's ``training`` entry.

    Returns:
        ``out_path``.

    Raises:
        ValueError: no checkpoints, or checkpoints of different architectures.
    """
    from ipfn_fast.weights import save_model

    stems = [Path(str(c)[:-len(".safetensors")] if str(c).endswith(".safetensors") else c)
             for c in checkpoints]
    if not stems:
        raise ValueError("checkpoints must name at least one checkpoint")
    metas = [json.loads(stem.with_name(stem.name + ".json").read_text()) for stem in stems]
    configs = {json.dumps(m["model_config"], sort_keys=True) for m in metas}
    if len(configs) != 1:
        raise ValueError("checkpoints must all have the same model config")
    total: dict[str, torch.Tensor] = {}
    for stem in stems:
        tensors = load_file(str(stem.with_name(stem.name + ".safetensors")))
        for key, value in tensors.items():
            if not key.startswith("model."):
                continue
            if value.is_floating_point():
                total[key] = total.get(key, 0) + value.double()
            else:  # BatchNorm's num_batches_tracked: the last one
                total[key] = value
    model = IterativePFN(ModelConfig.from_dict(metas[0]["model_config"]))
    state = {k[6:]: (v / len(stems)).to(torch.float32) if v.is_floating_point() else v
             for k, v in total.items()}
    model.load_state_dict(state)
    last = max(metas, key=lambda m: m["step"])
    facts = {
        "steps": last["step"],
        "samples_seen": last["samples_seen"],
        "cpu_hours": last["train_seconds"] / 3600.0,
        "train_config": last["train_config"],
        "averaged_steps": [m["step"] for m in metas],
        "checkpoint": [f"{s.parent.name}/{s.name}" for s in stems],
    }
    facts.update(extra or {})
    save_model(model, out_path, training=facts)
    return Path(out_path)


# --------------------------------------------------------------------------------------
# Command line

MESH_SUFFIXES = {".obj", ".off", ".stl", ".ply", ".glb", ".gltf", ".3mf", ".dae"}


def _list_sources(paths: list[str]) -> list[Path]:
    sources = []
    for item in paths:
        path = Path(item)
        if path.is_dir():
            sources += sorted(p for p in path.iterdir()
                              if p.suffix.lower() in MESH_SUFFIXES | _POINT_SUFFIXES)
        elif path.exists():
            sources.append(path)
        else:
            raise ValueError(f"training source {item!r} does not exist")
    return sources


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ipfn-fast train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--meshes", nargs="+", required=True,
                        help="mesh files, clean point-cloud files, or folders of them")
    parser.add_argument("--val", nargs="*", default=[], help="held-out validation meshes/clouds")
    parser.add_argument("--exclude", default="", help="comma-separated file names to leave out")
    parser.add_argument("--out", required=True, help="run folder (checkpoints, log.csv); resumes if present")
    parser.add_argument("--preset", default="lite", help="model preset: lite, paper, dpfn")
    parser.add_argument("--num-modules", type=int, default=None, help="override the number of ItMs")
    parser.add_argument("--resolutions", default="10000,30000,50000")
    parser.add_argument("--patch-size", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--snapshot-every", type=int, default=0,
                        help="write model-only snapshots every this many steps (0 = none)")
    parser.add_argument("--set-lr", type=float, default=None,
                        help="on resume, set the learning rate to this (manual schedule step)")
    parser.add_argument("--patience", type=int, default=10,
                        help="ReduceLROnPlateau patience, in validations")
    parser.add_argument("--loss", choices=["adaptive", "fixed"], default="adaptive")
    parser.add_argument("--steps", type=int, default=100000, help="total optimiser steps")
    parser.add_argument("--hours", type=float, default=None, help="stop this call after this long")
    parser.add_argument("--val-every", type=int, default=200)
    parser.add_argument("--val-points", type=int, default=10000,
                        help="points of each validation cloud (use a training resolution)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    parser.add_argument("--device", default=None, help="cpu (default) or cuda")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--export", default=None, help="write final weights here (.safetensors)")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    exclude = {name for name in args.exclude.split(",") if name}
    sources = [s for s in _list_sources(args.meshes) if s.name not in exclude]
    val_sources = _list_sources(args.val) if args.val else []
    val_names = {p.name for p in val_sources}
    sources = [s for s in sources if s.name not in val_names]
    overrides = {} if args.num_modules is None else {"num_modules": args.num_modules}
    model_config = config_from_preset(args.preset, **overrides)
    train_config = TrainConfig(patch_size=args.patch_size, batch_size=args.batch_size, lr=args.lr,
                               plateau_patience=args.patience,
                               loss=args.loss, val_every=args.val_every,
                               val_points=args.val_points, seed=args.seed,
                               snapshot_every=args.snapshot_every)
    resolutions = tuple(int(r) for r in args.resolutions.split(","))
    cache = Path(args.out) / "cache"
    bank = CloudBank(sources, resolutions, cache_dir=cache, seed=args.seed)
    val_bank = CloudBank(val_sources, (train_config.val_points,), cache_dir=cache, seed=args.seed + 1) \
        if val_sources else None
    trainer = Trainer(model_config, train_config, bank, args.out,
                      val_clouds=val_bank.clouds if val_bank else None,
                      val_names=val_bank.names if val_bank else None, device=args.device)
    resumed = trainer.load()
    if args.set_lr is not None:
        trainer.set_lr(args.set_lr)
    print(f"{'resumed at step ' + str(trainer.step) if resumed else 'new run'}: "
          f"{len(bank.clouds)} training clouds from {len(sources)} sources, "
          f"{trainer.model.num_parameters():,} parameters ({model_config.preset}), "
          f"lr {trainer.optimizer.param_groups[0]['lr']:g}", file=sys.stderr)
    max_seconds = args.hours * 3600 if args.hours else None
    trainer.run(args.steps, max_seconds=max_seconds, progress=not args.no_progress)
    if args.export:
        trainer.export(args.export, extra={"sources": [s.name for s in sources],
                                           "validation": sorted(val_names)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
