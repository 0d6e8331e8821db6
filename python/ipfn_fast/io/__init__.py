"""Point-cloud files: read, keep every per-point attribute, write back faithfully and atomically.

Formats (by extension; :data:`FORMATS` in :mod:`ipfn_fast.io.registry` is the one table):

- ``.xyz`` / ``.txt`` (:mod:`~ipfn_fast.io.xyz`): whitespace-separated columns, ``#``
  comments; the first three columns are x y z, the others are kept as float64 attributes
  ``col3``, ``col4``, ...
- ``.npy`` (:mod:`~ipfn_fast.io.npy`): an (N, 3+) numeric array; extra columns become
  ``col3``, ... (original dtype).
- ``.ply`` (:mod:`~ipfn_fast.io.ply`): ascii and binary (via ``plyfile``); every vertex
  property is kept; other elements (faces, edges) are dropped, with a note in
  ``meta["notes"]``.
- ``.pcd`` (:mod:`~ipfn_fast.io.pcd`): ascii, binary and binary_compressed (LZF,
  :mod:`~ipfn_fast.io.lzf`), organized clouds (WIDTH x HEIGHT) with NaN holes included.
- ``.las`` / ``.laz`` (:mod:`~ipfn_fast.io.las`): via ``laspy`` (``pip install
  'ipfn_fast[las]'``; LAZ needs ``lazrs``). Writing a cloud read from LAS reuses its header
  (point format, version, scale, offset, VLRs), so integer coordinates round-trip exactly.

Only x, y, z change between reading and writing; attributes keep their order and dtype.
Writing goes to a temporary file in the target directory, is fsynced and then renamed over
the target (:mod:`~ipfn_fast.io.atomic`), so a crash never leaves a half-written file.
Importing this package needs only numpy: plyfile and laspy are imported when a PLY or LAS
file is read or written.
"""

from ipfn_fast.io.atomic import atomic_path, atomic_write
from ipfn_fast.io.cloud import PointCloud, PointCloudFileError
from ipfn_fast.io.lzf import lzf_compress, lzf_decompress
from ipfn_fast.io.registry import FORMATS, SUPPORTED_EXTENSIONS, read_points, write_points

__all__ = [
    "FORMATS",
    "SUPPORTED_EXTENSIONS",
    "PointCloud",
    "PointCloudFileError",
    "atomic_path",
    "atomic_write",
    "lzf_compress",
    "lzf_decompress",
    "read_points",
    "write_points",
]
