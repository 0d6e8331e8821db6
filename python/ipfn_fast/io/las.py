"""LAS and LAZ, through ``laspy`` (optional: ``pip install 'ipfn_fast[las]'``; LAZ needs lazrs).

``laspy`` is imported inside the reader and the writer, so the rest of :mod:`ipfn_fast.io`
works without it. Every point dimension except X Y Z becomes an attribute (extra bytes
dimensions included, in their dtype). Writing a cloud read from LAS reuses its header (point
format, version, scales, offsets, VLRs such as the CRS), so integer coordinates round-trip
exactly; a cloud from another format gets point format 3 / version 1.2, an offset at the floor
of its minimum and the finest power-of-ten scale that keeps its extent inside int32.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from ipfn_fast.io.cloud import PointCloud, fail

__all__ = ["read_las", "write_las"]


def _laspy(path: Path, doing: str) -> Any:
    try:
        import laspy
    except ImportError:
        raise fail(
            path, f"{doing} LAS/LAZ needs laspy: pip install 'ipfn_fast[las]' (laspy, lazrs)"
        ) from None
    return laspy


def _explain(path: Path, err: Exception) -> str:
    msg = f"{type(err).__name__}: {err}"
    if path.suffix.lower() == ".laz" and ("backend" in msg.lower() or "laz" in msg.lower()):
        msg += " (LAZ needs lazrs: pip install 'ipfn_fast[las]')"
    return msg


def read_las(path: Path) -> PointCloud:
    """Reads LAS/LAZ: ``xyz`` (N, 3) float64 scaled coordinates, every other dimension."""
    laspy = _laspy(path, "reading")
    try:
        las = laspy.read(str(path))
    except Exception as err:  # noqa: BLE001 - laspy and its LAZ backends raise many types
        raise fail(path, f"cannot read LAS/LAZ ({_explain(path, err)})") from None
    if len(las.points) != las.header.point_count:
        # laspy only logs a short read; a cut file must not pass for a smaller cloud.
        raise fail(
            path,
            f"cannot read LAS/LAZ (truncated: {len(las.points)} of the "
            f"{las.header.point_count} points the header declares)",
        )
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(
        np.float64
    )
    attributes = {
        name: np.asarray(las[name]).copy()
        for name in las.point_format.dimension_names
        if name not in ("X", "Y", "Z")
    }
    meta = {
        "format": "las",
        "header": copy.deepcopy(las.header),
        "point_format": las.header.point_format.id,
        "version": str(las.header.version),
        "scales": np.asarray(las.header.scales).copy(),
        "offsets": np.asarray(las.header.offsets).copy(),
        "compressed": path.suffix.lower() == ".laz",
    }
    return PointCloud(xyz, attributes, meta)


def _las_values(values: np.ndarray) -> np.ndarray:
    """An attribute as laspy takes it: (N,) or (N, k), bools as uint8 (LAS has no bool)."""
    v = np.asarray(values)
    if v.dtype.kind == "b":
        v = v.astype(np.uint8)
    if v.ndim > 1:
        v = v.reshape(len(v), -1)
        if v.shape[1] == 1:
            v = v[:, 0]
    return v


def _extra_type(values: np.ndarray) -> str:
    """The laspy extra-bytes type of an attribute: ``"u2"`` for (N,), ``"3f4"`` for (N, 3)."""
    v = _las_values(values)
    code = v.dtype.newbyteorder("=").str.lstrip("<>=|")
    return code if v.ndim == 1 else f"{v.shape[1]}{code}"


def write_las(fh: BinaryIO, cloud: PointCloud, path: Path) -> None:
    """Writes LAS (or LAZ, by the extension of ``path``) to the open binary file ``fh``."""
    laspy = _laspy(path, "writing")
    if not np.isfinite(cloud.xyz).all():
        raise fail(path, "LAS cannot store NaN or Inf coordinates")
    for name, values in cloud.attributes.items():
        if np.asarray(values).dtype.kind not in "biuf":
            raise fail(path, f"attribute {name!r} of dtype {np.asarray(values).dtype} cannot go "
                             "in LAS")  # fmt: skip
    if cloud.meta.get("format") == "las":
        header = copy.deepcopy(cloud.meta["header"])
    else:
        header = laspy.LasHeader(point_format=3, version="1.2")
        lo = np.floor(cloud.xyz.min(axis=0)) if len(cloud) else np.zeros(3)
        span = float(np.ptp(cloud.xyz, axis=0).max()) if len(cloud) else 1.0
        # The finest power-of-ten step that keeps the extent (+1 for the floor) inside int32.
        step = 10.0 ** np.ceil(np.log10(max(span + 1.0, 1e-9) / 2.0e9))
        header.offsets = lo
        header.scales = np.array([max(step, 1e-9)] * 3)
    standard = set(header.point_format.dimension_names)
    extra = [
        laspy.ExtraBytesParams(name=name, type=_extra_type(v))
        for name, v in cloud.attributes.items()
        if name not in standard
    ]
    if extra:
        header.add_extra_dims(extra)
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=header)
    for name, values in cloud.attributes.items():
        las[name] = _las_values(values)
    ints = np.round((cloud.xyz - header.offsets) / header.scales)
    if len(cloud) and (ints.min() < -(2**31) or ints.max() > 2**31 - 1):
        raise fail(path, "coordinates do not fit the LAS scale/offset of the input header")
    las.x, las.y, las.z = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    try:
        las.write(fh, do_compress=path.suffix.lower() == ".laz")
    except Exception as err:  # noqa: BLE001 - laspy and its LAZ backends raise many types
        raise fail(path, f"cannot write LAS/LAZ ({_explain(path, err)})") from None
