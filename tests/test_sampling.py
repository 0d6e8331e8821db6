"""Mesh loading and blue-noise surface sampling."""

import numpy as np
import pytest
import trimesh
from _paths import SHARED
from ipfn_fast.metrics import point_to_mesh_pointwise
from ipfn_fast.sampling import load_mesh, poisson_disk_sample, sample_surface_uniform
from scipy.spatial import cKDTree

MESHES = f"{SHARED}/data/meshes"


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_exact_count_on_surface_and_deterministic(sphere):
    v, f = sphere
    pts = poisson_disk_sample(v, f, 1234, seed=3)
    assert pts.shape == (1234, 3) and pts.dtype == np.float64
    assert point_to_mesh_pointwise(pts, v, f, normalize=False).max() < 1e-20
    np.testing.assert_array_equal(pts, poisson_disk_sample(v, f, 1234, seed=3))
    assert not np.array_equal(pts, poisson_disk_sample(v, f, 1234, seed=4))


def test_blue_noise_spacing_beats_uniform(sphere):
    v, f = sphere
    n = 3000
    blue = poisson_disk_sample(v, f, n, seed=0)
    white = sample_surface_uniform(v, f, n, np.random.default_rng(0))
    nn_blue = cKDTree(blue).query(blue, 2)[0][:, 1]
    nn_white = cKDTree(white).query(white, 2)[0][:, 1]
    # Poisson-disk-like: the closest pair is far from collapsing and spacing is even.
    assert nn_blue.min() > 3 * nn_white.min()
    assert nn_blue.std() / nn_blue.mean() < 0.5 * nn_white.std() / nn_white.mean()


def test_load_mesh_merges_stl_vertices():
    v, f = load_mesh(f"{MESHES}/angle_block.STL")
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert v.shape == (352, 3) and f.shape == (704, 3)


def test_load_mesh_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_mesh(tmp_path / "missing.obj")
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(ValueError, match="bad.obj"):
        load_mesh(bad)


def test_bad_arguments(sphere):
    v, f = sphere
    with pytest.raises(ValueError, match="n must be"):
        poisson_disk_sample(v, f, 0)
    with pytest.raises(ValueError, match="faces"):
        poisson_disk_sample(v, f + 10_000, 10)
