"""ipfn_fast: IterativePFN point-cloud denoising with a fast Rust core."""

from ipfn_fast import _core
from ipfn_fast.nn import IterativePFN, ModelConfig
from ipfn_fast.ops import (
    KDTree,
    batched_knn,
    build_patches,
    farthest_point_sampling,
    knn,
    nearest,
    patch_weights,
    stitch,
)
from ipfn_fast.pipeline import denoise
from ipfn_fast.weights import load_model, save_model

__version__ = _core.__version__

__all__ = [
    "IterativePFN",
    "KDTree",
    "ModelConfig",
    "batched_knn",
    "build_patches",
    "denoise",
    "farthest_point_sampling",
    "knn",
    "load_model",
    "nearest",
    "patch_weights",
    "save_model",
    "stitch",
]
