"""IterativePFN network: sizes, configs, and the fast inference path against the formulas."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from ipfn_fast import ops
from ipfn_fast.nn import PRESETS, DynamicEdgeConv, IterativePFN, ModelConfig, config_from_preset
from ipfn_fast.nn.fast import FastIterativePFN, fast_graph, fold_batch_norm
from ipfn_fast.nn.layers import knn_graph


def randomize_batch_norm(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Non-trivial running statistics and affine parameters, so folding is really tested."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                c = module.num_features
                module.running_mean.copy_(torch.rand(c, generator=gen) * 0.6 - 0.3)
                module.running_var.copy_(torch.rand(c, generator=gen) * 1.5 + 0.5)
                module.weight.copy_(torch.rand(c, generator=gen) + 0.5)
                module.bias.copy_(torch.rand(c, generator=gen) * 0.4 - 0.2)
    return model.eval()


def make_model(preset: str, seed: int = 0, **overrides) -> IterativePFN:
    torch.manual_seed(seed)
    return randomize_batch_norm(IterativePFN(config_from_preset(preset, **overrides)), seed)


def real_patch(num_points: int = 1000, noise: float = 0.01, seed: int = 0) -> torch.Tensor:
    """The ``num_points`` nearest neighbours of point 0 of a noisy sampled surface (a procedural
    torus), seed-centred, in unit-sphere units: what the pipeline feeds the network."""
    mesh = trimesh.creation.torus(1.0, 0.4, major_sections=64, minor_sections=32)
    pts, _ = trimesh.sample.sample_surface(mesh, 4 * num_points, seed=seed)
    pts = np.asarray(pts)
    pts = pts - (pts.max(0) + pts.min(0)) / 2
    pts /= np.linalg.norm(pts, axis=1).max()
    noisy = pts + noise * np.random.default_rng(seed).standard_normal(pts.shape)
    order = np.argsort(((noisy - noisy[0]) ** 2).sum(1), kind="stable")[:num_points]
    return torch.tensor(noisy[order] - noisy[0], dtype=torch.float32)[None]


# --- sizes and configuration -------------------------------------------------------------

def test_paper_size_is_about_3_2_million():
    model = IterativePFN()
    assert model.config.num_modules == 4
    assert abs(model.num_parameters() - 3.2e6) / 3.2e6 < 0.01
    assert model.num_parameters() == 3_195_788


def test_dpfn_has_one_module_six_edgeconvs_and_the_paper_size():
    dpfn = IterativePFN(PRESETS["dpfn"])
    assert dpfn.config.num_modules == 1
    module = dpfn.iteration_modules[0]
    assert len(module.convs) + 1 == 6
    paper = IterativePFN(PRESETS["paper"]).num_parameters()
    assert abs(dpfn.num_parameters() - paper) / paper < 0.01


def test_medium_lies_between_lite_and_paper():
    sizes = [IterativePFN(PRESETS[p]).num_parameters() for p in ("lite", "medium", "paper")]
    assert sizes[0] < sizes[1] < sizes[2]
    assert PRESETS["medium"].k == PRESETS["paper"].k == 32


def test_lite_is_much_smaller():
    lite = IterativePFN(PRESETS["lite"])
    assert lite.config.num_modules == 4
    assert lite.num_parameters() < 0.15 * IterativePFN().num_parameters()


@pytest.mark.parametrize("num_modules", [1, 2, 4, 8, 12])
def test_number_of_iteration_modules(num_modules):
    model = IterativePFN(config_from_preset("lite", num_modules=num_modules))
    assert len(model.iteration_modules) == num_modules
    x = torch.randn(1, 40, 3)
    outs = model.eval()(x, return_all=True)
    assert len(outs) == num_modules and all(o.shape == x.shape for o in outs)


def test_config_round_trip_and_validation():
    config = config_from_preset("paper", k=16)
    assert config.k == 16 and config.preset == "paper"
    assert ModelConfig.from_dict(config.to_dict()) == config
    data = config.to_dict()
    data["encoder_widths"] = list(data["encoder_widths"])  # as JSON gives it back
    assert ModelConfig.from_dict(data) == config
    with pytest.raises(ValueError, match="unknown model config keys"):
        ModelConfig.from_dict({**config.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="unknown preset"):
        config_from_preset("huge")
    with pytest.raises(ValueError, match="num_modules"):
        ModelConfig(num_modules=0)


def test_paper_architecture_matches_spec():
    module = IterativePFN().iteration_modules[0]
    assert [(c.in_channels, c.out_channels, c.k) for c in module.convs] == [
        (3, 16, 32), (16, 48, 32), (48, 144, 32)]
    last = module.last_conv
    assert (last.in_channels, last.out_channels) == (16 + 48 + 144, 512)
    assert last.edge1.in_features == 2 * 208
    linears = [m for m in module.decoder if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(512, 256), (256, 128), (128, 3)]
    assert linears[0].bias is None and linears[1].bias is not None
    assert isinstance(module.decoder[-1], torch.nn.Tanh)


def test_repr_and_reset_parameters():
    model = IterativePFN(PRESETS["lite"])
    text = repr(model)
    assert "preset='lite'" in text and "params=" in text and "aggr=max" in text
    before = model.iteration_modules[0].convs[0].edge1.weight.clone()
    torch.manual_seed(123)
    model.reset_parameters()
    assert not torch.equal(before, model.iteration_modules[0].convs[0].edge1.weight)


def test_forward_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        IterativePFN(PRESETS["lite"])(torch.randn(10, 3))
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        make_model("lite").fuse()(torch.randn(1, 10, 2))


# --- building blocks ---------------------------------------------------------------------

def test_knn_graph_matches_brute_force_distances():
    gen = torch.Generator().manual_seed(1)
    feats = torch.randn(2, 60, 5, generator=gen, dtype=torch.float64)
    index = knn_graph(feats, 7)
    dist = torch.cdist(feats, feats)
    dist.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    expected = dist.sort(dim=-1).values[..., :7]
    got = dist.gather(2, index)
    torch.testing.assert_close(got, expected)
    assert not (index == torch.arange(60).view(1, 60, 1)).any()
    with pytest.raises(ValueError, match="k must be"):
        knn_graph(feats, 60)


@pytest.mark.parametrize("dim", [3, 24])
def test_fast_graph_gives_the_nearest_set(dim):
    feats = torch.randn(2, 80, dim, generator=torch.Generator().manual_seed(dim))
    got = fast_graph(feats, 9)
    dist = torch.cdist(feats.double(), feats.double())
    dist.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    torch.testing.assert_close(dist.gather(2, got).sort(-1).values,
                               dist.sort(-1).values[..., :9])
    assert not (got == torch.arange(80).view(1, 80, 1)).any()


def test_split_edge_linear_equals_concat_formula():
    conv = randomize_batch_norm(DynamicEdgeConv(6, 10, k=5)).double()
    x = torch.randn(3, 30, 6, dtype=torch.float64)
    torch.testing.assert_close(conv(x), conv.forward_reference(x), rtol=0, atol=1e-12)


def test_fold_batch_norm_is_exact():
    linear = torch.nn.Linear(7, 5).double()
    norm = randomize_batch_norm(torch.nn.BatchNorm1d(5)).double()
    weight, bias = fold_batch_norm(linear.weight, linear.bias, norm)
    x = torch.randn(20, 7, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(x @ weight.T + bias, norm(linear(x)), rtol=0, atol=1e-12)


# --- fast path against the reference -----------------------------------------------------

@pytest.fixture
def one_torch_thread():
    """The fused layers chunk their edges only with one torch thread (as denoise runs them)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.mark.parametrize("chunked", [True, False])
@pytest.mark.parametrize("preset", ["lite", "medium", "paper", "dpfn"])
def test_fast_path_equals_reference_in_float64(preset, chunked, request):
    """Exact algebra: in float64 the fused network is the formula, to rounding (1e-10)."""
    if chunked:
        request.getfixturevalue("one_torch_thread")
    model = make_model(preset).double()
    fast = model.fuse(chunk_bytes=1 << 16)  # small chunks: many rounds of the chunk loop
    x = 0.1 * torch.randn(2, 80, 3, dtype=torch.float64)
    with torch.inference_mode():
        expected = model(x, reference=True, return_all=True)
        got = fast(x, return_all=True)
    for e, g in zip(expected, got, strict=True):
        torch.testing.assert_close(g, e, rtol=0, atol=1e-10)


def test_fast_path_matches_reference_float32_random_input():
    model = make_model("lite", seed=3)
    x = 0.1 * torch.randn(2, 400, 3, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        diff = (model.fuse()(x) - model(x, reference=True)).abs().max().item()
    assert diff < 1e-4


@pytest.mark.parametrize("preset,overrides", [("lite", {}), ("paper", {"num_modules": 1})])
def test_fast_path_matches_reference_on_a_real_cloud(preset, overrides):
    """A 1000-point patch of a sampled mesh with 1 % noise, float32 as in production.

    Float32 rounding alone differs between the paths at ~1e-7 in the features, which can swap
    a near-tied k-th neighbour in a deep layer; the bound below (1e-4 at unit-sphere scale)
    holds with these inputs and is the same size as the float32 reference's own error
    against float64."""
    model = make_model(preset, seed=1, **overrides)
    patch = real_patch()
    with torch.inference_mode():
        diff = (model.fuse()(patch) - model(patch, reference=True)).abs().max().item()
    assert diff < 1e-4


def test_fast_path_accepts_rust_first_layer_graph():
    model = make_model("lite", seed=2)
    fast = model.fuse()
    x = 0.1 * torch.randn(3, 200, 3, generator=torch.Generator().manual_seed(2))
    first = torch.from_numpy(ops.batched_knn(x.numpy(), model.config.k))
    torch.testing.assert_close(fast(x, first_index=first), fast(x), rtol=0, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("chunk_bytes", [1 << 12, 1 << 22])
def test_rust_edge_kernels_are_bit_identical_to_torch_ops(dtype, chunk_bytes, one_torch_thread):
    """The CPU path (Rust gather+add+ReLU and max+bias+ReLU+node kernels around the matmul)
    against the PyTorch formulation, every layer shape of lite, in one chunk and in many."""
    fast = make_model("lite", seed=4).fuse(chunk_bytes=chunk_bytes).with_precision(dtype)
    gen = torch.Generator().manual_seed(4)
    module = fast.iteration_modules[0]
    for conv in [*module.convs, module.last_conv]:
        x = torch.randn(3, 300, conv.in_channels, generator=gen).to(conv.point_weight_t.dtype)
        index = fast_graph(x.float(), conv.k)
        with torch.inference_mode():
            per_point = torch.addmm(conv.point_bias, x.reshape(-1, conv.in_channels),
                                    conv.point_weight_t)
            got, want = conv.edges_rust(per_point, index), conv.edges_torch(per_point, index)
        assert got.dtype == want.dtype == conv.point_weight_t.dtype
        assert torch.equal(got, want), (conv.in_channels, conv.out_channels)


@pytest.mark.parametrize("preset", ["lite", "paper"])
def test_one_kernel_bf16_edges_match_the_three_kernel_path(preset, one_torch_thread):
    """``edge_conv_bf16`` (AMX tiles / AVX512-BF16 / portable, whichever this CPU has) against
    ``edge_relu`` + ``torch.mm`` + ``edge_max`` on every bf16 layer of the preset: the same
    rounding points, so only the dot products' float32 order differs (a bf16 step at most,
    on a small share of values)."""
    from ipfn_fast import _core

    fast = make_model(preset, seed=5).fuse().with_precision(torch.bfloat16)
    gen = torch.Generator().manual_seed(5)
    module = fast.iteration_modules[0]
    for conv in [*module.convs[1:], module.last_conv]:
        x = torch.randn(2, 200, conv.in_channels, generator=gen).to(torch.bfloat16)
        index = fast_graph(x.float(), conv.k)
        with torch.inference_mode():
            per_point = torch.addmm(conv.point_bias, x.reshape(-1, conv.in_channels),
                                    conv.point_weight_t)
            got, want = conv.edges_fused(per_point, index), conv.edges_rust(per_point, index)
        where = (conv.out_channels, _core.fused_path(conv.out_channels, conv.k))
        assert got.dtype == torch.bfloat16 and got.shape == want.shape, where
        g, w = got.float(), want.float()
        # One bf16 step (2^-8 relative) of the larger value, for sums landing on the other
        # side of a rounding boundary; anything more is a wrong product.
        step = torch.maximum(g.abs(), w.abs()) * 2.0 ** -7 + 1e-6
        assert bool(((g - w).abs() <= step).all()), where
        assert (g != w).float().mean().item() < 0.02, where


def test_one_kernel_bf16_edges_reject_bad_arguments():
    from ipfn_fast import _core

    i16 = np.int16
    pp, out = np.zeros((20, 48), i16), np.zeros((20, 16), i16)  # 2 patches of 10, F' = 16
    packed, bias, index = np.zeros((8, 32), i16), np.zeros(16, i16), np.zeros((20, 4), np.int64)
    _core.edge_conv_bf16(pp, index, packed, bias, 10, out)
    with pytest.raises(ValueError, match="index must lie in"):
        _core.edge_conv_bf16(pp, index + 10, packed, bias, 10, out)
    with pytest.raises(ValueError, match="packed must have shape"):
        _core.edge_conv_bf16(pp, index, np.zeros((16, 16), i16), bias, 10, out)
    with pytest.raises(ValueError, match="whole number of patches"):
        _core.edge_conv_bf16(pp, index, packed, bias, 7, out)
    with pytest.raises(ValueError, match="out must have F = 16"):
        _core.edge_conv_bf16(pp, index, packed, bias, 10, np.zeros((20, 8), i16))
    with pytest.raises(TypeError):  # float32 arrays are not bf16 bit patterns
        _core.edge_conv_bf16(pp.astype(np.float32), index, packed, bias, 10, out)
    assert _core.fused_path(6, 3) == "portable"
    assert _core.fused_path(128, 16) in ("amx", "avx512bf16", "portable")


def test_rust_edge_kernels_reject_bad_arguments():
    from ipfn_fast import _core

    pp = np.zeros((20, 12), np.float32)  # 2 patches of 10 points, F' = 4
    index = np.zeros((20, 3), np.int64)
    edges = np.zeros((60, 4), np.float32)
    with pytest.raises(ValueError, match="index must lie in"):
        _core.edge_relu(pp, index + 10, 10, 0, 20, edges)
    with pytest.raises(ValueError, match="stop"):
        _core.edge_relu(pp, index, 10, 0, 21, edges)
    with pytest.raises(ValueError, match="edges must have F = 4"):
        _core.edge_relu(pp, index, 10, 0, 20, np.zeros((60, 5), np.float32))
    with pytest.raises(ValueError, match="all be float32 or all bfloat16"):
        _core.edge_relu(pp, index, 10, 0, 20, edges.astype(np.int16))
    with pytest.raises(ValueError, match="3 F columns"):
        _core.edge_relu(np.zeros((20, 13), np.float32), index, 10, 0, 20, edges)
    out = np.zeros((20, 4), np.float32)
    with pytest.raises(ValueError, match="bias must have F = 4"):
        _core.edge_max(edges, pp, np.zeros(3, np.float32), 3, 10, 0, 20, out)
    with pytest.raises(ValueError, match="product must hold"):
        _core.edge_max(edges[:30], pp, np.zeros(4, np.float32), 3, 10, 0, 20, out)


def test_fuse_is_a_snapshot_and_inference_only():
    model = make_model("lite")
    fast = model.fuse()
    assert isinstance(fast, FastIterativePFN)
    assert FastIterativePFN.from_model(fast) is fast
    x = 0.1 * torch.randn(1, 100, 3)
    before = fast(x)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    torch.testing.assert_close(fast(x), before, rtol=0, atol=0)
    assert not fast(x).requires_grad
    assert "fused" in repr(fast)


def test_training_gradients_flow_through_the_chain():
    model = IterativePFN(PRESETS["lite"]).train()
    x = 0.1 * torch.randn(2, 50, 3)
    outs = model(x, return_all=True)
    sum(o.square().sum() for o in outs).backward()
    assert model.iteration_modules[0].convs[0].edge1.weight.grad is not None
