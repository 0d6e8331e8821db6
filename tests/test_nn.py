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


def small_moves(model: IterativePFN, factor: float = 0.01) -> IterativePFN:
    """Scale the last decoder Linear of every module so that a random network moves points
    as little as a trained one (a percent of the patch): then a rounding difference of 1e-6
    cannot flip the kNN graph of a later module, which a random network's moves of the
    patch's size would do."""
    with torch.no_grad():
        for module in model.iteration_modules:
            last = [m for m in module.decoder if isinstance(m, torch.nn.Linear)][-1]
            last.weight.mul_(factor)
            last.bias.mul_(factor)
    return model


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
    # The patch frame: files written before it existed load as "none" (the shipped v0.1
    # and v0.2 weights); an unknown frame is refused by name.
    legacy = {key: value for key, value in config.to_dict().items() if key != "frame"}
    assert ModelConfig.from_dict(legacy).frame == "none"
    assert ModelConfig.from_dict({**legacy, "frame": "pca"}).frame == "pca"
    with pytest.raises(ValueError, match="frame must be one of"):
        ModelConfig(frame="normal")
    # The noise conditioning likewise: older files load without it; a non-bool is refused.
    legacy = {key: value for key, value in config.to_dict().items() if key != "noise_input"}
    assert ModelConfig.from_dict(legacy).noise_input is False
    with pytest.raises(ValueError, match="noise_input must be True or False"):
        ModelConfig(noise_input="yes")
    with pytest.raises(ValueError, match="noise_input_max must be None or a positive number"):
        ModelConfig(noise_input=True, noise_input_max=-0.01)


def test_noise_conditioning_starts_as_the_identity_and_is_fused_exactly():
    """A noise-conditioned network (noise_input) is at its start the same function as the
    network without it, initialised alike (its maps are zero and draw no random numbers);
    once trained its output depends on the noise it is told, the fused network computes the
    same, and the noise argument is required where it is used and refused elsewhere."""
    plain = small_moves(make_model("lite", k=8))
    conditioned = small_moves(make_model("lite", k=8, noise_input=True))
    for name, tensor in plain.state_dict().items():
        assert torch.equal(tensor, conditioned.state_dict()[name]), name
    x = real_patch(300).repeat(2, 1, 1)
    noise = torch.tensor([0.005, 0.02])
    with torch.no_grad():
        assert torch.equal(conditioned(x, noise=noise), plain(x))
        for module in conditioned.iteration_modules:
            film = module.noise_film
            film.scale.copy_(0.3 * torch.randn_like(film.scale))
            film.shift.copy_(torch.randn_like(film.shift))
        out = conditioned(x, noise=noise)
        assert (out[0] - out[1]).abs().max() > 1e-3  # the same patch, told two noise levels
        reference = conditioned(x, noise=noise, reference=True)
    fused = conditioned.fuse()
    torch.testing.assert_close(fused(x, noise=noise), reference, atol=1e-5, rtol=0)
    torch.testing.assert_close(fused.with_precision(torch.bfloat16)(x, noise=noise), reference,
                               atol=0.03, rtol=0)
    # (the features: a clean patch is finite, log(0.05) below a just noisy one)
    from ipfn_fast.nn.model import noise_features

    phi = noise_features(torch.tensor([0.0, 0.0005, 0.01]))
    assert torch.isfinite(phi).all() and phi[0, 0] < phi[1, 0] < phi[2, 0] == pytest.approx(0.0488, abs=1e-3)
    for net in (conditioned, fused):
        with pytest.raises(ValueError, match="pass noise"):
            net(x)
        with pytest.raises(ValueError, match=r"noise must have shape \(2,\)"):
            net(x, noise=torch.tensor([0.01]))
    for net in (plain, plain.fuse()):
        with pytest.raises(ValueError, match="does not take it"):
            net(x, noise=noise)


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


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_fast_edge_layers_equal_the_literal_edge_mlp(dtype, mode):
    """``forward`` computes the first edge layer without storing the edge sums and takes
    the edge max before the second BatchNorm (in float32 on the CPU through the Rust core's
    passes, in float64 through PyTorch ops): the same outputs, gradients and running
    statistics as the literal formula, channels of negative scale included."""
    import copy

    torch.manual_seed(0)
    conv = randomize_batch_norm(DynamicEdgeConv(6, 10, k=5)).to(dtype)
    with torch.no_grad():
        conv.edge2_norm.weight[::2] *= -1  # decreasing channels take the min of z
    x = torch.randn(3, 40, 6, dtype=dtype, requires_grad=True)
    a, b = copy.deepcopy(conv), copy.deepcopy(conv)
    getattr(a, mode)()
    getattr(b, mode)()
    ya, yb = a(x), b.forward_reference(x)
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    torch.testing.assert_close(ya, yb, rtol=0, atol=tol * yb.abs().max().item())
    ga = torch.autograd.grad(ya.pow(3).sum(), [x, *a.parameters()])
    gb = torch.autograd.grad(yb.pow(3).sum(), [x, *b.parameters()])
    for got, want in zip(ga, gb, strict=True):
        # The Linear biases before a training-mode BatchNorm have a zero gradient: compare
        # every gradient at the scale of the largest one.
        torch.testing.assert_close(got, want, rtol=0, atol=tol * gb[0].abs().max().item())
    for norm in ("edge1_norm", "edge2_norm"):
        for name in ("running_mean", "running_var", "num_batches_tracked"):
            torch.testing.assert_close(getattr(getattr(a, norm), name),
                                       getattr(getattr(b, norm), name), rtol=0, atol=1e-6)
        assert int(getattr(a, norm).num_batches_tracked) == (1 if mode == "train" else 0)


def test_max_before_batch_norm_in_bf16_is_as_close_as_the_literal_head():
    """Under bf16 autocast the fast head is as close to the float32 result as the literal
    bf16 head: outputs within 20 %; gradients within 50 %, since bf16 values often tie
    for the max, and the literal head splits the gradient among the tied edges where the
    fast one gives it to the first (measured: 8.6 % against 6.4 % of the gradient's norm)."""
    import copy

    torch.manual_seed(1)
    conv = randomize_batch_norm(DynamicEdgeConv(16, 32, k=8)).train()
    x = torch.randn(2, 100, 16, requires_grad=True)
    exact = conv.forward_reference(x)
    grad_exact = torch.autograd.grad(exact.pow(3).sum(), [x])[0]
    errors = []
    for fast in (True, False):
        model = copy.deepcopy(conv)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = model(x) if fast else model.forward_reference(x)
        grad = torch.autograd.grad(y.float().pow(3).sum(), [x])[0]
        errors.append(((y.float() - exact).norm() / exact.norm(),
                       (grad - grad_exact).norm() / grad_exact.norm()))
    (fast_y, fast_g), (lit_y, lit_g) = errors
    assert fast_y < 1.2 * lit_y + 1e-4 and fast_g < 1.5 * lit_g + 1e-3
    assert fast_y < 0.02 and fast_g < 0.15


def test_training_step_with_rust_passes_matches_pytorch_ops():
    """A whole network in training mode, float32: the Rust edge passes (the CPU default) and
    the PyTorch ops of ``pytorch_edge_ops`` (the GPU path, and the bench's baseline) give
    the same output, gradients and BatchNorm statistics."""
    import copy

    from ipfn_fast.nn.layers import pytorch_edge_ops

    torch.manual_seed(2)
    model = small_moves(IterativePFN(config_from_preset(
        "lite", k=8, encoder_widths=(8, 16), embed_dim=32, decoder_widths=(16,)))).train()
    x = torch.cat([real_patch(300, seed=3), real_patch(300, seed=4)])
    a, b = copy.deepcopy(model), copy.deepcopy(model)
    ya = a(x)
    with pytorch_edge_ops():
        yb = b(x)
    torch.testing.assert_close(ya, yb, rtol=0, atol=1e-5)
    ga = torch.autograd.grad((ya - x).pow(2).sum(), list(a.parameters()))
    with pytorch_edge_ops():
        gb = torch.autograd.grad((yb - x).pow(2).sum(), list(b.parameters()))
    scale = max(g.abs().max().item() for g in gb)
    for got, want in zip(ga, gb, strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-4 * scale)
    for (name, ta), (_, tb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        torch.testing.assert_close(ta, tb, rtol=0, atol=1e-5, msg=name)


def test_edge_max_kernels_name_their_bad_arguments():
    from ipfn_fast import _core

    z = np.zeros((40, 4), np.float32)
    top, arg = np.zeros((10, 4), np.float32), np.zeros((10, 4), np.uint8)
    with pytest.raises(ValueError, match="z must be"):
        _core.edge_max_stats(z, 3, top, arg)
    with pytest.raises(ValueError, match="arg must have C"):
        _core.edge_max_stats(z, 4, top, np.zeros((10, 3), np.uint8))
    grad = np.zeros_like(z)
    with pytest.raises(ValueError, match="b must have C"):
        _core.edge_max_backward(z, arg, np.zeros(4, np.float32), np.zeros(3, np.float32),
                                top, 4, grad)
    with pytest.raises(ValueError, match="both be float32"):
        _core.edge_max_backward(z, arg, np.zeros(4, np.float32), np.zeros(4, np.float32),
                                top, 4, grad.view(np.int16)[:, :4].copy())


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


def test_widening_keeps_the_function_in_training_and_eval_mode():
    """Net2WiderNet: a wider network made from a narrower one computes the same moves
    (copies scaled so that the feature-space kNN graphs stay the same), and its copies of
    one channel get different gradients (else they would stay copies forever)."""
    import copy

    from ipfn_fast.nn.widen import can_widen, widen

    torch.manual_seed(0)
    narrow = small_moves(IterativePFN(config_from_preset(
        "lite", k=8, encoder_widths=(8, 16), embed_dim=32, decoder_widths=(16,))))
    narrow.train()  # a few steps of BatchNorm statistics, so eval mode is not the identity
    for seed in range(3):
        narrow(torch.cat([real_patch(200, seed=seed), real_patch(200, seed=seed + 10)]))
    wide_config = config_from_preset("lite", k=8, encoder_widths=(8, 24), embed_dim=48,
                                     decoder_widths=(24,))
    assert can_widen(narrow.config, wide_config) is None
    wide = widen(narrow, wide_config, seed=3)
    assert wide.num_parameters() > 1.5 * narrow.num_parameters()
    x = torch.cat([real_patch(200, seed=20), real_patch(200, seed=21)])
    for mode in ("train", "eval"):
        a, b = copy.deepcopy(narrow), copy.deepcopy(wide)
        getattr(a, mode)()
        getattr(b, mode)()
        with torch.no_grad():
            ya, yb = a(x), b(x)
        move = (ya - x).norm(dim=-1).mean()
        assert move > 1e-4, mode
        assert (ya - yb).norm(dim=-1).max() < 1e-3 * move, mode  # float32 rounding
    # Channels 16..23 of the second layer copy some of its channels 0..15: the rows of
    # their incoming weights must get gradients different from the originals' rows.
    b = copy.deepcopy(wide).train()
    b(x).pow(2).sum().backward()
    rows = b.iteration_modules[0].convs[1].node.linear.weight.grad  # (24, 8)
    live = rows[rows.norm(dim=1) > 0]
    assert len(live) >= 16
    assert torch.cdist(live, live).fill_diagonal_(1.0).min() > 1e-6 * live.norm(dim=1).max()
    bad = config_from_preset("lite", k=12, encoder_widths=(8, 24), embed_dim=48,
                             decoder_widths=(24,))
    assert "k" in can_widen(narrow.config, bad)
    with pytest.raises(ValueError, match="cannot widen"):
        widen(narrow, bad)
    with pytest.raises(ValueError, match="cannot widen"):
        widen(wide, narrow.config)
