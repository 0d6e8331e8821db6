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
