"""IterativePFN network modules (PyTorch)."""
from ipfn_fast.nn.fast import FastIterativePFN, FusedEdgeConv, fast_graph, fold_batch_norm
from ipfn_fast.nn.layers import DynamicEdgeConv, knn_graph
from ipfn_fast.nn.model import (
    PRESETS,
    IterationModule,
    IterativePFN,
    ModelConfig,
    config_from_preset,
)

__all__ = [
    "PRESETS",
    "DynamicEdgeConv",
    "FastIterativePFN",
    "FusedEdgeConv",
    "IterationModule",
    "IterativePFN",
    "ModelConfig",
    "config_from_preset",
    "fast_graph",
    "fold_batch_norm",
    "knn_graph",
]
