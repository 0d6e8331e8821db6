"""IterativePFN: T IterationModules, each an EdgeConv encoder and an MLP decoder.

de Silva Edirimuni et al., "IterativePFN: True Iterative Point Cloud Filtering", CVPR 2023.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ipfn_fast.geometry import FRAMES, PATCH_RADIUS
from ipfn_fast.nn.layers import DynamicEdgeConv

__all__ = ["PRESETS", "IterationModule", "IterativePFN", "ModelConfig", "config_from_preset"]


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of an :class:`IterativePFN`.

    Attributes:
        num_modules: T, the number of IterationModules (internal filtering iterations).
        k: neighbours of every EdgeConv kNN graph (the point itself excluded).
        encoder_widths: output sizes of the EdgeConv layers before the last one; layer l
            takes the output of layer l-1 (layer 1 takes xyz). The last EdgeConv layer
            takes their concatenation and builds its graph on the previous layer's output.
        embed_dim: output size of the last EdgeConv layer (the decoder's input).
        decoder_widths: hidden sizes of the decoder MLP (the first Linear has no bias).
        preset: name of the preset this configuration came from, or "custom".
        patch_radius: how patches are scaled before the network sees them. A number: each
            patch (centred on its seed) is scaled so that its farthest member lies at this
            distance (:func:`ipfn_fast.geometry.patch_scales`), so the network's input and
            output do not depend on the cloud's extent, units or tiling; the presets use
            :data:`ipfn_fast.geometry.PATCH_RADIUS`. None: patches stay in the cloud's
            unit-sphere units (the paper's normalisation; weights of version 0.1).
        frame: how patches are turned before the network sees them. ``"none"``: as they
            lie in the cloud (the paper; the network must learn every orientation from
            training's random rotations). ``"pca"``: into the patch's principal frame
            (:func:`ipfn_fast.geometry.patch_frames`: the largest spread along x, the
            normal along z), and the network's output turned back, so that its input
            and output do not depend on the cloud's orientation.
    """

    num_modules: int = 4
    k: int = 32
    encoder_widths: tuple[int, ...] = (16, 48, 144)
    embed_dim: int = 512
    decoder_widths: tuple[int, ...] = (256, 128)
    preset: str = "custom"
    patch_radius: float | None = None
    frame: str = "none"

    def __post_init__(self) -> None:
        if self.num_modules < 1:
            raise ValueError(f"num_modules must be >= 1, got {self.num_modules}")
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")
        if not self.encoder_widths or min(self.encoder_widths) < 1:
            raise ValueError(f"encoder_widths must be non-empty positive sizes, got {self.encoder_widths}")
        if self.embed_dim < 1 or any(w < 1 for w in self.decoder_widths):
            raise ValueError("embed_dim and decoder_widths must be positive")
        if self.patch_radius is not None and not (
                isinstance(self.patch_radius, (int, float)) and self.patch_radius > 0):
            raise ValueError(f"patch_radius must be None or a positive number, got {self.patch_radius!r}")
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {self.frame!r}")
        # JSON round trips give lists: keep the dataclass hashable and comparable.
        object.__setattr__(self, "encoder_widths", tuple(int(w) for w in self.encoder_widths))
        object.__setattr__(self, "decoder_widths", tuple(int(w) for w in self.decoder_widths))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        return dataclass_from_dict(cls, data, "model config")


def dataclass_from_dict(cls, data: dict, what: str):
    """``cls(**data)`` for a config dataclass, refusing unknown keys (a file written by a
    newer version, or a typo) with an error that names them."""
    unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"unknown {what} keys: {sorted(unknown)}")
    return cls(**data)


PRESETS: dict[str, ModelConfig] = {
    # The paper's network: about 3.2 M parameters.
    "paper": ModelConfig(preset="paper", patch_radius=PATCH_RADIUS),
    # DPFN ablation: one module, 6 EdgeConv layers, about the paper's parameter count.
    # Widths double per layer; embed_dim 592 brings it to 3,183,059 (-0.4 % of "paper").
    "dpfn": ModelConfig(
        num_modules=1, encoder_widths=(32, 64, 128, 256, 512), embed_dim=592,
        decoder_widths=(256, 128), preset="dpfn", patch_radius=PATCH_RADIUS,
    ),
    # Between lite and paper (the preset ablation of the model card): the paper's k = 32,
    # layers about twice lite's and 1/2-2/3 of the paper's.
    "medium": ModelConfig(
        num_modules=4, k=32, encoder_widths=(16, 48, 96), embed_dim=256,
        decoder_widths=(128, 64), preset="medium", patch_radius=PATCH_RADIUS,
    ),
    # Fast CPU preset: same structure, k = 16 and narrower layers (about 30x fewer FLOPs).
    "lite": ModelConfig(
        num_modules=4, k=16, encoder_widths=(16, 32, 64), embed_dim=128,
        decoder_widths=(64, 32), preset="lite", patch_radius=PATCH_RADIUS,
    ),
}


def config_from_preset(name: str, **overrides) -> ModelConfig:
    """The named preset (``"paper"``, ``"medium"``, ``"lite"``, ``"dpfn"``) with optional
    field overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    base = PRESETS[name].to_dict()
    base.update(overrides)
    if overrides:
        base["preset"] = base.get("preset", name) if "preset" in overrides else name
    return ModelConfig(**base)


class IterationModule(nn.Module):
    r"""One filtering iteration: :math:`d^{(t)} = \mathrm{Dec}(\mathrm{Enc}(x^{(t-1)}))`.

    Encoder: EdgeConv layers with widths ``3 -> w_1 -> ... -> w_L``, then a last EdgeConv
    from the concatenation ``[w_1, ..., w_L]`` to ``embed_dim`` whose graph is built on
    ``w_L``-dim features. Decoder: ``Linear(embed_dim, h_1, bias=False) -> ReLU -> ...
    -> Linear(h_m, 3) -> tanh``.

    Args:
        config: the :class:`ModelConfig`.

    Shapes:
        - input: ``(B, N, 3)`` patch coordinates (centred on the patch seed, unit-sphere units)
        - output: ``(B, N, 3)`` displacement of every point
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        widths = (3, *config.encoder_widths)
        self.convs = nn.ModuleList(
            DynamicEdgeConv(widths[i], widths[i + 1], config.k) for i in range(len(widths) - 1)
        )
        self.last_conv = DynamicEdgeConv(sum(config.encoder_widths), config.embed_dim, config.k)
        layers: list[nn.Module] = []
        sizes = (config.embed_dim, *config.decoder_widths)
        for i in range(len(sizes) - 1):
            layers += [nn.Linear(sizes[i], sizes[i + 1], bias=(i > 0)), nn.ReLU()]
        layers += [nn.Linear(sizes[-1], 3), nn.Tanh()]
        self.decoder = nn.Sequential(*layers)

    def reset_parameters(self) -> None:
        for module in self.modules():
            if module is not self and hasattr(module, "reset_parameters"):
                module.reset_parameters()

    def forward(self, x: Tensor, reference: bool = False) -> Tensor:
        features = []
        h = x
        for conv in self.convs:
            h = conv.forward_reference(h) if reference else conv(h)
            features.append(h)
        concat = torch.cat(features, dim=-1)
        last = self.last_conv.forward_reference if reference else self.last_conv
        embedding = last(concat, graph_features=features[-1])
        return self.decoder(embedding)


class IterativePFN(nn.Module):
    r"""IterativePFN: :math:`x^{(t)} = x^{(t-1)} + d^{(t)}` for :math:`t = 1..T`.

    Each of the T IterationModules has its own weights and filters the output of the
    previous one; the network output is :math:`x^{(T)}`.

    Args:
        config: a :class:`ModelConfig`, or None for the paper's network.
        **overrides: field overrides of the config (e.g. ``num_modules=8``).

    Shapes:
        - input: ``(B, N, 3)`` noisy patches, centred on their seeds
        - output: ``(B, N, 3)`` filtered patches, or with ``return_all=True`` a list of the
          T intermediate patches :math:`x^{(1)}, ..., x^{(T)}`
    """

    def __init__(self, config: ModelConfig | None = None, **overrides):
        super().__init__()
        config = config or PRESETS["paper"]
        if overrides:
            config = ModelConfig(**{**config.to_dict(), **overrides})
        self.config = config
        self.iteration_modules = nn.ModuleList(IterationModule(config) for _ in range(config.num_modules))

    def reset_parameters(self) -> None:
        for module in self.modules():
            if module is not self and hasattr(module, "reset_parameters"):
                module.reset_parameters()

    def forward(self, x: Tensor, return_all: bool = False, reference: bool = False):
        if x.dim() != 3 or x.shape[-1] != 3:
            raise ValueError(f"expected patches of shape (B, N, 3), got {tuple(x.shape)}")
        outputs = []
        for module in self.iteration_modules:
            x = x + module(x, reference=reference)
            outputs.append(x)
        return outputs if return_all else x

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def fuse(self, chunk_bytes: int | None = None):
        """An inference-only :class:`~ipfn_fast.nn.fast.FastIterativePFN` snapshot of this
        network (BatchNorm folded with the running statistics, split edge Linear, chunked
        edge max). Same outputs as ``forward`` in eval mode, up to float rounding."""
        from ipfn_fast.nn.fast import DEFAULT_CHUNK_BYTES, FastIterativePFN

        return FastIterativePFN(self, chunk_bytes or DEFAULT_CHUNK_BYTES)

    def extra_repr(self) -> str:
        c = self.config
        return (f"preset={c.preset!r}, num_modules={c.num_modules}, k={c.k}, "
                f"encoder={c.encoder_widths}, embed={c.embed_dim}, decoder={c.decoder_widths}, "
                f"params={self.num_parameters():,}")

