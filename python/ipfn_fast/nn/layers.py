"""Building blocks of IterativePFN: graph kNN in feature space and Dynamic EdgeConv.

Everything here works on dense batches of patches, ``(B, N, F)`` tensors, which is what
patch stitching produces (every patch has exactly ``patch_size`` points). No
torch_geometric dependency: the kNN graph is a ``(B, N, k)`` index tensor.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["DynamicEdgeConv", "LinearBnRelu", "gather_neighbours", "knn_graph"]


def knn_graph(features: Tensor, k: int) -> Tensor:
    """Directed kNN graph of each point of each patch, the point itself excluded.

    Args:
        features: ``(B, N, F)`` float tensor; distances are Euclidean in this space.
        k: neighbours per point, ``k < N``.

    Returns:
        ``(B, N, k)`` int64 tensor of neighbour indices local to each patch, nearest first.
        The point itself is excluded by index (a duplicate point still counts as a neighbour).
    """
    _batch, num_points, _ = features.shape
    if not 0 < k < num_points:
        raise ValueError(f"k must be in [1, {num_points - 1}] for patches of {num_points} points, got {k}")
    # Distances decide neighbours: float32 even under bf16 autocast (a bf16 score has 8
    # mantissa bits, far too coarse to rank 1000 near-equal distances).
    with torch.no_grad(), torch.autocast(features.device.type, enabled=False):
        feats = features.detach().float()
        if feats.device.type == "cpu":
            # The Rust core's fused kernel: distances and selection in one pass, no N x N
            # matrix, the (score, index) order of topk (ties to the lower index).
            from ipfn_fast import _core

            return torch.from_numpy(_core.feature_knn(feats.contiguous().numpy(), k,
                                                      torch.get_num_threads()))
        sq_norm = (feats * feats).sum(-1)
        # |a_i - b_j|^2 = |a_i|^2 + (|b_j|^2 - 2 a_i.b_j): the first term is constant along a
        # row, so ranking by the second needs one fused baddbmm and no (N, N, F) tensor.
        scores = torch.baddbmm(sq_norm.unsqueeze(1), feats, feats.transpose(1, 2), alpha=-2.0)
        scores.diagonal(dim1=1, dim2=2).fill_(float("inf"))
        return scores.topk(k, dim=-1, largest=False, sorted=True).indices


def gather_neighbours(values: Tensor, index: Tensor) -> Tensor:
    """Per-edge copies of per-point values.

    Args:
        values: ``(B, N, C)`` per-point values.
        index: ``(B, N, k)`` neighbour indices from :func:`knn_graph`.

    Returns:
        ``(B, N, k, C)``: ``out[b, i, j] = values[b, index[b, i, j]]``.
    """
    batch, num_points, k = index.shape
    channels = values.shape[-1]
    flat = index.reshape(batch, num_points * k, 1).expand(-1, -1, channels)
    return values.gather(1, flat).reshape(batch, num_points, k, channels)


class LinearBnRelu(nn.Module):
    """``ReLU(BatchNorm(Linear(x)))`` over the last dimension of a tensor of any rank.

    Args:
        in_channels: input size F.
        out_channels: output size F'.

    Shapes:
        - input: ``(..., F)``; output: ``(..., F')`` (BatchNorm statistics over all but the
          last dimension)
    """

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels)
        self.norm = nn.BatchNorm1d(out_channels)

    def reset_parameters(self) -> None:
        self.linear.reset_parameters()
        self.norm.reset_parameters()

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(batch_norm_last(self.norm, self.linear(x)))


def batch_norm_last(norm: nn.BatchNorm1d, x: Tensor) -> Tensor:
    """BatchNorm1d over the last dimension of ``(..., C)``: statistics over all other dims."""
    shape = x.shape
    return norm(x.reshape(-1, shape[-1])).reshape(shape)


class DynamicEdgeConv(nn.Module):
    r"""Dynamic EdgeConv of DGCNN (Wang et al., 2019) as used by IterativePFN (CVPR 2023).

    .. math::
        h'_i = f(h_i) + \max_{j \in \mathcal{N}(i)} g([h_i, h_j - h_i])

    with :math:`g` = Linear(2F, F') -> BN -> ReLU -> Linear(F', F') -> BN -> ReLU,
    :math:`f` = Linear(F, F') -> BN -> ReLU, and :math:`\mathcal{N}(i)` the k nearest
    neighbours of point i (itself excluded) in the space of ``graph_features``
    (by default the input features). Max aggregation as in the published code.

    The first Linear of g is evaluated as ``A h_i + B h_j`` with ``A = W1 - W2``, ``B = W2``
    (``W = [W1 | W2]``): per-point products gathered per edge, exactly equal to the edge
    formula but ``k`` times cheaper. :meth:`forward_reference` keeps the literal formula.

    Args:
        in_channels: F, size of the input features.
        out_channels: F', size of the output features.
        k: number of neighbours.

    Shapes:
        - input ``x``: ``(B, N, F)``; optional ``graph_features``: ``(B, N, G)``
        - output: ``(B, N, F')``
    """

    def __init__(self, in_channels: int, out_channels: int, k: int):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.k = k
        self.edge1 = nn.Linear(2 * in_channels, out_channels)
        self.edge1_norm = nn.BatchNorm1d(out_channels)
        self.edge2 = nn.Linear(out_channels, out_channels)
        self.edge2_norm = nn.BatchNorm1d(out_channels)
        self.node = LinearBnRelu(in_channels, out_channels)

    def reset_parameters(self) -> None:
        for module in self.modules():
            if module is not self and hasattr(module, "reset_parameters"):
                module.reset_parameters()

    def forward(self, x: Tensor, graph_features: Tensor | None = None) -> Tensor:
        index = knn_graph(x if graph_features is None else graph_features, self.k)
        w_center, w_diff = self.edge1.weight.split(self.in_channels, dim=1)
        per_center = nn.functional.linear(x, w_center - w_diff, self.edge1.bias)  # (B, N, F')
        per_neighbour = nn.functional.linear(x, w_diff)  # (B, N, F')
        edges = per_center.unsqueeze(2) + gather_neighbours(per_neighbour, index)
        edges = torch.relu(batch_norm_last(self.edge1_norm, edges))
        edges = torch.relu(batch_norm_last(self.edge2_norm, self.edge2(edges)))
        return self.node(x) + edges.amax(dim=2)

    def forward_reference(self, x: Tensor, graph_features: Tensor | None = None) -> Tensor:
        """The formula as written: concatenate ``[h_i, h_j - h_i]`` on every edge."""
        index = knn_graph(x if graph_features is None else graph_features, self.k)
        neighbours = gather_neighbours(x, index)  # (B, N, k, F)
        centers = x.unsqueeze(2).expand_as(neighbours)
        edges = torch.cat([centers, neighbours - centers], dim=-1)
        edges = torch.relu(batch_norm_last(self.edge1_norm, self.edge1(edges)))
        edges = torch.relu(batch_norm_last(self.edge2_norm, self.edge2(edges)))
        return self.node(x) + edges.amax(dim=2)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, k={self.k}, aggr=max"
