"""The one table from file extensions to readers and writers, and the public read/write calls.

A reader takes the file's :class:`~pathlib.Path` and returns a :class:`PointCloud`; it may
assume the file exists and is not empty. A writer takes ``(fh, cloud, path)``: an open binary
file (the temporary file of :func:`~ipfn_fast.io.atomic.atomic_write`), the cloud and the
destination path (for messages and for choices such as LAZ compression). Both raise
:class:`PointCloudFileError` naming the file for anything wrong with the data. The format
modules import only numpy at module level; plyfile and laspy load inside their functions.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ipfn_fast.io.atomic import atomic_write
from ipfn_fast.io.cloud import PointCloud, PointCloudFileError, fail
from ipfn_fast.io.las import read_las, write_las
from ipfn_fast.io.npy import read_npy, write_npy
from ipfn_fast.io.pcd import read_pcd, write_pcd
from ipfn_fast.io.ply import read_ply, write_ply
from ipfn_fast.io.xyz import read_xyz, write_xyz

__all__ = ["FORMATS", "SUPPORTED_EXTENSIONS", "Format", "read_points", "write_points"]

Reader = Callable[[Path], PointCloud]
Writer = Callable[[BinaryIO, PointCloud, Path], None]


@dataclass(frozen=True)
class Format:
    """One file format: its name (``meta["format"]`` of what it reads) and its functions."""

    name: str
    reader: Reader
    writer: Writer


_XYZ = Format("xyz", read_xyz, write_xyz)
_LAS = Format("las", read_las, write_las)

#: Lower-case extension (with the dot) -> format. The only place formats are registered.
FORMATS: dict[str, Format] = {
    ".xyz": _XYZ,
    ".txt": _XYZ,
    ".npy": Format("npy", read_npy, write_npy),
    ".ply": Format("ply", read_ply, write_ply),
    ".pcd": Format("pcd", read_pcd, write_pcd),
    ".las": _LAS,
    ".laz": _LAS,
}

SUPPORTED_EXTENSIONS = tuple(FORMATS)


def _format(path: Path) -> Format:
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise fail(
            path,
            f"unknown point-cloud extension {ext!r}; use one of {', '.join(SUPPORTED_EXTENSIONS)}",
        )
    return FORMATS[ext]


def source_format(path: Path) -> Format:
    """The format of an input file, after checking that it exists and is not empty.

    Raises:
        PointCloudFileError: unknown extension or empty file (naming it).
        FileNotFoundError: the file does not exist.
    """
    fmt = _format(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise fail(path, "file is empty")
    return fmt


def read_points(path: str | os.PathLike) -> PointCloud:
    """Reads a point-cloud file.

    Args:
        path: file path; the format comes from the extension (see :mod:`ipfn_fast.io`).

    Returns:
        a :class:`PointCloud` with ``xyz`` (N, 3) float64 in the file's units, the other
        per-point attributes in file order and dtype, and ``meta`` for writing back
        (``meta["source"]`` is the absolute path read).

    Raises:
        PointCloudFileError: unknown extension, empty, truncated or malformed file, or a file
            without a single finite point; the message names the file and, for text formats,
            the line.
        FileNotFoundError: the file does not exist.
    """
    path = Path(path)
    fmt = source_format(path)
    try:
        cloud = fmt.reader(path)
    except PointCloudFileError:
        raise
    except (ValueError, EOFError, IndexError, KeyError, TypeError, OSError) as err:
        raise fail(path, f"cannot read file ({type(err).__name__}: {err})") from None
    if len(cloud) == 0:
        raise fail(path, "file holds no points")
    if not np.isfinite(cloud.xyz).all(axis=1).any():
        raise fail(path, "file holds no finite point (all coordinates are NaN or Inf)")
    cloud.meta["source"] = str(path.resolve())
    return cloud


def _same_file(a: Path, b: str | None) -> bool:
    if b is None:
        return False
    try:
        return a.resolve() == Path(b).resolve() or (a.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def write_points(path: str | os.PathLike, cloud: PointCloud, force: bool = False) -> Path:
    """Writes ``cloud`` atomically; the format comes from the extension of ``path``.

    A cloud read from the same format is written back with its header details (PCD fields,
    types, organisation and DATA kind; LAS header, scale and offset; PLY encoding). The data
    goes to a temporary file in the same directory, which is fsynced and renamed onto
    ``path`` only when complete (:func:`ipfn_fast.io.atomic.atomic_write`); the file gets the
    permissions the umask gives new files.

    Args:
        path: destination file.
        cloud: the cloud; ``cloud.attributes`` must have ``len(cloud)`` rows each.
        force: overwrite an existing file (never the file the cloud was read from).

    Returns:
        the path written.

    Raises:
        FileExistsError: ``path`` exists and ``force`` is False.
        FileNotFoundError: the directory of ``path`` does not exist.
        ValueError: ``path`` is the cloud's own input file.
        PointCloudFileError: unknown extension, or the cloud cannot be stored in the format;
            the message names ``path``.
    """
    path = Path(path)
    fmt = _format(path)
    if _same_file(path, cloud.meta.get("source")):
        raise ValueError(f"{path}: refusing to write onto the input file")
    with atomic_write(path, force=force) as fh:
        try:
            fmt.writer(fh, cloud, path)
        except PointCloudFileError:
            raise
        except (ValueError, TypeError, KeyError, IndexError, OverflowError) as err:
            raise fail(path, f"cannot write {fmt.name} ({type(err).__name__}: {err})") from None
        except OSError as err:
            if err.filename is not None:
                raise
            # Errors on the open handle (ENOSPC, EIO) name no file; the temporary's name
            # would not help either, so name the destination.
            raise OSError(err.errno, err.strerror or str(err), str(path)) from err
    return path
