"""PLY, ascii and binary (both byte orders), through ``plyfile``.

Every scalar ``vertex`` property is kept in its dtype; other elements (faces, edges) and list
properties on vertices are dropped, each with a note in ``meta["notes"]``. A cloud read from
PLY is written back with its encoding, byte order, comments, obj_info and the dtype of x y z.
"""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

import numpy as np

from ipfn_fast.io.cloud import PointCloud, fail

__all__ = ["read_ply", "write_ply"]


def _error_line(path: Path, err: Exception) -> int | None:
    """The file line of a plyfile parse error: header errors carry it (``line``); element
    errors carry the element and its row, which is a line only in an ascii file."""
    line = getattr(err, "line", None)
    if line is not None:
        return int(line)
    element, row = getattr(err, "element", None), getattr(err, "row", None)
    if element is None or row is None:
        return None
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if end < 0:
        return None
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    if not any(h.split()[:2] == ["format", "ascii"] for h in header):
        return None  # binary body: no lines; the message names the element and row
    before = 0  # rows of the elements that come before this one
    for h in header:
        words = h.split()
        if words[:1] == ["element"] and len(words) >= 3:
            if words[1] == element.name:
                break
            before += int(words[2])
    return len(header) + 1 + before + int(row) + 1


def read_ply(path: Path) -> PointCloud:
    """Reads the ``vertex`` element: ``xyz`` (N, 3) float64, the other properties as (N,)."""
    from plyfile import PlyData, PlyParseError

    try:
        ply = PlyData.read(str(path))
    except PlyParseError as err:
        raise fail(path, f"invalid PLY: {err}", _error_line(path, err)) from None
    except (ValueError, EOFError, OSError, UnicodeDecodeError, IndexError) as err:
        raise fail(path, f"invalid or truncated PLY ({err})") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise fail(path, "PLY file has no 'vertex' element")
    vertex = ply["vertex"]
    data = vertex.data
    props = [p.name for p in vertex.properties]
    for axis in "xyz":
        if axis not in props:
            raise fail(path, f"PLY vertex element has no '{axis}' property")
    notes = [f"ignored PLY element '{e}'" for e in names if e != "vertex"]
    attributes: dict[str, np.ndarray] = {}
    for p in vertex.properties:
        if p.name in ("x", "y", "z"):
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


def write_ply(fh: BinaryIO, cloud: PointCloud, path: Path) -> None:
    """Writes one ``vertex`` element; a multi-column attribute ``a`` becomes ``a_0``, ``a_1``..."""
    from plyfile import PlyData, PlyElement

    from_ply = cloud.meta.get("format") == "ply"
    xyz_dtype = np.dtype(cloud.meta["xyz_dtype"]) if from_ply else np.dtype("<f8")
    flat_fields: list[tuple[str, str]] = []
    columns: list[np.ndarray] = []
    for axis, a in enumerate("xyz"):
        flat_fields.append((a, xyz_dtype.str))
        columns.append(cloud.xyz[:, axis])
    for name, values in cloud.attributes.items():
        v = np.asarray(values).reshape(len(cloud), -1)
        if v.dtype.kind not in "biuf":
            raise fail(path, f"attribute {name!r} of dtype {v.dtype} cannot go in PLY")
        if v.dtype.kind == "b":  # PLY has no bool type
            v = v.astype(np.uint8)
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
    if byte_order == "=":  # plyfile's "native" is not a valid header value
        byte_order = "<"
    ply = PlyData(
        [element],
        text=text,
        byte_order=byte_order,
        comments=cloud.meta.get("comments", []) if from_ply else [],
        obj_info=cloud.meta.get("obj_info", []) if from_ply else [],
    )
    ply.write(fh)
