"""Writes the committed test fixtures of tests/data/ and says where each comes from.

Run from anywhere: ``python3 tests/data/make_fixtures.py [--shared DIR]`` (DIR defaults to
``$IPFN_SHARED`` or ``../shared`` beside the repository). The tests only read these files;
they never run this script. Everything else the tests need they write themselves.

Fixtures (about 150 KB in all):

- ``car6.pcd``: PCL's ``test/car6.pcd`` (PointCloudLibrary/pcl @ 1fdb03883e, BSD-3-Clause),
  copied unchanged from ``DIR/data/real/car6.pcd``: 10031 points, x y z float32,
  ``DATA binary_compressed`` written by PCL itself, so its LZF stream comes from liblzf, not
  from our compressor.
- ``simple.las``: laspy's ``tests/data/simple.las`` (laspy/laspy @ fbc5b375f9, BSD-style
  licence), copied unchanged from ``DIR/data/real/simple.las``: 1065 points, LAS 1.2 point
  format 3, written by TerraScan (not by laspy).
- ``open3d_compressed.pcd``: 300 points with normals and colours written by Open3D
  (``write_point_cloud(..., compressed=True)``; Open3D bundles liblzf) from the values in
  ``open3d_compressed.npy``.
- ``open3d_compressed.npy``: (300, 9) float64 written by numpy: x y z, normal x y z and colour
  r g b in [0, 1] as handed to Open3D (x y z and normals are float32-exact).
- ``expected.json``: facts about the copied files as independent readers see them: for
  ``car6.pcd``, Open3D's point count and the SHA-256 of its float32 x y z; for ``simple.las``,
  laspy's header and the SHA-256 of each dimension's bytes.

Needs numpy, laspy and (for the Open3D files and the car6 facts) open3d; the copies are
checked against the SHA-256 sums below.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
COPIES = {
    "car6.pcd": "0abbde3ff8d07972a425b0a81530e905490d7fe38b248d7fb2b40d20fe00c97d",
    "simple.las": "a0570ef57b685b77a6d3e3992cbdfeecdb2c3065d3780bbeaba490818258b734",
}


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def copy_real_files(shared: Path) -> None:
    for name, digest in COPIES.items():
        src = shared / "data" / "real" / name
        got = sha256(src.read_bytes())
        if got != digest:
            raise SystemExit(f"{src}: SHA-256 {got} is not the expected {digest}")
        shutil.copyfile(src, HERE / name)


def open3d_files() -> dict:
    import open3d as o3d

    n = 300
    t = np.arange(n) * (2 * np.pi / n)
    # A trefoil-like closed curve on a torus, rounded to float32 so Open3D's float32 PCD
    # fields hold x y z and the normals exactly.
    xyz = np.column_stack([(2 + np.cos(3 * t)) * np.cos(2 * t),
                           (2 + np.cos(3 * t)) * np.sin(2 * t), np.sin(3 * t)])
    normals = np.column_stack([np.cos(t), np.sin(t), np.zeros(n)])
    colours = np.column_stack([t / t.max(), 1 - t / t.max(), np.full(n, 0.5)])
    xyz = xyz.astype(np.float32).astype(np.float64)
    normals = normals.astype(np.float32).astype(np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    cloud.colors = o3d.utility.Vector3dVector(colours)
    out = HERE / "open3d_compressed.pcd"
    if not o3d.io.write_point_cloud(str(out), cloud, compressed=True):
        raise SystemExit(f"Open3D could not write {out}")
    np.save(HERE / "open3d_compressed.npy", np.hstack([xyz, normals, colours]))
    car6 = o3d.io.read_point_cloud(str(HERE / "car6.pcd"))
    car6_xyz = np.asarray(car6.points).astype(np.float32)
    return {"open3d_version": o3d.__version__, "points": len(car6_xyz),
            "xyz_float32_sha256": sha256(car6_xyz.tobytes())}


def las_facts() -> dict:
    import laspy

    las = laspy.read(str(HERE / "simple.las"))
    h = las.header
    return {
        "laspy_version": laspy.__version__,
        "version": str(h.version),
        "point_format": h.point_format.id,
        "points": len(las.points),
        "scales": np.asarray(h.scales).tolist(),
        "offsets": np.asarray(h.offsets).tolist(),
        "generating_software": h.generating_software,
        "dimensions": {
            name: {"dtype": np.asarray(las[name]).dtype.str,
                   "sha256": sha256(np.ascontiguousarray(las[name]).tobytes())}
            for name in las.point_format.dimension_names
        },
    }


def main() -> None:
    default = os.environ.get("IPFN_SHARED", str(HERE.parents[2] / "shared"))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=Path(default),
                        help="the shared data folder holding data/real/ (default: %(default)s)")
    args = parser.parse_args()
    copy_real_files(args.shared)
    expected = {"car6.pcd": open3d_files(), "simple.las": las_facts()}
    (HERE / "expected.json").write_text(json.dumps(expected, indent=1) + "\n")
    for p in sorted(HERE.iterdir()):
        print(f"{p.stat().st_size:8d}  {p.name}")


if __name__ == "__main__":
    main()
