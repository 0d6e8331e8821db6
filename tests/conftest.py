"""Fixtures shared by the test files."""

from __future__ import annotations

import numpy as np
import pytest


class FakeDenoise:
    """Stand-in for ``ipfn_fast.denoise`` in CLI tests: pulls finite points 10 % towards
    their centroid, keeps NaN rows; records the points (``seen``) and keywords (``kwargs``)
    of the last call."""

    def __init__(self):
        self.seen: np.ndarray | None = None
        self.kwargs: dict = {}

    @staticmethod
    def expected(points) -> np.ndarray:
        """What a call returns for ``points``, without recording anything."""
        pts = np.array(points, dtype=np.float64)
        ok = np.isfinite(pts).all(1)
        pts[ok] = pts[ok] + 0.1 * (pts[ok].mean(0) - pts[ok])
        return pts

    def __call__(self, points, **kwargs) -> np.ndarray:
        self.seen = np.array(points, dtype=np.float64)
        self.kwargs = kwargs
        return self.expected(points)


@pytest.fixture
def fake(monkeypatch) -> FakeDenoise:
    """``ipfn_fast.cli.denoise`` replaced by a :class:`FakeDenoise`."""
    from ipfn_fast import cli

    stand_in = FakeDenoise()
    monkeypatch.setattr(cli, "denoise", stand_in)
    return stand_in


@pytest.fixture(scope="session")
def stacked_sheets() -> np.ndarray:
    """12 % of the points on one plane, the rest on 8 parallel sheets 0.02 apart (in a
    cloud of radius ~0.8), closer than the point spacing (~0.03): structure that the
    sampling does not resolve, like a gear assembly's inner faces, next to clean surface."""
    n = 10000
    rng = np.random.default_rng(0)
    a = int(0.12 * n)
    plane = np.c_[rng.uniform(-1, 0, a), rng.uniform(-0.5, 0.5, a), np.zeros(a)]
    b = n - a
    sheets = np.c_[rng.uniform(0, 1, b), rng.uniform(-0.5, 0.5, b), 0.02 * rng.integers(0, 8, b)]
    return np.vstack([plane, sheets])

