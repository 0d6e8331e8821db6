"""The library's one normalisation: unit-sphere coordinates of a cloud, and patch scales.

Every module that needs "the unit sphere" of a cloud (the pipeline, the metrics, the noise
models, training and evaluation) uses :func:`unit_sphere`, so they agree on the centre (the
midpoint of the axis-aligned bounding box), the scale (the largest distance of a point from
that centre) and on what happens to a cloud without extent (a ``ValueError``).

:func:`patch_scales` is the second half of the input normalisation of the network: each
patch is scaled so that its farthest member lies at :data:`PATCH_RADIUS` from its seed.
That makes what the network sees independent of the cloud's global extent (a 1000-point
patch of a 10 km LiDAR strip looks like a patch of a statuette) and of how a huge cloud is
tiled. Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PATCH_RADIUS", "Normalization", "patch_scales", "unit_sphere"]

#: Radius of a patch as the network sees it (unit-sphere units of the paper's protocol).
#: It is the geometric mean of the radii of 1000-point patches of the training meshes
#: sampled at 10K and 50K points (measured: 0.25; medians 0.41 at 10K, 0.19 at 50K), so a
#: patch keeps the size the paper's normalisation gives it on a typical training cloud.
PATCH_RADIUS = 0.25


@dataclass(frozen=True)
class Normalization:
    """Similarity transform ``unit = (points - center) / scale``.

    Attributes:
        center: ``(3,)`` float64, the midpoint of the axis-aligned bounding box (input units).
        scale: float > 0, the largest distance of a point from ``center`` (input units).
    """

    center: np.ndarray
    scale: float

    def apply(self, points) -> np.ndarray:
        """``(M, 3)`` points in input units -> ``(M, 3)`` float64 unit-sphere points."""
        return (np.asarray(points, dtype=np.float64) - self.center) / self.scale

    def restore(self, unit_points) -> np.ndarray:
        """``(M, 3)`` unit-sphere points -> ``(M, 3)`` float64 points in input units."""
        return np.asarray(unit_points, dtype=np.float64) * self.scale + self.center


def unit_sphere(points, name: str = "points") -> Normalization:
    """The unit-sphere normalisation of a cloud (SPEC section 1), computed in float64.

    Subtracting the centre in float64 before any cast to float32 keeps large coordinates
    (LiDAR eastings of 4.9e6 m, where float32 steps are 0.5 m) exact to float32 precision of
    the cloud's *extent*.

    Args:
        points: ``(N, 3)`` finite float array, N >= 1, any units.
        name: the argument's name for error messages.

    Returns:
        The :class:`Normalization`; ``norm.apply(points)`` lies in the unit ball and touches
        its boundary.

    Raises:
        ValueError: not ``(N, 3)``, empty, non-finite, or all points identical (zero extent).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty (N, 3) array, got shape {pts.shape}")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError(f"{name} must be finite (no NaN or Inf rows)")
    center = (lo + hi) / 2.0
    scale = float(np.sqrt(((pts - center) ** 2).sum(axis=1).max()))
    if not scale > 0.0:
        raise ValueError(f"{name} must not all be identical: the cloud has zero extent, so it "
                         "has no unit sphere")
    return Normalization(center, scale)


def patch_scales(sq_dists: np.ndarray, patch_radius: float = PATCH_RADIUS) -> np.ndarray:
    """Per-patch factors ``s`` such that ``(member - seed) / s`` has radius ``patch_radius``.

    Args:
        sq_dists: ``(R, P)`` squared distances of each patch's members to its seed (any
            units); the patch radius is the largest one (the P-th nearest neighbour).
        patch_radius: the radius the network was trained on.

    Returns:
        ``(R,)`` float32 factors, input units per network unit; 1 for a patch of coincident
        points (nothing to scale).
    """
    radius = np.sqrt(np.asarray(sq_dists, dtype=np.float64).max(axis=1))
    scales = radius / float(patch_radius)
    scales[~(scales > 0)] = 1.0
    return scales.astype(np.float32)
