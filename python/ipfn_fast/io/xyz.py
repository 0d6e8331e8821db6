"""Text point files (``.xyz``, ``.txt``): whitespace-separated columns.

``#`` starts a comment (to the end of the line); blank lines are skipped. The first three
columns are x y z; the others are kept as float64 attributes ``col3``, ``col4``, ... Every
line must have as many columns as the first. Writing uses ``%.17g``, so a float64 survives a
text round trip bit for bit.
"""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

import numpy as np

from ipfn_fast.io.cloud import PointCloud, fail

__all__ = ["read_xyz", "write_xyz"]


def _read_text(path: Path) -> str:
    raw = path.read_bytes()
    if b"\x00" in raw:
        line = raw[: raw.index(b"\x00")].count(b"\n") + 1
        raise fail(path, "binary data in a text point file (NUL bytes found)", line)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise fail(path, "not a UTF-8 text point file (binary garbage?)", line) from None


def read_xyz(path: Path) -> PointCloud:
    """Reads a text point file: ``xyz`` (N, 3) float64 and ``col3``... (N,) float64."""
    text = _read_text(path)
    rows: list[tuple[int, str]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.split("#", 1)[0].strip()
        if stripped:
            rows.append((lineno, stripped))
    if not rows:
        raise fail(path, "file holds no points")
    tokens = [r[1].split() for r in rows]
    ncols = len(tokens[0])
    if ncols < 3:
        raise fail(path, f"expected at least 3 columns (x y z), found {ncols}", rows[0][0])
    for (lineno, _), tok in zip(rows, tokens):
        if len(tok) != ncols:
            raise fail(
                path, f"expected {ncols} columns like the first line, found {len(tok)}", lineno
            )
    try:
        flat = np.array([t for tok in tokens for t in tok], dtype=np.float64)
    except ValueError:
        # Only now look for the culprit, so the fast path stays one numpy call.
        for (lineno, _), tok in zip(rows, tokens):
            for t in tok:
                try:
                    float(t)
                except ValueError:
                    raise fail(path, f"not a number: {t!r}", lineno) from None
        raise  # pragma: no cover - one of the tokens must have failed
    table = flat.reshape(len(rows), ncols)
    attributes = {f"col{c}": table[:, c].copy() for c in range(3, ncols)}
    return PointCloud(table[:, :3].copy(), attributes, {"format": "xyz", "columns": ncols})


def write_xyz(fh: BinaryIO, cloud: PointCloud, path: Path) -> None:
    """Writes x y z and every attribute column (multi-column attributes flattened)."""
    cols = [cloud.xyz]
    for name, values in cloud.attributes.items():
        v = np.asarray(values)
        if v.dtype.kind not in "biuf":
            raise fail(path, f"attribute {name!r} of dtype {v.dtype} cannot go in a text file")
        cols.append(v.astype(np.float64).reshape(len(cloud), -1))
    # %.17g keeps every float64 bit, so a text round trip is exact.
    np.savetxt(fh, np.hstack(cols), fmt="%.17g")
