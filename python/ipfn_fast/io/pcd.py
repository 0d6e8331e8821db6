"""PCL's PCD (v0.5-0.7): ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF).

Organized clouds (``WIDTH`` x ``HEIGHT`` > 1 rows) are read in row-major order with their NaN
holes. A cloud read from PCD is written back with the same fields, sizes, types, counts,
organisation, viewpoint and DATA kind, as long as its attributes are the ones read; otherwise
every column is described from its dtype. A cloud from another format is written as binary
PCD with float32 x y z where float32 holds them exactly (what PCL and Open3D load), else float64,
so large coordinates stay exact.
"""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

import numpy as np

from ipfn_fast.io.cloud import PointCloud, fail
from ipfn_fast.io.lzf import lzf_compress, lzf_decompress

__all__ = ["binary_layout", "read_pcd", "write_pcd"]

_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS")
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2",
              ("U", 4): "<u4", ("U", 8): "<u8", ("I", 1): "i1", ("I", 2): "<i2",
              ("I", 4): "<i4", ("I", 8): "<i8"}  # fmt: skip
_DATA_KINDS = ("ascii", "binary", "binary_compressed")
#: binary_compressed stores the compressed and plain sizes as 32-bit words (and LZF's
#: positions are 32-bit in the Rust codec): the largest plain size it can hold.
_COMPRESSED_MAX_BYTES = 2**32 - 2


def _header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int, int]:
    """Parses the header; returns (entries, byte offset of the data, line number of DATA)."""
    header: dict[str, list[str]] = {}
    pos = 0
    lineno = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise fail(path, "PCD header ends before its DATA line (truncated file?)", lineno + 1)
        lineno += 1
        try:
            line = raw[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise fail(path, "not a PCD header (binary garbage)", lineno) from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key == "DATA":
            if not values or values[0] not in _DATA_KINDS:
                raise fail(path, f"unknown PCD DATA kind {' '.join(values)!r}", lineno)
            header["DATA"] = values
            return header, pos, lineno
        if key not in _PCD_KEYS:
            raise fail(path, f"unknown PCD header entry {key!r}", lineno)
        header[key] = values


def _layout(path: Path, header: dict[str, list[str]]):
    """The header's record layout: (fields, sizes, types, counts, dtypes, width, height,
    npoints, struct), validated."""
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        npoints = int(header.get("POINTS", [str(width * height)])[0])
    except (KeyError, ValueError, IndexError) as err:
        msg = f"incomplete or malformed PCD header ({type(err).__name__}: {err})"
        raise fail(path, msg) from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise fail(path, "PCD FIELDS, SIZE, TYPE and COUNT have different lengths")
    for axis in "xyz":
        if axis not in fields:
            raise fail(path, f"PCD file has no '{axis}' field")
    try:
        dtypes = [np.dtype(_PCD_TYPES[(t, s)]) for t, s in zip(types, sizes)]
    except KeyError:
        raise fail(path, f"unsupported PCD TYPE/SIZE combination {types} {sizes}") from None
    if min(width, height, npoints, *counts) < 0 or npoints != width * height:
        raise fail(
            path, f"PCD POINTS {npoints} is not WIDTH x HEIGHT = {width} x {height} (or negative)"
        )
    struct = np.dtype(
        [
            (f"f{i}", d, (c,)) if c > 1 else (f"f{i}", d)
            for i, (d, c) in enumerate(zip(dtypes, counts))
        ]
    )
    return fields, sizes, types, counts, dtypes, width, height, npoints, struct


def binary_layout(path: Path) -> tuple[int, np.dtype, tuple[str, str, str], int] | None:
    """Where the records of a ``DATA binary`` PCD lie, for memory-mapped streaming.

    Returns:
        ``(byte offset, record dtype, names of the x y z fields in it, point count)``, or
        None for ascii and binary_compressed files (read whole).
    """
    with open(path, "rb") as fh:
        raw = fh.read(1 << 20)  # a header is a few hundred bytes
    header, offset, _ = _header(path, raw)
    fields, *_, npoints, struct = _layout(path, header)
    if header["DATA"][0] != "binary":
        return None
    if path.stat().st_size < offset + npoints * struct.itemsize:
        raise fail(path, f"truncated binary PCD data for {npoints} points of "
                         f"{struct.itemsize} bytes")  # fmt: skip
    idx = {name: i for i, name in enumerate(fields)}
    return offset, struct, (f"f{idx['x']}", f"f{idx['y']}", f"f{idx['z']}"), npoints


def read_pcd(path: Path) -> PointCloud:
    """Reads a PCD file: ``xyz`` (N, 3) float64, other fields (N,) or (N, COUNT) as typed."""
    raw = path.read_bytes()
    if not raw:
        raise fail(path, "file is empty")
    header, offset, data_line = _header(path, raw)
    fields, sizes, types, counts, dtypes, width, height, npoints, struct = _layout(path, header)
    kind = header["DATA"][0]
    body = raw[offset:]
    if kind == "ascii":
        rec = _read_ascii(path, body, struct, dtypes, counts, npoints, data_line)
    elif kind == "binary":
        if len(body) < npoints * struct.itemsize:
            raise fail(
                path,
                f"truncated binary PCD data: {len(body)} bytes for {npoints} points "
                f"of {struct.itemsize} bytes",
            )
        rec = np.frombuffer(body, dtype=struct, count=npoints).copy()
    else:
        rec = _read_compressed(path, body, struct, dtypes, counts, npoints)
    idx = {name: i for i, name in enumerate(fields)}
    xyz = np.column_stack([rec[f"f{idx[a]}"].astype(np.float64) for a in "xyz"])
    attributes = {
        name: rec[f"f{i}"].copy() for i, name in enumerate(fields) if name not in ("x", "y", "z")
    }
    meta = {
        "format": "pcd",
        "version": header.get("VERSION", ["0.7"])[0],
        "fields": fields,
        "sizes": sizes,
        "types": types,
        "counts": counts,
        "width": width,
        "height": height,
        "viewpoint": [
            float(v) for v in header.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])
        ],
        "data": kind,
    }
    return PointCloud(xyz, attributes, meta)


def _read_compressed(path, body, struct, dtypes, counts, npoints) -> np.ndarray:
    if len(body) < 8:
        raise fail(path, "truncated binary_compressed PCD data (no size words)")
    csize, usize = (int(v) for v in np.frombuffer(body[:8], dtype="<u4"))
    if usize != npoints * struct.itemsize:
        raise fail(path, f"binary_compressed PCD: uncompressed size {usize} does not match "
                         f"{npoints} points of {struct.itemsize} bytes")  # fmt: skip
    if len(body) < 8 + csize:
        raise fail(
            path, f"truncated binary_compressed PCD data: {len(body) - 8} of {csize} bytes"
        )
    try:
        plain = lzf_decompress(body[8 : 8 + csize], usize) if npoints else b""
    except ValueError as err:
        raise fail(path, f"corrupt binary_compressed PCD data ({err})") from None
    # Compressed PCD stores fields one after another (all x, then all y, ...).
    rec = np.empty(npoints, dtype=struct)
    pos = 0
    for i, (d, c) in enumerate(zip(dtypes, counts)):
        nbytes = d.itemsize * c * npoints
        col = np.frombuffer(plain[pos : pos + nbytes], dtype=d)
        rec[f"f{i}"] = col.reshape(npoints, c) if c > 1 else col
        pos += nbytes
    return rec


def _read_ascii(path, body, struct, dtypes, counts, npoints, data_line) -> np.ndarray:
    text = body.decode("ascii", errors="replace")
    ncols = sum(counts)
    rows: list[tuple[int, list[str]]] = []
    for k, line in enumerate(text.splitlines()):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != ncols:
            raise fail(path, f"expected {ncols} values, found {len(tok)}", data_line + 1 + k)
        rows.append((data_line + 1 + k, tok))
        if len(rows) == npoints:
            break
    if len(rows) < npoints:
        raise fail(path, f"truncated ascii PCD data: {len(rows)} of {npoints} points")
    table = np.array([tok for _, tok in rows], dtype=str).reshape(npoints, ncols)
    rec = np.empty(npoints, dtype=struct)
    col = 0
    for i, (d, c) in enumerate(zip(dtypes, counts)):
        block = table[:, col : col + c]
        try:
            # numpy parses each string straight into the field's type, so 64-bit integers
            # keep every digit (going through float64 would round them above 2**53).
            arr = block.astype(d)
        except (ValueError, OverflowError):
            arr = _parse_slowly(path, block, d, [ln for ln, _ in rows])
        rec[f"f{i}"] = arr if c > 1 else arr[:, 0]
        col += c
    return rec


def _parse_slowly(path, block: np.ndarray, d: np.dtype, lines: list[int]) -> np.ndarray:
    """Value by value, for integers written as ``1.0`` and to name the line of a bad value."""
    out = np.empty(block.shape, dtype=d)
    info = np.iinfo(d) if d.kind in "iu" else None
    for r, row in enumerate(block):
        for c, t in enumerate(row):
            try:
                if info is None:
                    out[r, c] = float(t)
                    continue
                v = float(t)
                if not (v == int(v) and info.min <= v <= info.max):
                    raise ValueError
                out[r, c] = int(v)
            except (ValueError, OverflowError):
                raise fail(path, f"not a {d.name} value: {str(t)!r}", lines[r]) from None
    return out


def _format_viewpoint(v: float) -> str:
    # The shortest exact form ("%g" would round a 123456.789 translation), "1" for "1.0".
    return repr(float(v)).removesuffix(".0")


def _foreign_xyz_type(xyz: np.ndarray) -> tuple[str, int]:
    """F 4 when float32 holds every coordinate exactly, else F 8 (lossless either way).

    PCL's and Open3D's loaders map x y z only when they are float32 (they read F 8 x y z as
    zeros), so float32 is preferred; large coordinates (UTM, ...) need float64 to stay exact.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        narrow = xyz.astype(np.float32).astype(np.float64)
    same = (narrow == xyz) | (np.isnan(xyz) & np.isnan(narrow))
    return ("F", 4) if bool(same.all()) else ("F", 8)


def write_pcd(fh: BinaryIO, cloud: PointCloud, path: Path) -> None:
    """Writes PCD v0.7 (see the module docs for which header is used)."""
    meta = cloud.meta if cloud.meta.get("format") == "pcd" else {}
    n = len(cloud)
    if meta and meta["width"] * meta["height"] == n:
        width, height = meta["width"], meta["height"]
    else:
        width, height = n, 1
    if meta:
        fields, sizes, types, counts = meta["fields"], meta["sizes"], meta["types"], meta["counts"]
        kind, version, viewpoint = meta["data"], meta["version"], meta["viewpoint"]
        xyz_types = {a: (types[fields.index(a)], sizes[fields.index(a)]) for a in "xyz"}
        known = set(fields)
    else:
        fields, sizes, types, counts = [], [], [], []
        kind, version, viewpoint = "binary", "0.7", [0, 0, 0, 1, 0, 0, 0]
        xyz_types = {a: _foreign_xyz_type(cloud.xyz) for a in "xyz"}
        known = set()
    columns: dict[str, np.ndarray] = {
        a: cloud.xyz[:, i].astype(_PCD_TYPES[xyz_types[a]]) for i, a in enumerate("xyz")
    }
    for name, values in cloud.attributes.items():
        if any(ch.isspace() for ch in name) or not name:
            raise fail(path, f"attribute name {name!r} cannot be a PCD field name")
        columns[name] = np.asarray(values)
    if not meta or set(columns) != known:
        # Not read from PCD (or attributes changed): describe every column from its dtype.
        fields, sizes, types, counts = [], [], [], []
        for name, values in columns.items():
            v = values.reshape(n, -1)
            kind_char = {"f": "F", "u": "U", "i": "I", "b": "U"}.get(v.dtype.kind)
            if kind_char is None or (kind_char, v.dtype.itemsize) not in _PCD_TYPES:
                raise fail(path, f"attribute {name!r} of dtype {v.dtype} cannot go in PCD")
            fields.append(name)
            sizes.append(v.dtype.itemsize)
            types.append(kind_char)
            counts.append(v.shape[1])
    dtypes = [np.dtype(_PCD_TYPES[(t, s)]) for t, s in zip(types, sizes)]
    plain_bytes = n * sum(d.itemsize * c for d, c in zip(dtypes, counts))
    if kind == "binary_compressed" and plain_bytes > _COMPRESSED_MAX_BYTES:
        raise fail(path, f"binary_compressed PCD holds at most {_COMPRESSED_MAX_BYTES} bytes "
                         f"of point data (32-bit size words); this cloud has {plain_bytes}: "
                         "write DATA binary or another format")  # fmt: skip
    head = [
        "# .PCD v0.7 - Point Cloud Data file format",
        f"VERSION {version}",
        "FIELDS " + " ".join(fields),
        "SIZE " + " ".join(map(str, sizes)),
        "TYPE " + " ".join(types),
        "COUNT " + " ".join(map(str, counts)),
        f"WIDTH {width}",
        f"HEIGHT {height}",
        "VIEWPOINT " + " ".join(_format_viewpoint(v) for v in viewpoint),
        f"POINTS {n}",
        f"DATA {kind}",
    ]
    fh.write(("\n".join(head) + "\n").encode("ascii"))
    cols = [columns[name].astype(d).reshape(n, c) for name, d, c in zip(fields, dtypes, counts)]
    if kind == "ascii":
        parts = []
        for col, d in zip(cols, dtypes):
            # %.9g is exact for float32, %.17g for float64.
            fmt = "%.9g" if d == np.float32 else ("%.17g" if d.kind == "f" else "%d")
            parts.append(np.char.mod(fmt, col))
        table = np.hstack(parts) if parts else np.empty((n, 0), dtype=str)
        fh.write(("\n".join(" ".join(row) for row in table) + "\n").encode("ascii"))
    elif kind == "binary":
        struct = np.dtype([(f"f{i}", d, (c,)) for i, (d, c) in enumerate(zip(dtypes, counts))])
        rec = np.empty(n, dtype=struct)
        for i, col in enumerate(cols):
            rec[f"f{i}"] = col
        fh.write(rec.tobytes())
    else:
        plain = b"".join(np.ascontiguousarray(col).tobytes() for col in cols)
        packed = lzf_compress(plain)
        fh.write(np.array([len(packed), len(plain)], dtype="<u4").tobytes())
        fh.write(packed)
