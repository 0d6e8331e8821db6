"""Point-cloud files: read, keep every per-point attribute, write back faithfully and atomically.

Formats (by extension):

- ``.xyz`` / ``.txt``: whitespace-separated columns, ``#`` comments; the first three columns
  are x y z, the others are kept as float64 attributes ``col3``, ``col4``, ...
- ``.npy``: an (N, 3+) numeric array; extra columns become ``col3``, ... (original dtype).
- ``.ply``: ascii and binary (via ``plyfile``); every vertex property is kept; other
  elements (faces, edges) are dropped, with a note in ``meta["notes"]``.
- ``.pcd``: ascii, binary and binary_compressed (LZF, implemented here), organized clouds
  (WIDTH x HEIGHT) with NaN holes included.
- ``.las`` / ``.laz``: via ``laspy`` (``pip install 'ipfn_fast[las]'``; LAZ needs ``lazrs``).
  Writing a cloud read from LAS reuses its header (point format, version, scale, offset,
  VLRs), so integer coordinates round-trip exactly.

Only x, y, z change between reading and writing; attributes keep their order and dtype.
Writing goes to a temporary file in the target directory, is fsynced and then renamed over
the target, so a crash never leaves a half-written file.
"""

from __future__ import annotations

import bisect
import contextlib
import copy
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "SUPPORTED_EXTENSIONS",
    "PointCloud",
    "PointCloudFileError",
    "lzf_compress",
    "lzf_decompress",
    "read_points",
    "write_points",
]

SUPPORTED_EXTENSIONS = (".xyz", ".txt", ".npy", ".ply", ".pcd", ".las", ".laz")


class PointCloudFileError(ValueError):
    """A point-cloud file cannot be read or written; the message names the file (and line)."""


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
        """A copy with new coordinates and the same attributes and meta."""
        return PointCloud(np.asarray(xyz, dtype=np.float64), dict(self.attributes), dict(self.meta))


def _fail(path, msg: str, line: int | None = None) -> PointCloudFileError:
    where = f"{path}:{line}" if line is not None else f"{path}"
    return PointCloudFileError(f"{where}: {msg}")


# --------------------------------------------------------------------------------------------
# LZF (liblzf format, as PCL's binary_compressed uses it)
# --------------------------------------------------------------------------------------------
_LZF_MAX_OFF = 1 << 13  # 13-bit back-reference offset (+1)
_LZF_MAX_REF = (1 << 8) + (1 << 3)  # longest match: 264 bytes
_LZF_MAX_LIT = 1 << 5  # longest literal run: 32 bytes


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompresses liblzf data; raises ValueError on corrupt input or a size mismatch."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if i + run > n:
                raise ValueError("LZF literal run goes past the end of the data")
            out += data[i : i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise ValueError("LZF data ends inside a back-reference")
            length += data[i]
            i += 1
        if i >= n:
            raise ValueError("LZF data ends inside a back-reference")
        ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise ValueError("LZF back-reference points before the start of the data")
        end = ref + length
        if end <= len(out):
            out += out[ref:end]
        else:  # overlapping copy: the last (len(out) - ref) bytes repeat
            pattern = bytes(out[ref:])
            out += (pattern * (length // len(pattern) + 1))[:length]
        if len(out) > expected_size:
            raise ValueError("LZF data decompresses to more bytes than the header says")
    if len(out) != expected_size:
        raise ValueError(
            f"LZF data decompresses to {len(out)} bytes; the header says {expected_size}"
        )
    return bytes(out)


def lzf_compress(data: bytes) -> bytes:
    """Compresses to the liblzf format (greedy matches of >= 3 bytes within 8 KiB).

    The match finder is vectorised with numpy: for every position, the most recent earlier
    position starting with the same 3 bytes is found by one stable sort of the 3-byte keys,
    so the Python loop runs once per emitted match, not once per input byte.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    n = len(buf)
    out = bytearray()

    def literals(start: int, stop: int) -> None:
        for s in range(start, stop, _LZF_MAX_LIT):
            chunk = data[s : min(s + _LZF_MAX_LIT, stop)]
            out.append(len(chunk) - 1)
            out.extend(chunk)

    if n < 3:
        literals(0, n)
        return bytes(out)
    b = buf.astype(np.int64)
    keys = (b[:-2] << 16) | (b[1:-1] << 8) | b[2:]
    order = np.argsort(keys, kind="stable")
    same = np.r_[False, keys[order][1:] == keys[order][:-1]]
    prev = np.full(len(keys), -1, dtype=np.int64)
    prev[order[same]] = order[np.flatnonzero(same) - 1]
    valid = (prev >= 0) & (np.arange(len(keys)) - prev <= _LZF_MAX_OFF)
    candidates = np.flatnonzero(valid).tolist()
    cand_prev = prev[valid].tolist()
    i = lit_start = k = 0
    n_cand = len(candidates)
    while True:
        # Python scalars and bytes slices here: this loop runs once per match, and numpy's
        # per-call overhead would dominate on the short matches that are the common case.
        k = bisect.bisect_left(candidates, i, lo=k)
        if k >= n_cand:
            break
        j, p = candidates[k], cand_prev[k]
        maxlen = min(_LZF_MAX_REF, n - j)
        if data[j : j + maxlen] == data[p : p + maxlen]:
            length = maxlen
        else:
            length = 3
            while data[j + length] == data[p + length]:
                length += 1
        literals(lit_start, j)
        off = j - p - 1
        code = length - 2
        if code < 7:
            out.append((code << 5) | (off >> 8))
        else:
            out.append((7 << 5) | (off >> 8))
            out.append(code - 7)
        out.append(off & 0xFF)
        i = lit_start = j + length
    literals(lit_start, n)
    return bytes(out)


# --------------------------------------------------------------------------------------------
# Text (.xyz / .txt)
# --------------------------------------------------------------------------------------------
def _read_text_bytes(path: Path) -> str:
    raw = path.read_bytes()
    if b"\x00" in raw:
        raise _fail(path, "binary data in a text point file (NUL bytes found)")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise _fail(path, "not a UTF-8 text point file (binary garbage?)", line) from None


def _read_xyz(path: Path) -> PointCloud:
    text = _read_text_bytes(path)
    rows: list[tuple[int, str]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.split("#", 1)[0].strip()
        if stripped:
            rows.append((lineno, stripped))
    if not rows:
        raise _fail(path, "file holds no points")
    tokens = [r[1].split() for r in rows]
    ncols = len(tokens[0])
    if ncols < 3:
        raise _fail(path, f"expected at least 3 columns (x y z), found {ncols}", rows[0][0])
    for (lineno, _), tok in zip(rows, tokens):
        if len(tok) != ncols:
            raise _fail(
                path, f"expected {ncols} columns like the first line, found {len(tok)}", lineno
            )
    try:
        flat = np.array([t for tok in tokens for t in tok], dtype=np.float64)
    except ValueError:
        for (lineno, _), tok in zip(rows, tokens):
            for t in tok:
                try:
                    float(t)
                except ValueError:
                    raise _fail(path, f"not a number: {t!r}", lineno) from None
        raise  # pragma: no cover - one of the tokens must have failed
    table = flat.reshape(len(rows), ncols)
    attributes = {f"col{c}": table[:, c].copy() for c in range(3, ncols)}
    return PointCloud(table[:, :3].copy(), attributes, {"format": "xyz", "columns": ncols})


def _write_xyz(fh, cloud: PointCloud) -> None:
    cols = [cloud.xyz] + [
        np.asarray(v, dtype=np.float64).reshape(len(cloud), -1) for v in cloud.attributes.values()
    ]
    # %.17g keeps every float64 bit, so a text round trip is exact.
    np.savetxt(fh, np.hstack(cols), fmt="%.17g")


# --------------------------------------------------------------------------------------------
# NumPy (.npy)
# --------------------------------------------------------------------------------------------
def _read_npy(path: Path) -> PointCloud:
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise _fail(path, f"not a readable .npy array ({err})") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] < 3:
        raise _fail(path, f"expected an (N, 3+) array, found shape {getattr(arr, 'shape', '?')}")
    if arr.dtype.kind not in "fiu":
        raise _fail(path, f"expected a numeric array, found dtype {arr.dtype}")
    attributes = {f"col{c}": arr[:, c].copy() for c in range(3, arr.shape[1])}
    return PointCloud(
        arr[:, :3].astype(np.float64), attributes, {"format": "npy", "dtype": arr.dtype.str}
    )


def _write_npy(fh, cloud: PointCloud) -> None:
    dtype = np.dtype(cloud.meta.get("dtype", "<f8")) if cloud.meta.get("format") == "npy" else None
    # A float32 input stays float32; anything else is written as float64 so nothing is lost.
    if dtype is None or dtype.kind != "f":
        dtype = np.dtype(np.float64)
    cols = [cloud.xyz] + [np.asarray(v).reshape(len(cloud), -1) for v in cloud.attributes.values()]
    np.save(fh, np.hstack(cols).astype(dtype), allow_pickle=False)


# --------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------
def _read_ply(path: Path) -> PointCloud:
    from plyfile import PlyData, PlyParseError

    try:
        ply = PlyData.read(str(path))
    except PlyParseError as err:
        line = getattr(err, "row", None)
        raise _fail(path, f"invalid PLY: {err}", None if line is None else line + 1) from None
    except (ValueError, EOFError, OSError, UnicodeDecodeError, IndexError) as err:
        raise _fail(path, f"invalid or truncated PLY ({err})") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise _fail(path, "PLY file has no 'vertex' element")
    vertex = ply["vertex"]
    data = vertex.data
    props = [p.name for p in vertex.properties]
    for axis in "xyz":
        if axis not in props:
            raise _fail(path, f"PLY vertex element has no '{axis}' property")
    notes = [f"ignored PLY element '{e}'" for e in names if e != "vertex"]
    attributes: dict[str, np.ndarray] = {}
    for p in vertex.properties:
        if p.name in "xyz":
            continue
        if data.dtype[p.name] == object:  # list property on vertices: cannot carry per point
            notes.append(f"ignored PLY list property 'vertex.{p.name}'")
            continue
        attributes[p.name] = np.asarray(data[p.name]).copy()
    xyz = np.column_stack([np.asarray(data[a], dtype=np.float64) for a in "xyz"])
    meta = {
        "format": "ply",
        "text": ply.text,
        "byte_order": ply.byte_order,
        "comments": list(ply.comments),
        "obj_info": list(ply.obj_info),
        "xyz_dtype": np.dtype(data.dtype["x"]).str,
        "notes": notes,
    }
    return PointCloud(xyz, attributes, meta)


def _write_ply(fh, cloud: PointCloud) -> None:
    from plyfile import PlyData, PlyElement

    from_ply = cloud.meta.get("format") == "ply"
    xyz_dtype = np.dtype(cloud.meta["xyz_dtype"]) if from_ply else np.dtype("<f8")
    # PLY properties are scalars; a multi-column attribute is split into name_0, name_1, ...
    flat_fields: list[tuple[str, str]] = []
    columns: list[np.ndarray] = []
    for axis, a in enumerate("xyz"):
        flat_fields.append((a, xyz_dtype.str))
        columns.append(cloud.xyz[:, axis])
    for name, values in cloud.attributes.items():
        v = np.asarray(values).reshape(len(cloud), -1)
        if v.shape[1] == 1:
            flat_fields.append((name, v.dtype.str))
            columns.append(v[:, 0])
        else:
            for c in range(v.shape[1]):
                flat_fields.append((f"{name}_{c}", v.dtype.str))
                columns.append(v[:, c])
    rec = np.empty(len(cloud), dtype=flat_fields)
    for (name, _), col in zip(flat_fields, columns):
        rec[name] = col
    element = PlyElement.describe(rec, "vertex")
    text = bool(cloud.meta.get("text", False)) if from_ply else False
    byte_order = cloud.meta.get("byte_order", "<") if from_ply else "<"
    if byte_order == "=":
        byte_order = "<"
    ply = PlyData(
        [element],
        text=text,
        byte_order=byte_order,
        comments=cloud.meta.get("comments", []) if from_ply else [],
        obj_info=cloud.meta.get("obj_info", []) if from_ply else [],
    )
    ply.write(fh)


# --------------------------------------------------------------------------------------------
# PCD
# --------------------------------------------------------------------------------------------
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS")
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2",
              ("U", 4): "<u4", ("U", 8): "<u8", ("I", 1): "i1", ("I", 2): "<i2",
              ("I", 4): "<i4", ("I", 8): "<i8"}  # fmt: skip


def _pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int, int]:
    """Parses the header; returns (entries, byte offset of the data, line number of DATA)."""
    header: dict[str, list[str]] = {}
    pos = 0
    lineno = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise _fail(path, "PCD header ends before its DATA line (truncated file?)", lineno + 1)
        lineno += 1
        try:
            line = raw[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise _fail(path, "not a PCD header (binary garbage)", lineno) from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key == "DATA":
            if not values or values[0] not in ("ascii", "binary", "binary_compressed"):
                raise _fail(path, f"unknown PCD DATA kind {' '.join(values)!r}", lineno)
            header["DATA"] = values
            return header, pos, lineno
        if key not in _PCD_KEYS:
            raise _fail(path, f"unknown PCD header entry {key!r}", lineno)
        header[key] = values


def _read_pcd(path: Path) -> PointCloud:
    raw = path.read_bytes()
    if not raw:
        raise _fail(path, "file is empty")
    header, offset, data_line = _pcd_header(path, raw)
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        npoints = int(header.get("POINTS", [str(width * height)])[0])
    except (KeyError, ValueError, IndexError) as err:
        raise _fail(path, f"incomplete or malformed PCD header ({err})") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise _fail(path, "PCD FIELDS, SIZE, TYPE and COUNT have different lengths")
    for axis in "xyz":
        if axis not in fields:
            raise _fail(path, f"PCD file has no '{axis}' field")
    try:
        dtypes = [np.dtype(_PCD_TYPES[(t, s)]) for t, s in zip(types, sizes)]
    except KeyError:
        raise _fail(path, f"unsupported PCD TYPE/SIZE combination {types} {sizes}") from None
    if npoints != width * height:
        raise _fail(path, f"PCD POINTS {npoints} is not WIDTH x HEIGHT = {width * height}")
    struct = np.dtype(
        [
            (f"f{i}", d, (c,)) if c > 1 else (f"f{i}", d)
            for i, (d, c) in enumerate(zip(dtypes, counts))
        ]
    )
    kind = header["DATA"][0]
    body = raw[offset:]
    if kind == "ascii":
        rec = _pcd_ascii(path, body, struct, dtypes, counts, npoints, data_line)
    elif kind == "binary":
        if len(body) < npoints * struct.itemsize:
            raise _fail(
                path,
                f"truncated binary PCD data: {len(body)} bytes for {npoints} points "
                f"of {struct.itemsize} bytes",
            )
        rec = np.frombuffer(body, dtype=struct, count=npoints).copy()
    else:
        if len(body) < 8:
            raise _fail(path, "truncated binary_compressed PCD data (no size words)")
        csize, usize = (int(v) for v in np.frombuffer(body[:8], dtype="<u4"))
        if usize != npoints * struct.itemsize:
            raise _fail(path, f"binary_compressed PCD: uncompressed size {usize} does not match "
                              f"{npoints} points of {struct.itemsize} bytes")  # fmt: skip
        if len(body) < 8 + csize:
            raise _fail(path, "truncated binary_compressed PCD data")
        try:
            plain = lzf_decompress(body[8 : 8 + csize], usize) if npoints else b""
        except ValueError as err:
            raise _fail(path, f"corrupt binary_compressed PCD data ({err})") from None
        # Compressed PCD stores fields one after another (all x, then all y, ...).
        rec = np.empty(npoints, dtype=struct)
        pos = 0
        for i, (d, c) in enumerate(zip(dtypes, counts)):
            nbytes = d.itemsize * c * npoints
            col = np.frombuffer(plain[pos : pos + nbytes], dtype=d)
            rec[f"f{i}"] = col.reshape(npoints, c) if c > 1 else col
            pos += nbytes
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


def _pcd_ascii(path, body, struct, dtypes, counts, npoints, data_line):
    text = body.decode("ascii", errors="replace")
    lines = [ln for ln in text.splitlines()]
    ncols = sum(counts)
    rows = []
    for k, line in enumerate(lines):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != ncols:
            raise _fail(path, f"expected {ncols} values, found {len(tok)}", data_line + 1 + k)
        rows.append((data_line + 1 + k, tok))
    if len(rows) < npoints:
        raise _fail(path, f"truncated ascii PCD data: {len(rows)} of {npoints} points")
    rec = np.empty(npoints, dtype=struct)
    col = 0
    for i, (d, c) in enumerate(zip(dtypes, counts)):
        block = []
        for lineno, tok in rows[:npoints]:
            try:
                block.append(
                    [float(t) if d.kind == "f" else int(float(t)) for t in tok[col : col + c]]
                )
            except ValueError:
                raise _fail(path, f"not a number in {tok[col : col + c]}", lineno) from None
        arr = np.array(block, dtype=np.float64 if d.kind == "f" else np.int64).astype(d)
        rec[f"f{i}"] = arr if c > 1 else arr[:, 0]
        col += c
    return rec


def _write_pcd(fh, cloud: PointCloud) -> None:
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
        xyz_types = {a: ("F", 8) for a in "xyz"}  # float64 keeps large coordinates exact
        known = set()
    columns: dict[str, np.ndarray] = {
        a: cloud.xyz[:, i].astype(_PCD_TYPES[xyz_types[a]]) for i, a in enumerate("xyz")
    }
    for name, values in cloud.attributes.items():
        columns[name] = np.asarray(values)
    if not meta or set(columns) != known:
        # Not read from PCD (or attributes changed): describe every column from its dtype.
        fields, sizes, types, counts = [], [], [], []
        for name, values in columns.items():
            v = values.reshape(n, -1)
            kind_char = {"f": "F", "u": "U", "i": "I", "b": "U"}.get(v.dtype.kind)
            if kind_char is None:
                raise PointCloudFileError(f"attribute {name!r} of dtype {v.dtype} cannot go in PCD")
            fields.append(name)
            sizes.append(v.dtype.itemsize)
            types.append(kind_char)
            counts.append(v.shape[1])
    dtypes = [np.dtype(_PCD_TYPES[(t, s)]) for t, s in zip(types, sizes)]
    head = [
        "# .PCD v0.7 - Point Cloud Data file format",
        f"VERSION {version}",
        "FIELDS " + " ".join(fields),
        "SIZE " + " ".join(map(str, sizes)),
        "TYPE " + " ".join(types),
        "COUNT " + " ".join(map(str, counts)),
        f"WIDTH {width}",
        f"HEIGHT {height}",
        "VIEWPOINT " + " ".join(f"{v:g}" for v in viewpoint),
        f"POINTS {n}",
        f"DATA {kind}",
    ]
    fh.write(("\n".join(head) + "\n").encode("ascii"))
    cols = [columns[name].astype(d).reshape(n, c) for name, d, c in zip(fields, dtypes, counts)]
    if kind == "ascii":
        parts = []
        for col, d in zip(cols, dtypes):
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


# --------------------------------------------------------------------------------------------
# LAS / LAZ
# --------------------------------------------------------------------------------------------
def _laspy(path: Path):
    try:
        import laspy
    except ImportError:
        raise _fail(
            path, "reading LAS/LAZ needs laspy: pip install 'ipfn_fast[las]' (laspy, lazrs)"
        ) from None
    return laspy


def _read_las(path: Path) -> PointCloud:
    laspy = _laspy(path)
    try:
        las = laspy.read(str(path))
    except Exception as err:  # noqa: BLE001 - laspy and its LAZ backends raise many types
        msg = f"{type(err).__name__}: {err}"
        if path.suffix.lower() == ".laz" and "backend" in msg.lower():
            msg += " (LAZ needs lazrs: pip install lazrs)"
        raise _fail(path, f"cannot read LAS/LAZ ({msg})") from None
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


def _write_las(fh, cloud: PointCloud, path: Path) -> None:
    laspy = _laspy(path)
    if not np.isfinite(cloud.xyz).all():
        raise _fail(path, "LAS cannot store NaN or Inf coordinates")
    if cloud.meta.get("format") == "las":
        header = copy.deepcopy(cloud.meta["header"])
    else:
        header = laspy.LasHeader(point_format=3, version="1.2")
        lo = np.floor(cloud.xyz.min(axis=0)) if len(cloud) else np.zeros(3)
        span = float(np.ptp(cloud.xyz, axis=0).max()) if len(cloud) else 1.0
        # The finest power-of-ten step that keeps the extent inside int32.
        step = 10.0 ** np.ceil(np.log10(max(span, 1e-9) / 2.0e9))
        header.offsets = lo
        header.scales = np.array([max(step, 1e-9)] * 3)
    standard = set(header.point_format.dimension_names)
    extra = [
        laspy.ExtraBytesParams(name=name, type=np.asarray(v).dtype)
        for name, v in cloud.attributes.items()
        if name not in standard and np.asarray(v).ndim == 1
    ]
    if extra:
        header.add_extra_dims(extra)
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=header)
    for name, values in cloud.attributes.items():
        las[name] = values
    ints = np.round((cloud.xyz - header.offsets) / header.scales)
    if len(cloud) and (ints.min() < -(2**31) or ints.max() > 2**31 - 1):
        raise _fail(path, "coordinates do not fit the LAS scale/offset of the input header")
    las.x, las.y, las.z = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    las.write(fh, do_compress=path.suffix.lower() == ".laz")


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------
_READERS: dict[str, Callable[[Path], PointCloud]] = {
    ".xyz": _read_xyz,
    ".txt": _read_xyz,
    ".npy": _read_npy,
    ".ply": _read_ply,
    ".pcd": _read_pcd,
    ".las": _read_las,
    ".laz": _read_las,
}


def _extension(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in _READERS:
        raise _fail(
            path,
            f"unknown point-cloud extension {ext!r}; use one of {', '.join(SUPPORTED_EXTENSIONS)}",
        )
    return ext


def read_points(path) -> PointCloud:
    """Reads a point-cloud file.

    Args:
        path: file path; the format comes from the extension (see the module docs).

    Returns:
        a :class:`PointCloud` with ``xyz`` (N, 3) float64 in the file's units, the other
        per-point attributes in file order and dtype, and ``meta`` for writing back.

    Raises:
        PointCloudFileError: unknown extension, empty, truncated or malformed file, or a file
            without a single finite point; the message names the file and, for text formats,
            the line.
        FileNotFoundError: the file does not exist.
    """
    path = Path(path)
    ext = _extension(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise _fail(path, "file is empty")
    try:
        cloud = _READERS[ext](path)
    except PointCloudFileError:
        raise
    except (ValueError, EOFError, IndexError, KeyError, TypeError, OSError) as err:
        raise _fail(path, f"cannot read file ({type(err).__name__}: {err})") from None
    if len(cloud) == 0:
        raise _fail(path, "file holds no points")
    if not np.isfinite(cloud.xyz).all(axis=1).any():
        raise _fail(path, "file holds no finite point (all coordinates are NaN or Inf)")
    cloud.meta["source"] = str(path.resolve())
    return cloud


def _same_file(a: Path, b: str | None) -> bool:
    if b is None:
        return False
    try:
        return a.resolve() == Path(b).resolve() or (a.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def write_points(path, cloud: PointCloud, force: bool = False) -> Path:
    """Writes ``cloud`` atomically; the format comes from the extension of ``path``.

    A cloud read from the same format is written back with its header details (PCD fields,
    types, organisation and DATA kind; LAS header, scale and offset; PLY encoding). Writing
    goes to a temporary file in the same directory, which is fsynced and renamed over
    ``path`` only when complete.

    Args:
        path: destination file.
        cloud: the cloud; ``cloud.attributes`` must have ``len(cloud)`` rows each.
        force: overwrite an existing file (never the file the cloud was read from).

    Returns:
        the path written.

    Raises:
        FileExistsError: ``path`` exists and ``force`` is False.
        ValueError: ``path`` is the cloud's own input file.
        PointCloudFileError: unknown extension, or the cloud cannot be stored in the format.
    """
    path = Path(path)
    ext = _extension(path)
    if _same_file(path, cloud.meta.get("source")):
        raise ValueError(f"{path}: refusing to write onto the input file")
    if path.exists() and not force:
        raise FileExistsError(f"{path}: file exists (use force=True / --force to overwrite)")
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: output directory does not exist")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as fh:
            if ext in (".xyz", ".txt"):
                _write_xyz(fh, cloud)
            elif ext == ".npy":
                _write_npy(fh, cloud)
            elif ext == ".ply":
                _write_ply(fh, cloud)
            elif ext == ".pcd":
                _write_pcd(fh, cloud)
            else:
                _write_las(fh, cloud, path)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    # Persist the rename itself (the directory entry), where the platform allows it.
    with contextlib.suppress(OSError, AttributeError):
        dir_fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return path
