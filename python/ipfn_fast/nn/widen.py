"""Function-preserving widening of a trained IterativePFN (Net2WiderNet, Chen et al. 2016).

A wider network starts from the function of a narrower trained one instead of from
scratch: every new channel is a copy of an old one, so training spends its steps on what
the extra capacity can add rather than on relearning what the small network knew.

The copies must not change the feature-space kNN graphs of the EdgeConv layers, which
rank squared distances over all channels: a channel present ``m`` times would count ``m``
times. So each of the ``m`` copies carries the old value divided by ``sqrt(m)`` (the
BatchNorm scale and shift, or the Linear's rows, scaled by ``1 / sqrt(m)``: ReLU is
positively homogeneous), which keeps every distance, and every consumer reads the copies
with weights that sum to ``sqrt(m)`` times its old one, which keeps every product (random
shares of that sum, so that the copies learn different things). BatchNorm in
training mode sees the copies' inputs unchanged, so its batch statistics are the old ones
too: the widened network computes the same function in training and in eval mode.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ipfn_fast.nn.model import IterativePFN, ModelConfig

__all__ = ["can_widen", "widen"]


def can_widen(source: ModelConfig, target: ModelConfig) -> str | None:
    """None when ``source`` widens to ``target``, else the reason it does not.

    Widening keeps the structure (T, k, the number of layers) and may only grow widths."""
    if source.num_modules != target.num_modules:
        return f"num_modules {source.num_modules} != {target.num_modules}"
    if source.k != target.k:
        return f"k {source.k} != {target.k}"
    for name in ("encoder_widths", "decoder_widths"):
        old, new = getattr(source, name), getattr(target, name)
        if len(old) != len(new):
            return f"{name}: {len(old)} layers != {len(new)}"
        if any(n < o for o, n in zip(old, new)):
            return f"{name}: {new} narrower than {old}"
    if target.embed_dim < source.embed_dim:
        return f"embed_dim {target.embed_dim} narrower than {source.embed_dim}"
    if source.noise_input:
        # (its noise maps would need the embedding's channel map: not written)
        return "widening a noise-conditioned network (noise_input) is not supported"
    return None


class _Map:
    """Which old channel each new channel copies, and the factors of the copies.

    The first ``old`` channels are the old ones in order; the rest copy random old ones.
    ``value``: a copy of a channel present m times carries 1/sqrt(m) of its value (the
    distances of the kNN graphs stay the same). ``read``: a consumer reads copy c with its
    old weight times ``sqrt(m) * p_c``, where the shares p of one channel's copies are
    random and sum to 1, so the products stay the same and yet the copies' gradients
    differ (equal shares would leave the copies equal forever)."""

    def __init__(self, old: int, new: int, rng: np.random.Generator):
        extra = rng.integers(0, old, size=new - old) if new > old else np.zeros(0, np.int64)
        index = np.concatenate([np.arange(old), extra]).astype(np.int64)
        counts = np.bincount(index, minlength=old).astype(np.float64)
        share = np.where(counts[index] > 1, rng.uniform(0.5, 1.5, size=len(index)), 1.0)
        share /= np.bincount(index, weights=share, minlength=old)[index]
        self.index = torch.from_numpy(index)
        self.value = torch.from_numpy(1.0 / np.sqrt(counts[index])).float()
        self.read = torch.from_numpy(np.sqrt(counts[index]) * share).float()

    @staticmethod
    def join(maps: list[_Map]) -> _Map:
        """The map of the concatenation of the maps' features."""
        out = _Map.__new__(_Map)
        offsets = np.cumsum([0] + [int(m.index.max()) + 1 for m in maps[:-1]])
        out.index = torch.cat([m.index + int(o) for m, o in zip(maps, offsets)])
        out.value = torch.cat([m.value for m in maps])
        out.read = torch.cat([m.read for m in maps])
        return out

    @staticmethod
    def identity(n: int) -> _Map:
        out = _Map.__new__(_Map)
        out.index = torch.arange(n)
        out.value = torch.ones(n)
        out.read = torch.ones(n)
        return out


def _linear(new: nn.Linear, old: nn.Linear, in_map: _Map, out_map: _Map | None,
            scale_rows: bool) -> None:
    """``new`` from ``old``: columns gathered by ``in_map`` and times its ``read``; rows
    gathered by ``out_map`` (and times its ``value`` when no BatchNorm follows)."""
    weight = old.weight.detach()[:, in_map.index] * in_map.read
    bias = None if old.bias is None else old.bias.detach().clone()
    if out_map is not None:
        weight = weight[out_map.index]
        bias = None if bias is None else bias[out_map.index]
        if scale_rows:
            weight = weight * out_map.value[:, None]
            bias = None if bias is None else bias * out_map.value
    new.weight.copy_(weight)
    if bias is not None:
        new.bias.copy_(bias)


def _norm(new: nn.BatchNorm1d, old: nn.BatchNorm1d, out_map: _Map) -> None:
    """BatchNorm of copied channels: the old statistics, scale and shift times ``value``."""
    new.weight.copy_(old.weight.detach()[out_map.index] * out_map.value)
    new.bias.copy_(old.bias.detach()[out_map.index] * out_map.value)
    new.running_mean.copy_(old.running_mean[out_map.index])
    new.running_var.copy_(old.running_var[out_map.index])
    new.num_batches_tracked.copy_(old.num_batches_tracked)


def _edge1(new: nn.Linear, old: nn.Linear, in_map: _Map, out_map: _Map) -> None:
    """The first edge Linear reads ``[h_i, h_j - h_i]``: both halves follow ``in_map``."""
    half = old.in_features // 2
    doubled = _Map.__new__(_Map)
    doubled.index = torch.cat([in_map.index, in_map.index + half])
    doubled.value = torch.cat([in_map.value, in_map.value])
    doubled.read = torch.cat([in_map.read, in_map.read])
    _linear(new, old, doubled, out_map, scale_rows=False)


@torch.no_grad()
def widen(source: IterativePFN, config: ModelConfig, seed: int = 0) -> IterativePFN:
    """A network of architecture ``config`` that computes ``source``'s function.

    Args:
        source: the trained narrower network (unchanged).
        config: the wider architecture (same T, k and layer counts; :func:`can_widen`).
        seed: seed of the channels copied and of the consumers' shares (``_Map``).

    Returns:
        The widened :class:`IterativePFN` (same training / eval mode as a new module).

    Raises:
        ValueError: ``config`` is not a widening of ``source.config``.
    """
    reason = can_widen(source.config, config)
    if reason is not None:
        raise ValueError(f"cannot widen {source.config} to {config}: {reason}")
    rng = np.random.default_rng(seed)
    target = IterativePFN(config)
    for old_m, new_m in zip(source.iteration_modules, target.iteration_modules):
        in_map = _Map.identity(3)
        maps = []
        for old_c, new_c in zip(old_m.convs, new_m.convs):
            out_map = _Map(old_c.out_channels, new_c.out_channels, rng)
            _conv(new_c, old_c, in_map, out_map, rng)
            maps.append(out_map)
            in_map = out_map
        embed_map = _Map(old_m.last_conv.out_channels, new_m.last_conv.out_channels, rng)
        _conv(new_m.last_conv, old_m.last_conv, _Map.join(maps), embed_map, rng)
        old_lin = [m for m in old_m.decoder if isinstance(m, nn.Linear)]
        new_lin = [m for m in new_m.decoder if isinstance(m, nn.Linear)]
        in_map = embed_map
        for i, (old_l, new_l) in enumerate(zip(old_lin, new_lin)):
            last = i == len(old_lin) - 1
            out_map = None if last else _Map(old_l.out_features, new_l.out_features, rng)
            _linear(new_l, old_l, in_map, out_map, scale_rows=True)
            in_map = out_map
    return target


def _conv(new, old, in_map: _Map, out_map: _Map, rng: np.random.Generator) -> None:
    """One DynamicEdgeConv: the edge MLP's hidden layer gets a map of its own."""
    hidden = _Map(old.out_channels, new.out_channels, rng)
    _edge1(new.edge1, old.edge1, in_map, hidden)
    _norm(new.edge1_norm, old.edge1_norm, hidden)
    _linear(new.edge2, old.edge2, hidden, out_map, scale_rows=False)
    _norm(new.edge2_norm, old.edge2_norm, out_map)
    _linear(new.node.linear, old.node.linear, in_map, out_map, scale_rows=False)
    _norm(new.node.norm, old.node.norm, out_map)

