"""IterativePFN network modules (PyTorch)."""
from ipfn_fast.nn.layers import DynamicEdgeConv, knn_graph
from ipfn_fast.nn.model import PRESETS, IterationModule, IterativePFN, ModelConfig, config_from_preset

__all__ = ["DynamicEdgeConv", "knn_graph", "IterationModule", "IterativePFN", "ModelConfig", "PRESETS",
           "config_from_preset"]
