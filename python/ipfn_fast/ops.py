"""Point-cloud kernels of IterativePFN: KD-tree kNN, FPS, patches, weights, stitching.

Validated wrappers over the Rust core (`ipfn_fast._core`). Every function accepts numpy
arrays or CPU torch tensors of any real dtype and memory order, coerces them to C-contiguous
float32 (indices to int64) without modifying the input, and returns numpy arrays. Bad input
raises ``ValueError`` naming the argument. ``num_threads``: -1 = all cores, 0 or 1 = serial.
Neighbours are sorted by ``(squared distance, index)``, so results are deterministic.
"""

from __future__ import annotations

import operator
from typing import Any

import numpy as np

from ipfn_fast import _core

__all__ = [
    "KDTree",
    "batched_knn",
    "build_patches",
    "farthest_point_sampling",
    "feature_knn",
    "knn",
    "nearest",
    "patch_weights",
    "stitch",
]


def _to_numpy(x: Any, name: str) -> np.ndarray:
    """The library's one array coercion: numpy arrays, CPU or GPU torch tensors (without
    importing torch), lists -> a numpy array (no copy when none is needed). Every public
    entry point (the kernels here, ``metrics``, ``noise``, ``denoise``) goes through it and
    then checks the shape and values it needs; errors name the argument."""
    if type(x).__module__.startswith("torch"):
        if getattr(x, "is_complex", lambda: False)():
            raise ValueError(f"{name} must be a real array, got a complex tensor")
        x = x.detach().cpu()
        if x.dtype.is_floating_point and x.dtype.itemsize < 4:
            x = x.float()  # bfloat16 has no numpy equivalent
        x = x.numpy()
    try:
        arr = np.asarray(x)
    except Exception as exc:
        raise ValueError(f"{name} must be an array, got {type(x).__name__}") from exc
    return arr


def _float_array(x: Any, name: str, shape_desc: str, ndim: int, last: int | None) -> np.ndarray:
    """Coerce `x` to C-contiguous float32 of `ndim` dims (last dim `last`), finite, non-empty."""
    arr = _to_numpy(x, name)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    if arr.ndim != ndim or (last is not None and arr.shape[-1] != last):
        raise ValueError(f"{name} must have shape {shape_desc}, got {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} must not be empty, got shape {arr.shape}")
    out = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(out).all():
        bad = np.argwhere(~np.isfinite(out))[0]
        raise ValueError(
            f"{name} must be finite, but entry {tuple(int(i) for i in bad)} is {out[tuple(bad)]}"
        )
    return out


def _points(x: Any, name: str) -> np.ndarray:
    return _float_array(x, name, "(N, 3)", 2, 3)


def _index_array(x: Any, name: str, ndim: int, upper: int) -> np.ndarray:
    arr = _to_numpy(x, name)
    if arr.size == 0:
        raise ValueError(f"{name} must not be empty, got shape {arr.shape}")
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{name} must be an integer array, got dtype {arr.dtype}")
    if arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    out = np.ascontiguousarray(arr, dtype=np.int64)
    lo, hi = int(out.min()), int(out.max())
    if lo < 0 or hi >= upper:
        bad = lo if lo < 0 else hi
        raise ValueError(f"{name} must lie in [0, {upper}), got index {bad}")
    return out


def _integer(value: Any, name: str) -> int:
    """``value`` as a Python int (numpy integers too); bools and non-integers are rejected."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")  # noqa: TRY004 - the API promises ValueError for every bad argument
    try:
        return operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None


def _count(value: Any, name: str, upper: int, what: str) -> int:
    v = _integer(value, name)
    if not 1 <= v <= upper:
        raise ValueError(f"{name} must be between 1 and the number of {what} ({upper}), got {v}")
    return v


def _count_index(value: Any, name: str, upper: int) -> int:
    """An integer index in [0, upper)."""
    v = _integer(value, name)
    if not 0 <= v < upper:
        raise ValueError(f"{name} must lie in [0, {upper}), got {v}")
    return v


def _threads(num_threads: Any) -> int:
    v = _integer(num_threads, "num_threads")
    if v < -1:
        raise ValueError(f"num_threads must be -1 (all cores), 0, 1 or more, got {v}")
    return v


class KDTree:
    """Exact static KD-tree over ``points: (N, 3)`` (any units), built once, queried often.

    Args:
        points: (N, 3) real array; copied as float32.
        num_threads: threads for building and, by default, for queries.
    """

    def __init__(self, points: Any, num_threads: int = -1) -> None:
        self.num_threads = _threads(num_threads)
        self.points = _points(points, "points")
        self._tree = _core.KDTree(self.points, self.num_threads)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def __repr__(self) -> str:
        return f"KDTree(n_points={len(self)}, num_threads={self.num_threads})"

    def _nt(self, num_threads: int | None) -> int:
        return self.num_threads if num_threads is None else _threads(num_threads)

    def query(
        self, queries: Any, k: int, num_threads: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest points of each query.

        Returns ``(indices (M, k) int64, sq_dists (M, k) float32)``, nearest first; squared
        distances in the units of the points squared.
        """
        q = _points(queries, "queries")
        k = _count(k, "k", len(self), "points")
        return self._tree.query(q, k, self._nt(num_threads))

    def nearest(
        self, queries: Any, num_threads: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point of each query: ``(indices (M,) int64, sq_dists (M,) float32)``."""
        q = _points(queries, "queries")
        return self._tree.nearest(q, self._nt(num_threads))

    def build_patches(
        self, seed_indices: Any, patch_size: int, num_threads: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Patches of this tree's points around ``seed_indices``; see :func:`build_patches`."""
        seeds = _index_array(seed_indices, "seed_indices", 1, len(self))
        p = _count(patch_size, "patch_size", len(self), "points")
        return self._tree.build_patches(self.points, seeds, p, self._nt(num_threads))

    def farthest_point_sampling(self, n: int, start: int = 0) -> np.ndarray:
        """Exact FPS of ``n`` of this tree's points; see :func:`farthest_point_sampling`.

        Returns ``(n,)`` int64 indices into the points, the same sequence as the free
        function (ties to the lowest index) but on this tree: no second tree is built. The
        sampling loop is serial, so there is no ``num_threads``.
        """
        n = _count(n, "n", len(self), "points")
        start = _count_index(start, "start", len(self))
        return self._tree.farthest_point_sampling(n, start)


def knn(points: Any, queries: Any, k: int, num_threads: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """k nearest ``points: (N, 3)`` of each of ``queries: (M, 3)``, exact.

    Returns ``(indices (M, k) int64, sq_dists (M, k) float32)`` sorted nearest first.
    """
    return KDTree(points, num_threads).query(queries, k)


def nearest(points: Any, queries: Any, num_threads: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """Nearest of ``points: (N, 3)`` to each of ``queries: (M, 3)``.

    Returns ``(indices (M,) int64, sq_dists (M,) float32)``; lowest index on ties.
    """
    return KDTree(points, num_threads).nearest(queries)


def farthest_point_sampling(
    points: Any, n: int, start: int = 0, num_threads: int = -1
) -> np.ndarray:
    """Exact farthest point sampling of ``n`` of ``points: (N, 3)`` starting at ``start``.

    Returns ``(n,)`` int64: the same sequence as the brute-force O(nN) loop, ties to the
    lowest index. Tree-accelerated (bucketed) so it is about O(N log N) in practice; it
    builds a KD-tree, so a caller that holds a :class:`KDTree` over the same points should
    call :meth:`KDTree.farthest_point_sampling` instead.
    """
    pts = _points(points, "points")
    n = _count(n, "n", pts.shape[0], "points")
    start = _count_index(start, "start", pts.shape[0])
    return _core.farthest_point_sampling(pts, n, start, _threads(num_threads))


def build_patches(
    points: Any, seed_indices: Any, patch_size: int, num_threads: int = -1
) -> tuple[np.ndarray, np.ndarray]:
    """The ``patch_size`` nearest points of each seed, seed first.

    Args:
        points: (N, 3) real array, any units.
        seed_indices: (R,) integer indices into ``points``.
        patch_size: P, between 1 and N.

    Returns:
        ``(patch_indices (R, P) int64, sq_dists (R, P) float32)``: column 0 is the seed
        (even when duplicate points lie at distance 0), then ``(distance, index)`` order.
    """
    return KDTree(points, num_threads).build_patches(seed_indices, patch_size)


def patch_weights(sq_dists: Any, support: float = 1.0 / 3.0, num_threads: int = -1) -> np.ndarray:
    """Gaussian stitching weights ``exp(-d^2 / (support * r)^2)``.

    Args:
        sq_dists: (R, P) squared distances of patch members to their seed (>= 0).
        support: kernel width relative to the patch radius r = sqrt(max of the row);
            1/3 in the paper, 1 in the published code.

    Returns:
        (R, P) float32; a patch of radius 0 gets weight 1 everywhere.
    """
    d = _float_array(sq_dists, "sq_dists", "(R, P)", 2, None)
    if (d < 0).any():
        raise ValueError(f"sq_dists must be >= 0, got minimum {d.min()}")
    try:
        s = float(support)
    except (TypeError, ValueError):
        raise ValueError(f"support must be a positive number, got {support!r}") from None
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"support must be a positive finite number, got {support!r}")
    return _core.patch_weights(d, s, _threads(num_threads))


def stitch(
    patch_indices: Any, weights: Any, patch_values: Any, n_points: int, num_threads: int = -1
) -> tuple[np.ndarray, np.ndarray]:
    """Argmax stitching: each point takes its row from the patch where its weight is highest.

    Args:
        patch_indices: (R, P) integer indices into the N points.
        weights: (R, P) stitching weights (not NaN).
        patch_values: (R, P, C) per-member values (e.g. filtered coordinates, C = 3).
        n_points: N.

    Returns:
        ``(values (N, C) float32, owner (N,) int64)``: ``owner[i]`` is the winning patch
        (ties: lowest patch, then lowest column), -1 for a point in no patch (values row 0).
        O(N + R*P) time and memory; deterministic for every thread count.
    """
    n = _integer(n_points, "n_points")
    if n < 1:
        raise ValueError(f"n_points must be >= 1, got {n}")
    # The content checks (indices in [0, n), no NaN weight, finite values) run in Rust, fused
    # into the kernel's first pass; they raise ValueError naming the argument as here.
    idx = _to_numpy(patch_indices, "patch_indices")
    if idx.size == 0:
        raise ValueError(f"patch_indices must not be empty, got shape {idx.shape}")
    if idx.dtype.kind not in "iu":
        raise ValueError(f"patch_indices must be an integer array, got dtype {idx.dtype}")
    if idx.ndim != 2:
        raise ValueError(f"patch_indices must be 2-D, got shape {idx.shape}")
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    w = _to_numpy(weights, "weights")
    if w.dtype.kind not in "fiu":
        raise ValueError(f"weights must be a real numeric array, got dtype {w.dtype}")
    w = np.ascontiguousarray(w, dtype=np.float32)
    if w.shape != idx.shape:
        raise ValueError(f"weights must have the shape of patch_indices {idx.shape}, got {w.shape}")
    v = _to_numpy(patch_values, "patch_values")
    if v.dtype.kind not in "fiu":
        raise ValueError(f"patch_values must be a real numeric array, got dtype {v.dtype}")
    if v.ndim != 3 or v.shape[:2] != idx.shape or v.shape[2] == 0:
        raise ValueError(
            f"patch_values must have shape (R, P, C) with (R, P) = {idx.shape}, got {v.shape}"
        )
    v = np.ascontiguousarray(v, dtype=np.float32)
    return _core.stitch(idx, w, v, n, _threads(num_threads))


def batched_knn(
    points: Any, k: int, exclude_self: bool = True, num_threads: int = -1
) -> np.ndarray:
    """Graph kNN inside each patch: the neighbourhoods of the first EdgeConv layer.

    Args:
        points: (B, P, D) real array (D = 3 uses a per-patch KD-tree, other D brute force).
        k: neighbours per point, 1 <= k <= P - 1 (P with ``exclude_self=False``).
        exclude_self: skip each point's own index (duplicates of it still count).

    Returns:
        (B, P, k) int64 indices local to each patch, nearest first.
    """
    x = _float_array(points, "points", "(B, P, D)", 3, None)
    avail = x.shape[1] - 1 if exclude_self else x.shape[1]
    what = "other points in a patch" if exclude_self else "points in a patch"
    k = _count(k, "k", avail, what) if avail >= 1 else _count(k, "k", 0, what)
    return _core.batched_knn(x, k, bool(exclude_self), _threads(num_threads))


def feature_knn(features: Any, k: int, num_threads: int = -1) -> np.ndarray:
    """kNN graph of every patch in feature space: the neighbourhoods of the EdgeConv layers.

    One fused kernel: the scores ``|f_j|^2 - 2 f_i . f_j`` of a block of rows go into a
    small buffer (never the ``(N, N)`` matrix) and the ``k`` smallest are selected there,
    with AVX-512 or AVX2 where the CPU has them. Faster on a CPU than a batched matmul
    followed by a selection (``torch.topk``, ``numpy.argpartition``).

    Args:
        features: (B, N, F) real array (numpy or CPU torch); copied to float32 only when it
            is not already C-contiguous float32. Not checked for NaN: NaN distances rank
            after every other (other non-finite features give unspecified neighbours).
        k: neighbours per point, 1 <= k <= N - 1.

    Returns:
        (B, N, k) int64 indices local to each patch, nearest first by squared Euclidean
        distance, ties to the lower index; the point itself is excluded by index (a
        duplicate of it still counts). Ranked in float32 like a BLAS distance matrix: the
        neighbour sets are the exact ones except between distances closer than float32
        rounding. The same for every ``num_threads``.
    """
    x = _to_numpy(features, "features")
    if x.dtype.kind not in "fiu":
        raise ValueError(f"features must be a real numeric array, got dtype {x.dtype}")
    if x.ndim != 3:
        raise ValueError(f"features must have shape (B, N, F), got {x.shape}")
    if x.size == 0:
        raise ValueError(f"features must not be empty, got shape {x.shape}")
    k = _count(k, "k", x.shape[1] - 1, "other points in a patch")
    x = np.ascontiguousarray(x, dtype=np.float32)
    return _core.feature_knn(x, k, _threads(num_threads))
