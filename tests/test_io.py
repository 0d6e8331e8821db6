"""Point-cloud files: round trips for every format, real files, bad files, atomic writes."""

import os
from pathlib import Path

import numpy as np
import pytest
from _paths import SHARED
from ipfn_fast.io import (
    PointCloud,
    PointCloudFileError,
    lzf_compress,
    lzf_decompress,
    read_points,
    write_points,
)

PCD_XYZ = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
REAL = sorted(Path(f"{SHARED}/data/real").iterdir())


def assert_same(a: PointCloud, b: PointCloud):
    np.testing.assert_array_equal(a.xyz, b.xyz)
    assert list(a.attributes) == list(b.attributes)
    for name in a.attributes:
        assert a.attributes[name].dtype == b.attributes[name].dtype, name
        np.testing.assert_array_equal(a.attributes[name], b.attributes[name], err_msg=name)


def _synthetic(n=257, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * 1000 + 123456.789
    attrs = {
        "intensity": rng.integers(0, 60000, n).astype(np.uint16),
        "normal_x": rng.random(n).astype(np.float32),
        "label": rng.integers(-5, 5, n).astype(np.int32),
    }
    return PointCloud(xyz, attrs)


# ------------------------------------------------------------------ real files
@pytest.mark.parametrize("path", REAL, ids=[p.name for p in REAL])
def test_real_file_round_trip(path, tmp_path):
    cloud = read_points(path)
    assert cloud.xyz.dtype == np.float64 and np.isfinite(cloud.xyz).all(1).any()
    out = tmp_path / f"copy{path.suffix}"
    write_points(out, cloud)
    back = read_points(out)
    assert_same(cloud, back)
    if cloud.meta["format"] == "pcd":
        for key in ("fields", "types", "sizes", "counts", "width", "height", "viewpoint", "data"):
            assert back.meta[key] == cloud.meta[key], key
    if cloud.meta["format"] == "las":
        np.testing.assert_array_equal(back.meta["scales"], cloud.meta["scales"])
        np.testing.assert_array_equal(back.meta["offsets"], cloud.meta["offsets"])
        assert back.meta["point_format"] == cloud.meta["point_format"]


def test_organized_pcd_keeps_nan_holes():
    cloud = read_points(f"{SHARED}/data/real/office1.pcd")
    assert len(cloud) == 640 * 480
    assert (~np.isfinite(cloud.xyz).all(1)).sum() == 307200 - 254456


def test_las_moved_points_keep_precision(tmp_path):
    cloud = read_points(f"{SHARED}/data/real/vegetation_1_3.las")
    moved = cloud.with_xyz(cloud.xyz + 0.25)  # a multiple of the 0.001 scale
    write_points(tmp_path / "m.las", moved)
    back = read_points(tmp_path / "m.las")
    np.testing.assert_allclose(back.xyz, moved.xyz, rtol=0, atol=5e-4)
    assert_same(PointCloud(back.xyz, cloud.attributes), back)


# ------------------------------------------------------------------ synthetic round trips
@pytest.mark.parametrize("ext", [".xyz", ".txt", ".npy"])
def test_columns_round_trip(tmp_path, ext):
    rng = np.random.default_rng(1)
    table = rng.normal(size=(50, 5)) * 1e6
    cloud = PointCloud(table[:, :3], {"col3": table[:, 3], "col4": table[:, 4]})
    write_points(tmp_path / f"a{ext}", cloud)
    back = read_points(tmp_path / f"a{ext}")
    assert_same(cloud, back)


@pytest.mark.parametrize("text", [True, False])
def test_ply_round_trip(tmp_path, text):
    from plyfile import PlyData, PlyElement

    rng = np.random.default_rng(2)
    vert = np.empty(20, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"),
                               ("nx", "<f4"), ("quality", "<i2")])  # fmt: skip
    for name in vert.dtype.names:
        vert[name] = rng.integers(0, 200, 20) if vert.dtype[name].kind in "iu" else rng.random(20)
    face = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    src = tmp_path / "src.ply"
    PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")],
            text=text, comments=["made by a test"]).write(str(src))  # fmt: skip
    cloud = read_points(src)
    assert list(cloud.attributes) == ["red", "nx", "quality"]
    assert any("face" in note for note in cloud.meta["notes"])
    write_points(tmp_path / "out.ply", cloud)
    back = read_points(tmp_path / "out.ply")
    assert_same(cloud, back)
    assert back.meta["text"] == text and back.meta["comments"] == ["made by a test"]


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip_all_encodings(tmp_path, data):
    rng = np.random.default_rng(3)
    n = 4 * 3
    xyz = rng.random((n, 3)).astype(np.float32).astype(np.float64)
    xyz[5] = np.nan  # a hole in an organized cloud
    meta = {"format": "pcd", "version": "0.7", "fields": ["x", "y", "z", "rgb", "normal"],
            "sizes": [4, 4, 4, 4, 4], "types": ["F", "F", "F", "U", "F"], "counts": [1, 1, 1, 1, 3],
            "width": 4, "height": 3, "viewpoint": [0.0, 0, 0, 1, 0, 0, 0], "data": data}  # fmt: skip
    attrs = {"rgb": rng.integers(0, 2**32, n, dtype=np.uint32),
             "normal": rng.random((n, 3)).astype(np.float32)}  # fmt: skip
    cloud = PointCloud(xyz, attrs, meta)
    write_points(tmp_path / "a.pcd", cloud)
    back = read_points(tmp_path / "a.pcd")
    np.testing.assert_array_equal(back.xyz, xyz)
    assert_same(PointCloud(xyz, attrs), back)
    assert (back.meta["width"], back.meta["height"], back.meta["data"]) == (4, 3, data)


@pytest.mark.parametrize("ext", [".pcd", ".ply", ".las", ".laz", ".xyz"])
def test_foreign_cloud_to_every_format(tmp_path, ext):
    cloud = _synthetic()
    write_points(tmp_path / f"s{ext}", cloud)
    back = read_points(tmp_path / f"s{ext}")
    atol = 1e-3 if ext in (".las", ".laz") else 0  # LAS stores scaled integers
    np.testing.assert_allclose(back.xyz, cloud.xyz, rtol=0, atol=atol)
    # Text columns have no names: attributes come back as col3, col4, ... in order.
    names = [f"col{3 + i}" for i in range(3)] if ext == ".xyz" else list(cloud.attributes)
    for name, values in zip(names, cloud.attributes.values()):
        np.testing.assert_allclose(back.attributes[name], values, rtol=1e-7)


def test_lzf_round_trip_and_corruption():
    rng = np.random.default_rng(4)
    low_entropy = bytes(rng.integers(0, 3, 20000, dtype=np.uint8))
    for data in [
        b"",
        b"a",
        b"ab",
        b"abcabcabcabc" * 100,
        bytes(5000),
        rng.bytes(3000),
        low_entropy,
    ]:
        packed = lzf_compress(data)
        assert lzf_decompress(packed, len(data)) == data
    packed = lzf_compress(b"xyzxyzxyzxyz" * 50)
    assert len(packed) < 60
    with pytest.raises(ValueError):
        lzf_decompress(packed, 10)
    with pytest.raises(ValueError):
        lzf_decompress(bytes([0xE0, 0x05, 0xFF]), 100)  # back-reference before the start


# ------------------------------------------------------------------ bad files
def _write(tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return p


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("empty.xyz", b"", "empty"),
        ("comments.xyz", "# only a comment\n\n", "no points"),
        ("cols.xyz", "1 2 3\n4 5 6\n7 8\n", r"cols.xyz:3: expected 3 columns"),
        ("two.txt", "1 2\n3 4\n", r"two.txt:1: expected at least 3"),
        ("word.xyz", "1 2 3\n4 five 6\n", r"word.xyz:2: not a number"),
        ("garbage.xyz", bytes(range(256)) * 4, "binary"),
        ("nan.xyz", "nan nan nan\nnan 1 2\n", "no finite point"),
        ("unknown.abc", "1 2 3\n", "unknown point-cloud extension"),
        ("garbage.npy", b"\x93NUMPY garbage", "garbage.npy"),
        ("vec.npy", None, r"\(N, 3\+\)"),
        ("garbage.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n", "garbage.ply"),
        ("garbage.pcd", bytes(range(256)) * 4, "garbage.pcd"),
        (
            "trunc.pcd",
            PCD_XYZ + "WIDTH 10\nHEIGHT 1\nPOINTS 10\nDATA binary\n" + "x" * 20,
            "truncated",
        ),
        (
            "short.pcd",
            PCD_XYZ + "WIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n1 2 3\n4 5\n",
            r"short.pcd:11:",
        ),
        (
            "noxyz.pcd",
            PCD_XYZ.replace("x y z", "a b c") + "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n",
            "no 'x' field",
        ),
        ("garbage.las", bytes(range(256)) * 4, "garbage.las"),
        ("trunc.laz", None, "trunc.laz"),
    ],
)
def test_bad_files_raise_clear_errors(tmp_path, name, content, message):
    if name == "vec.npy":
        path = tmp_path / name
        np.save(path, np.arange(10.0))
    elif name == "trunc.laz":
        raw = Path(f"{SHARED}/data/real/autzen_trim.laz").read_bytes()
        path = _write(tmp_path, name, raw[: len(raw) // 3])
    else:
        path = _write(tmp_path, name, content)
    with pytest.raises(PointCloudFileError, match=message) as info:
        read_points(path)
    assert name in str(info.value)
    assert isinstance(info.value, ValueError)


def test_truncated_compressed_pcd(tmp_path):
    raw = Path(f"{SHARED}/data/real/car6.pcd").read_bytes()
    # PCL pads the file after the compressed block, so cut well into the block itself.
    path = _write(tmp_path, "cut.pcd", raw[: len(raw) // 2])
    with pytest.raises(PointCloudFileError, match="cut.pcd: truncated"):
        read_points(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_points(tmp_path / "nope.xyz")


# ------------------------------------------------------------------ writing rules
def test_refuses_overwrite_and_input_path(tmp_path):
    src = _write(tmp_path, "a.xyz", "1 2 3\n4 5 6\n")
    cloud = read_points(src)
    with pytest.raises(ValueError, match="input file"):
        write_points(src, cloud, force=True)
    other = _write(tmp_path, "b.xyz", "old\n")
    with pytest.raises(FileExistsError, match="b.xyz"):
        write_points(other, cloud)
    assert other.read_text() == "old\n"
    write_points(other, cloud, force=True)
    assert_same(cloud, read_points(other))
    with pytest.raises(PointCloudFileError, match="unknown"):
        write_points(tmp_path / "c.abc", cloud)


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    import ipfn_fast.io as io_mod

    def boom(fh, cloud):
        fh.write(b"half")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(io_mod, "_write_xyz", boom)
    target = tmp_path / "out.xyz"
    with pytest.raises(RuntimeError):
        write_points(target, _synthetic())
    assert os.listdir(tmp_path) == []


def test_las_rejects_nan(tmp_path):
    cloud = _synthetic()
    cloud.xyz[0] = np.nan
    with pytest.raises(PointCloudFileError, match="NaN"):
        write_points(tmp_path / "x.las", cloud)
    assert not (tmp_path / "x.las").exists()
