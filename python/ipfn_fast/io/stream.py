"""Streaming access to point-cloud files: read coordinates in chunks, write a copy of the
input with new coordinates, in bounded memory.

This is what :func:`ipfn_fast.denoise_file` uses for clouds larger than memory. A
:class:`CloudStream` reads the file's x y z in chunks of rows, in file order, and
:meth:`CloudStream.rewrite` writes the output file: the input with every row's coordinates
replaced and everything else (attributes, header, scale/offset, CRS, other elements) kept.

How each format streams:

- LAS / LAZ: laspy's chunked reader and writer (``laspy.open``, ``chunk_iterator``); the
  output reuses the input header (point format, version, scales, offsets, VLRs/CRS), its
  point count and bounds are recomputed by laspy.
- ``.npy`` (C order), binary PLY whose vertex element has fixed-size records, binary PCD:
  memory maps of one chunk at a time (a mapping is dropped after its chunk, so resident
  memory stays one chunk). The output is a byte copy of the input with x y z overwritten in
  place, in their stored dtype.
- Everything else (text formats, ascii PLY, ``binary_compressed`` PCD, a Fortran-ordered or
  integer ``.npy``, or an output in another format than the input): read whole with
  :func:`~ipfn_fast.io.read_points` and written with :func:`~ipfn_fast.io.write_points`.

Every output goes through :mod:`ipfn_fast.io.atomic`: a crash never leaves a half-written file.
"""

from __future__ import annotations

import copy
import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ipfn_fast.io.atomic import atomic_path, atomic_write
from ipfn_fast.io.cloud import PointCloud, fail
from ipfn_fast.io.registry import _format, _same_file, read_points, source_format, write_points

__all__ = ["CloudStream", "open_stream"]

#: ``new_xyz(start, xyz)``: the output coordinates of rows ``start .. start + len(xyz)`` given
#: their input coordinates ``xyz`` ``(n, 3)`` float64.
NewXYZ = Callable[[int, np.ndarray], np.ndarray]


@dataclass
class CloudStream:
    """A point-cloud file read in chunks.

    Attributes:
        path: the file.
        count: rows (points) in the file.
        kind: "las", "records" (memory-mapped fixed-size records) or "whole" (read at once).
        streaming: True when reading and writing run in bounded memory (not "whole").
    """

    path: Path
    count: int
    kind: str
    _records: tuple[int, np.dtype, Callable, Callable] | None = None
    _cloud: PointCloud | None = None

    @property
    def streaming(self) -> bool:
        return self.kind != "whole"

    # -- reading ---------------------------------------------------------------------------
    def read_whole(self) -> PointCloud:
        """The whole file as a :class:`PointCloud` (read once for the "whole" kind)."""
        return self._cloud if self._cloud is not None else read_points(self.path)

    def chunks(self, size: int) -> Iterator[tuple[int, np.ndarray]]:
        """Yields ``(start, xyz)`` for consecutive rows, ``xyz`` ``(n, 3)`` float64 with
        ``n <= size`` (NaN rows included as they are)."""
        if self.kind == "las":
            for start, record in self._las_chunks(size):
                yield start, _las_xyz(record)
        elif self.kind == "records":
            for start in range(0, self.count, size):
                view = self._map(self.path, start, min(self.count, start + size), "r")
                yield start, self._records[2](view).astype(np.float64)
                del view  # unmap: resident memory stays one chunk
        else:
            xyz = self._cloud.xyz
            for start in range(0, self.count, size):
                yield start, xyz[start:start + size]

    def _las_chunks(self, size: int):
        import laspy

        seen = 0
        try:
            with laspy.open(str(self.path)) as reader:
                for record in reader.chunk_iterator(size):
                    if len(record) == 0:
                        break
                    yield seen, record
                    seen += len(record)
        except Exception as err:  # noqa: BLE001 - laspy and its LAZ backends raise many types
            raise fail(self.path, f"cannot read LAS/LAZ ({type(err).__name__}: {err})") from None
        if seen != self.count:
            raise fail(self.path, f"cannot read LAS/LAZ (truncated: {seen} of the {self.count} "
                                  "points the header declares)")  # fmt: skip

    def _map(self, path: Path, start: int, stop: int, mode: str) -> np.ndarray:
        offset, dtype, _, _ = self._records
        return np.memmap(path, dtype=dtype, mode=mode, offset=offset + start * dtype.itemsize,
                         shape=(stop - start,))

    # -- writing ---------------------------------------------------------------------------
    def rewrite(self, dst: str | os.PathLike, new_xyz: NewXYZ, *, chunk: int = 1 << 20,
                force: bool = False) -> Path:
        """Writes ``dst``: this file with row i's coordinates replaced by ``new_xyz``.

        ``dst`` must have the input's format for the streaming kinds (see
        :func:`open_stream`); the data goes to a temporary file beside ``dst`` that is
        renamed onto it only when complete.

        Args:
            dst: output path (never the input file).
            new_xyz: called once per chunk, in row order.
            chunk: rows per chunk.
            force: overwrite an existing ``dst``.

        Raises:
            FileExistsError: ``dst`` exists and ``force`` is False.
            ValueError: ``dst`` is the input file.
            PointCloudFileError: the new coordinates do not fit the output (LAS scale and
                offset), naming ``dst``.
        """
        dst = Path(dst)
        if _same_file(dst, str(self.path)):
            raise ValueError(f"{dst}: refusing to write onto the input file")
        if self.kind == "las":
            return self._rewrite_las(dst, new_xyz, chunk, force)
        if self.kind == "records":
            return self._rewrite_records(dst, new_xyz, chunk, force)
        xyz = self._cloud.xyz
        out = np.empty_like(xyz)
        for start in range(0, self.count, chunk):
            out[start:start + chunk] = _checked(new_xyz(start, xyz[start:start + chunk]),
                                                xyz[start:start + chunk])
        return write_points(dst, self._cloud.with_xyz(out), force=force)

    def _rewrite_records(self, dst: Path, new_xyz: NewXYZ, chunk: int, force: bool) -> Path:
        _, _, get, put = self._records
        with atomic_path(dst, force=force) as tmp:
            with open(self.path, "rb") as src, open(tmp, "wb") as out:
                shutil.copyfileobj(src, out, 1 << 22)
            for start in range(0, self.count, chunk):
                view = self._map(tmp, start, min(self.count, start + chunk), "r+")
                old = get(view).astype(np.float64)
                put(view, _checked(new_xyz(start, old), old))  # cast to the stored dtype
                view.flush()
                del view
        return dst

    def _rewrite_las(self, dst: Path, new_xyz: NewXYZ, chunk: int, force: bool) -> Path:
        import laspy

        with atomic_write(dst, force=force) as fh:
            with laspy.open(str(self.path)) as reader:
                header = copy.deepcopy(reader.header)
            try:
                writer = laspy.open(fh, mode="w", header=header, closefd=False,
                                    do_compress=dst.suffix.lower() == ".laz")
            except Exception as err:  # noqa: BLE001 - laspy's LAZ backends raise many types
                raise fail(dst, f"cannot write LAS/LAZ ({type(err).__name__}: {err})") from None
            with writer:
                for start, record in self._las_chunks(chunk):
                    xyz = _checked(new_xyz(start, _las_xyz(record)), None)
                    ints = np.round((xyz - header.offsets) / header.scales)
                    if len(xyz) and (ints.min() < -(2**31) or ints.max() > 2**31 - 1):
                        raise fail(dst, "coordinates do not fit the LAS scale/offset of the "
                                        "input header")  # fmt: skip
                    record.x, record.y, record.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
                    writer.write_points(record)
        return dst


def _las_xyz(record: Any) -> np.ndarray:
    return np.column_stack([np.asarray(record.x), np.asarray(record.y),
                            np.asarray(record.z)]).astype(np.float64)


def _checked(xyz: np.ndarray, like: np.ndarray | None) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or (like is not None and len(xyz) != len(like)):
        raise ValueError(f"new coordinates must have shape ({len(like) if like is not None else 'n'}"
                         f", 3), got {xyz.shape}")
    return xyz


def _npy_layout(path: Path) -> tuple[int, np.dtype, Callable, Callable, int] | None:
    with open(path, "rb") as fh:
        try:
            version = np.lib.format.read_magic(fh)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(fh)
        except (ValueError, OSError, EOFError) as err:
            raise fail(path, f"not a readable .npy array ({err})") from None
        offset = fh.tell()
    if len(shape) != 2 or shape[1] < 3:
        raise fail(path, f"expected an (N, 3+) array, found shape {shape}")
    if fortran or dtype.kind != "f" or dtype.hasobject:
        return None  # Fortran order or non-float data: read whole (write_npy's rules)
    if path.stat().st_size < offset + shape[0] * shape[1] * dtype.itemsize:
        raise fail(path, f"truncated .npy data for shape {shape}")
    row = np.dtype((dtype, (shape[1],)))

    def get(view):
        return view[:, :3]

    def put(view, xyz):
        view[:, :3] = xyz

    return offset, row, get, put, int(shape[0])


def _fields_accessors(names: tuple[str, str, str]) -> tuple[Callable, Callable]:
    def get(view):
        return np.column_stack([view[n] for n in names])

    def put(view, xyz):
        for axis, n in enumerate(names):
            view[n] = xyz[:, axis]

    return get, put


def _ply_layout(path: Path) -> tuple[int, np.dtype, Callable, Callable, int] | None:
    from plyfile import PlyData, PlyParseError

    try:
        ply = PlyData.read(str(path), mmap="r")
    except PlyParseError as err:
        raise fail(path, f"invalid PLY: {err}") from None
    except (ValueError, EOFError, OSError, UnicodeDecodeError, IndexError) as err:
        raise fail(path, f"invalid or truncated PLY ({err})") from None
    if "vertex" not in [e.name for e in ply.elements]:
        raise fail(path, "PLY file has no 'vertex' element")
    data = ply["vertex"].data
    for axis in "xyz":
        if axis not in (data.dtype.names or ()):
            raise fail(path, f"PLY vertex element has no '{axis}' property")
    if ply.text or not isinstance(data, np.memmap):
        return None  # ascii, or list properties: records of varying size
    layout = int(data.offset), data.dtype, *_fields_accessors(("x", "y", "z")), len(data)
    del data, ply
    return layout


def _pcd_layout(path: Path) -> tuple[int, np.dtype, Callable, Callable, int] | None:
    from ipfn_fast.io.pcd import binary_layout

    found = binary_layout(path)
    if found is None:
        return None
    offset, struct, names, npoints = found
    return offset, struct, *_fields_accessors(names), npoints


def _las_count(path: Path) -> int:
    from ipfn_fast.io.las import _explain, _laspy

    laspy = _laspy(path, "reading")
    try:
        with laspy.open(str(path)) as reader:
            return int(reader.header.point_count)
    except Exception as err:  # noqa: BLE001 - laspy and its LAZ backends raise many types
        raise fail(path, f"cannot read LAS/LAZ ({_explain(path, err)})") from None


def open_stream(src: str | os.PathLike, dst: str | os.PathLike | None = None) -> CloudStream:
    """Opens ``src`` for chunked reading (and :meth:`CloudStream.rewrite` into ``dst``).

    The file streams when its format allows it (module docstring) and ``dst`` (if given)
    has the same format (``.las`` and ``.laz`` are one format); otherwise it is read whole.

    Raises:
        FileNotFoundError: ``src`` does not exist.
        PointCloudFileError: unknown extension, empty or malformed file (naming it).
    """
    path = Path(src)
    fmt = source_format(path)
    same = dst is None or _format(Path(dst)).name == fmt.name
    layout = None
    if same and fmt.name == "las":
        count = _las_count(path)
        if count == 0:
            raise fail(path, "file holds no points")
        return CloudStream(path, count, "las")
    if same and fmt.name in ("npy", "ply", "pcd"):
        layout = {"npy": _npy_layout, "ply": _ply_layout, "pcd": _pcd_layout}[fmt.name](path)
    if layout is not None:
        offset, dtype, get, put, count = layout
        if count == 0:
            raise fail(path, "file holds no points")
        return CloudStream(path, count, "records", _records=(offset, dtype, get, put))
    cloud = read_points(path)
    return CloudStream(path, len(cloud), "whole", _cloud=cloud)
