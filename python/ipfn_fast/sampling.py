"""Mesh loading and blue-noise (Poisson-disk-like) surface sampling.

Used to build evaluation clouds (SPEC section 5: "Poisson-disk sampled at 10K and 50K
points") and training data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["OVERSAMPLING", "load_mesh", "poisson_disk_sample", "sample_surface_uniform"]

#: Candidates per output point before farthest point sampling thins them out; 6 gives an
#: even spacing close to Poisson-disk sampling at a modest cost.
OVERSAMPLING = 6


def load_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Loads a triangle mesh (any format trimesh reads: OBJ, OFF, PLY, STL, ...).

    Scenes are concatenated into one mesh and duplicate vertices are merged (STL stores every
    triangle's corners separately).

    Args:
        path: mesh file.

    Returns:
        ``(vertices (V, 3) float64, faces (F, 3) int64)``, in the file's units.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not a readable mesh or holds no triangles; the message names
            the file.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such mesh file")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # noqa: BLE001 - trimesh raises many types for bad files
        raise ValueError(f"{path}: cannot read mesh ({type(err).__name__}: {err})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: file holds no triangles")
    mesh.merge_vertices()
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if not np.isfinite(vertices).all():
        raise ValueError(f"{path}: mesh has NaN or Inf vertices")
    return vertices, faces


def _check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must be a non-empty (V, 3) array; got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be a non-empty (F, 3) integer array; got shape {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces index vertices outside 0..{len(v) - 1}")
    return v, f.astype(np.int64)


def sample_surface_uniform(vertices, faces, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` i.i.d. points uniform over the mesh area: (n, 3) float64."""
    v, f = _check_mesh(vertices, faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not total > 0:
        raise ValueError("mesh has zero surface area")
    tri = rng.choice(len(f), size=n, p=area / total)
    u, w = rng.random(n), rng.random(n)
    # Reflect the unit square's upper triangle so (u, w) is uniform on the triangle.
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    return a[tri] + u[:, None] * (b[tri] - a[tri]) + w[:, None] * (c[tri] - a[tri])


def poisson_disk_sample(vertices, faces, n: int, seed: int = 0) -> np.ndarray:
    """Exactly ``n`` evenly spread (blue-noise) points on the mesh surface.

    ``OVERSAMPLING * n`` area-uniform candidates are thinned by farthest point sampling
    (the Rust core's exact FPS), which keeps points pairwise far apart like Poisson-disk
    sampling but always returns exactly ``n`` points. Deterministic given ``seed``.

    Args:
        vertices: (V, 3) float array, any units.
        faces: (F, 3) integer array.
        n: number of points, >= 1.
        seed: seed of the numpy Generator (candidates and FPS start).

    Returns:
        (n, 3) float64 points on the surface, in the mesh units.
    """
    from ipfn_fast.ops import farthest_point_sampling

    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive integer; got {n!r}")
    rng = np.random.default_rng(seed)
    candidates = sample_surface_uniform(vertices, faces, OVERSAMPLING * int(n), rng)
    # FPS runs in float32 on coordinates centred on the cloud, where float32 resolves the
    # spacing well; the returned points are the float64 candidates themselves.
    centred = candidates - candidates.mean(axis=0)
    start = int(rng.integers(len(candidates)))
    idx = farthest_point_sampling(centred.astype(np.float32), int(n), start=start)
    return candidates[np.asarray(idx, dtype=np.int64)]
