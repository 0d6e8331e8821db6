"""ipfn_fast: IterativePFN point-cloud denoising with a fast Rust core.

``import ipfn_fast`` is light: it loads the Rust extension and nothing else. PyTorch (about
1 s to import) is loaded on first use of what needs it (``denoise``, the network, weights,
training). Every public module is reachable as an attribute after a plain
``import ipfn_fast`` (``ipfn_fast.io``, ``ipfn_fast.metrics``, ``ipfn_fast.noise``, ...),
imported on first access.

Modules:
    ops: validated wrappers of the Rust kernels (KD-tree, kNN, FPS, weights, stitching).
    geometry: the unit-sphere normalisation and the patch scales.
    pipeline: the denoising steps and :func:`denoise`.
    tiling: files of any size, tiled with halos, on one machine or Dask (:func:`denoise_file`).
    nn: the network (IterativePFN, the fused inference network).
    weights: shipped weights, ``load_model`` / ``save_model``.
    train: training with the adaptive-target loss.
    io: point-cloud files (xyz, npy, ply, pcd, las/laz).
    outliers: Open3D-exact statistical / radius outlier removal (``remove_outliers``).
    interop: Open3D and trimesh ``PointCloud`` objects as input.
    outlier_eval: outlier injection and scoring (``ipfn-fast eval --outliers-share``).
    metrics, noise, sampling, evaluate: the evaluation protocol.
    cli: the ``ipfn-fast`` command.
"""

from __future__ import annotations

import importlib
from typing import Any

from ipfn_fast import _core

__version__ = _core.__version__

_SUBMODULES = (
    "cli", "evaluate", "geometry", "interop", "io", "metrics", "nn", "noise", "ops",
    "outlier_eval", "outliers", "pipeline", "sampling", "tiling", "train", "weights",
)

# Public names -> the module that defines them (imported on first access).
_EXPORTS = {
    "denoise": "ipfn_fast.pipeline",
    "denoise_file": "ipfn_fast.tiling",
    "IterativePFN": "ipfn_fast.nn.model",
    "ModelConfig": "ipfn_fast.nn.model",
    "load_model": "ipfn_fast.weights",
    "save_model": "ipfn_fast.weights",
    "KDTree": "ipfn_fast.ops",
    "batched_knn": "ipfn_fast.ops",
    "build_patches": "ipfn_fast.ops",
    "farthest_point_sampling": "ipfn_fast.ops",
    "knn": "ipfn_fast.ops",
    "nearest": "ipfn_fast.ops",
    "patch_weights": "ipfn_fast.ops",
    "stitch": "ipfn_fast.ops",
    "remove_outliers": "ipfn_fast.outliers",
}

__all__ = [
    "IterativePFN", "KDTree", "ModelConfig", "__version__", "batched_knn", "build_patches",
    "cli", "denoise", "denoise_file", "evaluate", "farthest_point_sampling", "geometry",
    "interop", "io", "knn", "load_model", "metrics", "nearest", "nn", "noise", "ops", "outlier_eval",
    "outliers", "patch_weights", "pipeline", "remove_outliers", "sampling", "save_model",
    "stitch", "tiling", "train", "weights",
]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"ipfn_fast.{name}")
    else:
        raise AttributeError(f"module 'ipfn_fast' has no attribute {name!r}")
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
