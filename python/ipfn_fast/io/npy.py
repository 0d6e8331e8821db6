"""NumPy ``.npy`` arrays: one (N, 3+) numeric array, extra columns become ``col3``, ...

A cloud read from ``.npy`` keeps its float dtype when written back (float32 stays float32);
anything else is written as float64, which holds every integer attribute up to 2**53.
"""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

import numpy as np

from ipfn_fast.io.cloud import PointCloud, fail

__all__ = ["read_npy", "write_npy"]


def read_npy(path: Path) -> PointCloud:
    """Reads an (N, 3+) array: ``xyz`` float64, ``col3``... in the array's own dtype."""
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise fail(path, f"not a readable .npy array ({err})") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] < 3:
        raise fail(path, f"expected an (N, 3+) array, found shape {getattr(arr, 'shape', '?')}")
    if arr.dtype.kind not in "fiu":
        raise fail(path, f"expected a numeric array, found dtype {arr.dtype}")
    attributes = {f"col{c}": arr[:, c].copy() for c in range(3, arr.shape[1])}
    return PointCloud(
        arr[:, :3].astype(np.float64), attributes, {"format": "npy", "dtype": arr.dtype.str}
    )


def write_npy(fh: BinaryIO, cloud: PointCloud, path: Path) -> None:
    """Writes one (N, 3 + attribute columns) array."""
    dtype = np.dtype(cloud.meta.get("dtype", "<f8")) if cloud.meta.get("format") == "npy" else None
    # A float32 input stays float32; anything else is written as float64 so nothing is lost.
    if dtype is None or dtype.kind != "f":
        dtype = np.dtype(np.float64)
    cols = [cloud.xyz]
    for name, values in cloud.attributes.items():
        v = np.asarray(values)
        if v.dtype.kind not in "biuf":
            raise fail(path, f"attribute {name!r} of dtype {v.dtype} cannot go in a .npy array")
        cols.append(v.reshape(len(cloud), -1))
    np.save(fh, np.hstack(cols).astype(dtype), allow_pickle=False)
