"""The ipfn-fast command line, through cli.main(argv) and once through the console script."""

import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
from _paths import SHARED
from ipfn_fast import cli
from ipfn_fast.io import PointCloud, read_points, write_points

MESHES = f"{SHARED}/data/meshes"


def fake_denoise(points, **kwargs):
    """Stand-in filter: pulls finite points 10 % towards their centroid, keeps NaN rows."""
    fake_denoise.kwargs = kwargs
    pts = np.array(points, dtype=np.float64)
    ok = np.isfinite(pts).all(1)
    pts[ok] = pts[ok] + 0.1 * (pts[ok].mean(0) - pts[ok])
    return pts


@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setattr(cli, "denoise", fake_denoise)
    return fake_denoise


@pytest.fixture
def organized_pcd(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.random((6 * 5, 3)).astype(np.float32).astype(np.float64)
    xyz[[3, 17]] = np.nan
    meta = {"format": "pcd", "version": "0.7", "fields": ["x", "y", "z", "rgb"],
            "sizes": [4, 4, 4, 4], "types": ["F", "F", "F", "U"], "counts": [1, 1, 1, 1],
            "width": 6, "height": 5, "viewpoint": [0.0, 0, 0, 1, 0, 0, 0],
            "data": "binary_compressed"}  # fmt: skip
    cloud = PointCloud(xyz, {"rgb": rng.integers(0, 2**32, 30, dtype=np.uint32)}, meta)
    return write_points(tmp_path / "in.pcd", cloud)


def test_denoise_keeps_nan_rows_and_attributes(tmp_path, fake, organized_pcd, capsys):
    out = tmp_path / "out.pcd"
    args = ["denoise", str(organized_pcd), str(out), "--niters", "2", "--patch-size", "20",
            "--seed-k", "3", "--no-progress"]  # fmt: skip
    assert cli.main(args) == 0
    src, res = read_points(organized_pcd), read_points(out)
    nan = ~np.isfinite(src.xyz).all(1)
    assert nan.sum() == 2 and np.isnan(res.xyz[nan]).all()
    assert not np.allclose(res.xyz[~nan], src.xyz[~nan])
    np.testing.assert_array_equal(res.attributes["rgb"], src.attributes["rgb"])
    assert (res.meta["width"], res.meta["height"]) == (6, 5)
    assert fake.kwargs["nan_policy"] == "keep" and fake.kwargs["niters"] == 2
    assert fake.kwargs["patch_size"] == 20 and fake.kwargs["seed_k"] == 3
    assert fake.kwargs["progress"] is False
    assert "wrote" in capsys.readouterr().out


def test_denoise_refuses_existing_output_without_force(tmp_path, fake, organized_pcd, capsys):
    out = tmp_path / "out.xyz"
    out.write_text("keep me\n")
    assert cli.main(["denoise", str(organized_pcd), str(out)]) == 2
    err = capsys.readouterr().err
    assert "out.xyz" in err and "--force" in err and err.count("\n") == 1
    assert out.read_text() == "keep me\n"
    assert cli.main(["denoise", str(organized_pcd), str(out), "--force", "--no-progress"]) == 0
    assert len(read_points(out)) == 30


def test_denoise_never_writes_onto_input(tmp_path, fake, organized_pcd, capsys):
    before = organized_pcd.read_bytes()
    assert cli.main(["denoise", str(organized_pcd), str(organized_pcd), "--force"]) == 2
    assert "input" in capsys.readouterr().err
    assert organized_pcd.read_bytes() == before


@pytest.mark.parametrize(
    ("name", "content", "needle"),
    [
        ("bad.xyz", "1 2 3\n4 5\n", "bad.xyz:2:"),
        ("empty.ply", "", "empty.ply"),
        ("junk.pcd", "\x00\x01garbage", "junk.pcd"),
    ],
)
def test_bad_input_file_exit_2_and_nothing_written(tmp_path, fake, capsys, name, content, needle):
    src = tmp_path / name
    src.write_text(content)
    out = tmp_path / "out.xyz"
    assert cli.main(["denoise", str(src), str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and err.startswith("ipfn-fast: error:")
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


def test_unknown_output_extension(tmp_path, fake, organized_pcd, capsys):
    assert cli.main(["denoise", str(organized_pcd), str(tmp_path / "o.abc")]) == 2
    assert "o.abc" in capsys.readouterr().err


def test_denoise_example(tmp_path, fake, capsys):
    out = tmp_path / "example_out.ply"
    assert cli.main(["denoise", "--example", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "10000" in text and str(out) in text
    assert len(read_points(out)) == 10000
    assert cli.main(["denoise", "--example"]) == 2  # argparse: OUT missing


def test_info(capsys):
    assert cli.main(["info", f"{SHARED}/data/real/table_scene_mug_stereo_textured.pcd"]) == 0
    out = capsys.readouterr().out
    assert "points:     307200" in out and "finite:     209280" in out
    assert "rgba: uint32" in out and "WIDTH 640 HEIGHT 480" in out
    assert re.search(r"noise:      about \d+\.\d\d % of the bounding radius", out)
    assert cli.main(["info", f"{SHARED}/data/real/simple.las"]) == 0
    out = capsys.readouterr().out
    assert "gps_time: float64" in out and "point format 3" in out


def test_eval_writes_tables_and_figures(tmp_path, capsys):
    mesh_dir = tmp_path / "meshes"
    mesh_dir.mkdir()
    for name in ("m32.off", "rabbit.obj"):
        shutil.copy(f"{MESHES}/{name}", mesh_dir / name)
    out, figs = tmp_path / "out", tmp_path / "figs"
    args = ["eval", "--meshes", str(mesh_dir), "--resolutions", "600",
            "--noise", "gaussian:0.01,laplace:0.02", "--methods", "jet,noisy",
            "--jet-k", "8,16", "--out", str(out), "--figures", str(figs), "--quiet"]  # fmt: skip
    assert cli.main(args) == 0
    table = capsys.readouterr().out
    for row in ("jet k=8", "jet k=16", "noisy", "jet (best k)"):
        assert row in table
    assert "600 gaussian 1%" in table and "600 laplace 2%" in table
    data = json.loads((out / "results.json").read_text())
    assert len(data["records"]) == 2 * 2 * 3
    assert (out / "per_shape.csv").read_text().count("\n") == 1 + 12
    assert (out / "means.csv").exists() and (out / "table.txt").exists()
    best = data["means"]["jet (best k)"]["600 gaussian 1%"]
    jets = {k: data["means"][f"jet k={k}"]["600 gaussian 1%"]["cd"] for k in (8, 16)}
    assert best["k"] == min(jets, key=jets.get) and best["cd"] == min(jets.values())
    assert len(list(figs.glob("*.png"))) == 2 * 2
    # --shapes picks a subset; an unknown shape is a usage error.
    assert cli.main([*args[:-5], "--shapes", "m32", "--quiet"]) == 0
    assert "m32" not in capsys.readouterr().err
    assert cli.main([*args[:-5], "--shapes", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_eval_bad_options(tmp_path, capsys):
    assert cli.main(["eval", "--meshes", str(tmp_path / "none")]) == 2
    assert cli.main(["eval", "--meshes", MESHES, "--noise", "pink:1"]) == 2
    assert cli.main(["eval", "--meshes", MESHES, "--resolutions", "abc"]) == 2
    assert cli.main(["eval", "--meshes", MESHES, "--methods", "magic"]) == 2
    assert capsys.readouterr().err.count("ipfn-fast: error:") == 4


def test_train_forwards_arguments(monkeypatch):
    import types

    seen = {}
    fake_train = types.ModuleType("ipfn_fast.train")
    fake_train.main = lambda argv: seen.setdefault("argv", argv) and 7
    monkeypatch.setitem(sys.modules, "ipfn_fast.train", fake_train)
    monkeypatch.setattr("ipfn_fast.train", fake_train, raising=False)
    assert cli.main(["train", "--epochs", "3", "--help-me", "x"]) == 7
    assert seen["argv"] == ["--epochs", "3", "--help-me", "x"]


def test_console_script():
    exe = shutil.which("ipfn-fast")
    assert exe is not None, "console script not installed (pip install -e .)"
    ok = subprocess.run([exe, "info", f"{SHARED}/data/real/car6.pcd"],
                        check=False, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert ok.returncode == 0 and "points:     10031" in ok.stdout
    bad = subprocess.run([exe, "info", f"{SHARED}/data/real/missing.pcd"],
                         check=False, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "missing.pcd" in bad.stderr
