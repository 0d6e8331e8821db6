"""The in-memory point cloud every reader returns and every writer takes, and the one error."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["PointCloud", "PointCloudFileError", "fail"]


class PointCloudFileError(ValueError):
    """A point-cloud file cannot be read or written; the message names the file (and line)."""


def fail(path: str | os.PathLike, msg: str, line: int | None = None) -> PointCloudFileError:
    """The error to raise for ``path``: ``"PATH: msg"`` or ``"PATH:LINE: msg"`` (1-based)."""
    where = f"{os.fspath(path)}:{line}" if line is not None else os.fspath(path)
    return PointCloudFileError(f"{where}: {msg}")


@dataclass
class PointCloud:
    """A point cloud with its per-point attributes and what is needed to write it back.

    Attributes:
        xyz: (N, 3) float64 coordinates, in the file's units (NaN rows allowed: holes of
            organized clouds).
        attributes: ordered per-point arrays (first axis N) in their original dtypes,
            e.g. ``intensity``, ``rgb``, ``normal_x``, ``classification``.
        meta: format details: ``meta["format"]`` plus format-specific entries (PCD header,
            LAS header, PLY comments, ...), and ``meta["source"]``, the path it was read from.
    """

    xyz: np.ndarray
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64)
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise ValueError(f"xyz must be an (N, 3) array; got shape {self.xyz.shape}")
        for name, values in self.attributes.items():
            if len(values) != len(self.xyz):
                raise ValueError(
                    f"attribute {name!r} has {len(values)} rows but xyz has {len(self.xyz)}"
                )

    def __len__(self) -> int:
        return len(self.xyz)

    def with_xyz(self, xyz: np.ndarray) -> PointCloud:
        """A copy with new (N, 3) coordinates and the same attributes and meta."""
        return PointCloud(np.asarray(xyz, dtype=np.float64), dict(self.attributes), dict(self.meta))

    def select(self, rows: np.ndarray) -> PointCloud:
        """A copy with only ``rows`` (an (N,) bool mask or integer indices): the coordinates
        and every attribute are filtered together, so row j of each still describes the same
        point. ``meta`` is kept; writers derive counts from the rows (an organized PCD is
        written unorganized, a LAS header gets the new point count)."""
        rows = np.asarray(rows)
        if rows.dtype == np.bool_ and rows.shape != (len(self),):
            raise ValueError(f"rows as a mask must have shape ({len(self)},), got {rows.shape}")
        return PointCloud(self.xyz[rows], {k: np.asarray(v)[rows] for k, v in
                                           self.attributes.items()}, dict(self.meta))
