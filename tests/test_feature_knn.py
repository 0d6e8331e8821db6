"""ipfn_fast.ops.feature_knn (the fused feature-space kNN kernel) against float64 brute force
and against the network's reference graph, ipfn_fast.nn.layers.knn_graph."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from ipfn_fast import _core, ops
from ipfn_fast.nn.layers import knn_graph


def sq_dists64(x: np.ndarray) -> np.ndarray:
    """(B, N, N) float64 squared distances (the expansion is exact enough in float64)."""
    x = x.astype(np.float64)
    sq = (x * x).sum(-1)
    d = sq[:, :, None] + sq[:, None, :] - 2.0 * x @ x.transpose(0, 2, 1)
    return np.maximum(d, 0.0)


def brute(x: np.ndarray, k: int) -> np.ndarray:
    """(distance, index) order over the other points, exact for grid data."""
    x64 = x.astype(np.float64)
    d = ((x64[:, :, None, :] - x64[:, None, :, :]) ** 2).sum(-1)
    n = x.shape[1]
    d[:, np.arange(n), np.arange(n)] = np.inf
    # lexsort: last key is primary; a stable argsort on distance keeps index order on ties.
    return np.argsort(d, axis=-1, kind="stable")[..., :k]


def tolerance(x: np.ndarray) -> float:
    """Float32 rounding of |f_j|^2 - 2 f_i . f_j, with room to spare."""
    scale = float((x.astype(np.float64) ** 2).sum(-1).max())
    return 4.0 * (x.shape[-1] + 4) * np.finfo(np.float32).eps * max(scale, 1e-30)


def check_near(x: np.ndarray, idx: np.ndarray, k: int) -> None:
    """Valid graph whose sorted distances are the exact k smallest up to float32 rounding:
    the neighbour sets are the exact ones except between near-equal distances."""
    b, n, _ = x.shape
    assert idx.shape == (b, n, k) and idx.dtype == np.int64
    assert ((idx >= 0) & (idx < n)).all()
    assert not (idx == np.arange(n)[None, :, None]).any(), "a point is its own neighbour"
    srt = np.sort(idx, axis=-1)
    assert not (srt[..., 1:] == srt[..., :-1]).any(), "a neighbour listed twice"
    d = sq_dists64(x)
    d[:, np.arange(n), np.arange(n)] = np.inf
    got = np.take_along_axis(d, idx, axis=-1)
    want = np.sort(d, axis=-1)[..., :k]
    tol = tolerance(x)
    assert (np.diff(got, axis=-1) >= -tol).all(), "not sorted nearest first"
    np.testing.assert_allclose(np.sort(got, axis=-1), want, rtol=0, atol=tol)


def features(b: int, n: int, f: int, seed: int = 0) -> np.ndarray:
    """Network-like features: a 3-D patch lifted by a random ReLU layer (a common offset,
    structure at several scales), plus noise."""
    rng = np.random.default_rng(seed)
    pts = rng.standard_normal((b, n, 3))
    w = rng.standard_normal((3, f))
    h = np.maximum(pts @ w + 0.5, 0.0) + 0.05 * rng.standard_normal((b, n, f))
    return h.astype(np.float32)


@pytest.mark.parametrize(("f", "k"), [(16, 16), (32, 16), (64, 16), (48, 32), (144, 32), (1, 8)])
def test_matches_float64_brute_force(f, k):
    x = features(2, 1000, f, seed=f)
    check_near(x, ops.feature_knn(x, k), k)


@pytest.mark.parametrize(("f", "k"), [(16, 16), (64, 16), (144, 32)])
def test_same_sets_as_knn_graph(f, k):
    x = features(3, 1000, f, seed=100 + f)
    ours = ops.feature_knn(x, k)
    ref = knn_graph(torch.from_numpy(x), k).numpy()
    check_near(x, ref, k)  # the reference itself is only exact up to float32 rounding
    same = (np.sort(ours, axis=-1) == np.sort(ref, axis=-1)).all(-1)
    # Sets differ only at near-ties (both graphs pass check_near): a rare event.
    assert same.mean() > 0.99, f"{(~same).sum()} of {same.size} rows differ"


@pytest.mark.parametrize("f", [1, 3, 17, 64])
def test_grid_values_exact_with_ties_to_lower_index(f):
    # Coarse grid values: duplicates and exact distance ties everywhere; every score is
    # exact in float32, so the order is the float64 (distance, index) order itself.
    rng = np.random.default_rng(f)
    x = (rng.integers(-2, 3, size=(2, 150, f)) * 0.25).astype(np.float32)
    for k in (1, 7, 149):
        np.testing.assert_array_equal(ops.feature_knn(x, k), brute(x, k))


def test_duplicates_count_as_neighbours():
    x = np.ones((1, 40, 8), np.float32)
    got = ops.feature_knn(x, 5)
    want = np.array([[j for j in range(40) if j != i][:5] for i in range(40)])
    np.testing.assert_array_equal(got[0], want)


def test_small_patches_and_k_n_minus_1():
    np.testing.assert_array_equal(ops.feature_knn(np.array([[[0.0], [1.0]]]), 1), [[[1], [0]]])
    x = features(2, 37, 5, seed=3)
    check_near(x, ops.feature_knn(x, 36), 36)


def test_nan_ranks_last():
    x = features(1, 80, 16, seed=4)
    x[0, 9, 3] = np.nan
    got = ops.feature_knn(x, 79)[0]
    others = np.arange(80) != 9
    assert (got[others, -1] == 9).all()
    np.testing.assert_array_equal(got[9], np.delete(np.arange(80), 9))


def test_threads_give_identical_results():
    x = features(8, 1000, 32, seed=5)
    one = ops.feature_knn(x, 16, num_threads=1)
    for threads in (-1, 0, 2, 3):
        np.testing.assert_array_equal(ops.feature_knn(x, 16, num_threads=threads), one)


def test_accepts_torch_and_other_layouts():
    x = features(2, 200, 24, seed=6)
    want = ops.feature_knn(x, 10)
    np.testing.assert_array_equal(ops.feature_knn(torch.from_numpy(x), 10), want)
    np.testing.assert_array_equal(ops.feature_knn(np.asfortranarray(x), 10), want)
    wide = np.zeros((2, 200, 48), np.float32)
    wide[..., ::2] = x
    np.testing.assert_array_equal(ops.feature_knn(wide[..., ::2], 10), want)
    # float64 input is rounded to float32 first.
    np.testing.assert_array_equal(ops.feature_knn(x.astype(np.float64), 10), want)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.zeros((2, 10, 3)), 0), r"k must be between 1 and the number of other points.*\(9\), got 0"),
        ((np.zeros((2, 10, 3)), 10), r"k must be between 1 .*got 10"),
        ((np.zeros((2, 10, 3)), True), r"k must be an integer"),
        ((np.zeros((2, 10, 3)), 2.5), r"k must be an integer"),
        ((np.zeros((2, 1, 3)), 1), r"k must be between 1 .*\(0\), got 1"),
        ((np.zeros((10, 3)), 1), r"features must have shape \(B, N, F\), got \(10, 3\)"),
        ((np.zeros((2, 0, 3)), 1), r"features must not be empty"),
        ((np.zeros((2, 10, 3), complex), 1), r"features must be a real numeric array"),
        (("abc", 1), r"features must"),
    ],
)
def test_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        ops.feature_knn(*args)


def test_bad_num_threads():
    with pytest.raises(ValueError, match="num_threads"):
        ops.feature_knn(np.zeros((1, 5, 2)), 2, num_threads=-2)


def test_core_checks_its_arguments():
    x = np.zeros((2, 10, 3), np.float32)
    for k in (0, -1, 10):
        with pytest.raises(ValueError, match=f"k must be between 1 .*got {k}"):
            _core.feature_knn(x, k)
    with pytest.raises(ValueError, match="features must be a non-empty"):
        _core.feature_knn(np.zeros((0, 10, 3), np.float32), 1)
    with pytest.raises(ValueError, match="features must be C-contiguous"):
        _core.feature_knn(np.zeros((2, 10, 6), np.float32)[..., ::2], 1)
    with pytest.raises(TypeError, match="features"):
        _core.feature_knn(np.zeros((2, 10, 3)), 1)
