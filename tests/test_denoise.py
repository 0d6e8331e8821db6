"""ipfn_fast.denoise: the SPEC section 2 pipeline and its contract."""

from __future__ import annotations

import ipfn_fast
import numpy as np
import pytest
import torch
import trimesh
from _paths import SHARED
from ipfn_fast import _reference, pipeline
from ipfn_fast.nn import IterativePFN, config_from_preset

MESH = f"{SHARED}/data/meshes/fertility.obj"
PATCH = 200  # small patches keep the tests fast; the pipeline is size-generic


@pytest.fixture(scope="module")
def model() -> IterativePFN:
    torch.manual_seed(0)
    net = IterativePFN(config_from_preset("lite", k=8, num_modules=2))
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
    return net.eval()


@pytest.fixture(scope="module")
def cloud() -> np.ndarray:
    mesh = trimesh.load(MESH, force="mesh")
    pts, _ = trimesh.sample.sample_surface(mesh, 900, seed=0)
    pts = np.asarray(pts, dtype=np.float64)
    pts += 0.01 * np.linalg.norm(pts - pts.mean(0), axis=1).max() * \
        np.random.default_rng(0).standard_normal(pts.shape)
    return pts.astype(np.float32)


def assert_mostly_close(actual, expected, radius, tol=1e-4):
    """Equal up to float32 rounding at unit-sphere scale, allowing a few rows where a
    near-tied k-th neighbour swapped between two differently rounded computations (random
    weights amplify that; a wiring bug would move every row)."""
    row_diff = np.abs(np.asarray(actual, np.float64) - expected).max(axis=-1) / radius
    assert np.mean(row_diff > tol) < 0.01 and row_diff.max() < 1e-2, row_diff.max()


def run(points, model, **kw):
    return ipfn_fast.denoise(points, model, patch_size=PATCH, device="cpu", **kw)


def test_contract_numpy(cloud, model):
    before = cloud.copy()
    out = run(cloud, model)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == cloud.shape
    assert np.array_equal(cloud, before), "the input must not be modified"
    assert np.isfinite(out).all() and not np.array_equal(out, cloud)
    out64 = run(cloud.astype(np.float64), model)
    assert out64.dtype == np.float64
    assert_mostly_close(out64, out, pipeline.normalize(cloud)[1].scale)


def test_contract_torch(cloud, model):
    tensor = torch.from_numpy(cloud.copy())
    out = run(tensor, model)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    assert out.shape == tensor.shape
    assert torch.equal(tensor, torch.from_numpy(cloud))
    np.testing.assert_array_equal(out.numpy(), run(cloud, model))


def test_deterministic_and_independent_of_threads(cloud, model):
    out = run(cloud, model, num_threads=2, batch_size=4)
    np.testing.assert_array_equal(out, run(cloud, model, num_threads=2, batch_size=4))
    np.testing.assert_array_equal(out, run(cloud, model, num_threads=1, batch_size=4))


def test_batch_size_does_not_change_the_result(cloud, model):
    radius = pipeline.normalize(cloud)[1].scale
    assert_mostly_close(run(cloud, model, batch_size=1), run(cloud, model, batch_size=7), radius,
                        tol=1e-6)


def test_pipeline_matches_the_oracles(cloud, model):
    """denoise == normalise -> FPS seeds -> kNN patches -> network -> weights -> argmax,
    each step checked against the naive reference implementations."""
    unit, norm = pipeline.normalize(cloud)
    plan = pipeline.plan_patches(unit, PATCH, 6)
    n = len(cloud)
    num_seeds = (6 * n) // PATCH
    np.testing.assert_array_equal(plan.seeds[:num_seeds],
                                  _reference.farthest_point_sampling_naive(unit, num_seeds, 0))
    assert plan.num_fps_seeds == num_seeds
    _, ref_sq = _reference.build_patches_naive(unit, plan.seeds, PATCH)
    np.testing.assert_allclose(plan.sq_dists, ref_sq, rtol=1e-5, atol=1e-7)
    values = pipeline.filter_patches(model.fuse(), unit, plan)
    patches = torch.from_numpy(unit[plan.indices] - unit[plan.seeds][:, None])
    with torch.inference_mode():
        direct = model(patches, reference=True).numpy() + unit[plan.seeds][:, None]
    # The pipeline's xyz graphs come from the Rust KD-tree, the reference's from brute force:
    # a near-tied k-th neighbour may swap for a few points (as float32 rounding can also do).
    assert_mostly_close(values, direct, 1.0)
    weights = _reference.patch_weights_naive(plan.sq_dists, 1.0 / 3.0)
    stitched, owner = _reference.stitch_naive(plan.indices, weights, values, n)
    assert (owner >= 0).all()
    expected = norm.restore(stitched)
    np.testing.assert_allclose(run(cloud, model).astype(np.float64), expected,
                               atol=1e-5 * norm.scale)


def test_normalize_uses_float64_for_large_coordinates(cloud, model):
    """LiDAR-style offsets: the same cloud shifted by 4.9e6 gives the same filtered shape."""
    offset = np.array([4.9e6, 5.2e6, 120.0])
    shifted = cloud.astype(np.float64) + offset
    unit_a, _ = pipeline.normalize(cloud.astype(np.float64))
    unit_b, norm_b = pipeline.normalize(shifted)
    np.testing.assert_allclose(unit_a, unit_b, atol=1e-6)
    out = run(shifted, model)
    assert_mostly_close(out - offset, run(cloud.astype(np.float64), model), norm_b.scale)


def test_small_cloud_is_one_patch(cloud, model):
    small = cloud[:150]
    plan = pipeline.plan_patches(pipeline.normalize(small)[0], PATCH, 6)
    assert plan.indices.shape == (1, 150)
    assert run(small, model).shape == small.shape


def test_too_few_points(model):
    with pytest.raises(ValueError, match="at least k \\+ 1 = 9"):
        run(np.random.default_rng(0).standard_normal((8, 3)), model)


def test_identical_points(model):
    with pytest.raises(ValueError, match="zero extent"):
        run(np.ones((50, 3)), model)


def test_nan_policy(cloud, model):
    bad = cloud.copy()
    bad[[3, 10]] = np.nan
    bad[20, 1] = np.inf
    with pytest.raises(ValueError, match="3 rows with NaN or Inf"):
        run(bad, model)
    out = run(bad, model, nan_policy="keep")
    finite = np.isfinite(bad).all(1)
    assert np.isnan(out[[3, 10]]).all() and np.array_equal(out[20], bad[20])
    np.testing.assert_array_equal(out[finite], run(bad[finite], model))
    with pytest.raises(ValueError, match="nan_policy"):
        run(cloud, model, nan_policy="drop")


def test_coverage_of_isolated_points(model):
    """A far cluster that no FPS patch reaches still comes out filtered (extra seeds)."""
    rng = np.random.default_rng(1)
    main = rng.standard_normal((1000, 3)) * 0.1
    outliers = rng.standard_normal((15, 3)) * 0.01 + 5.0
    points = np.concatenate([main, outliers])
    unit = pipeline.normalize(points)[0]
    plan = pipeline.plan_patches(unit, PATCH, seed_k=0.5)
    covered = np.zeros(len(points), bool)
    covered[plan.indices[:plan.num_fps_seeds].ravel()] = True
    assert not covered.all(), "the test needs points the FPS patches miss"
    covered[plan.indices.ravel()] = True
    assert covered.all() and plan.num_patches > plan.num_fps_seeds
    out = ipfn_fast.denoise(points, model, patch_size=PATCH, seed_k=0.5, device="cpu")
    assert out.shape == points.shape and np.isfinite(out).all()


def test_external_iterations_rerun_on_the_output(cloud, model):
    cloud64 = cloud.astype(np.float64)  # float64 in and out: no rounding between iterations
    once = run(cloud64, model)
    np.testing.assert_array_equal(run(cloud64, model, niters=2), run(once, model))


def test_without_stitching(cloud, model):
    out = run(cloud, model, stitching=False)
    assert out.shape == cloud.shape and np.isfinite(out).all()


def test_weight_support_option(cloud, model):
    paper = run(cloud, model)
    code = run(cloud, model, weight_support=1.0)
    assert paper.shape == code.shape
    with pytest.raises(ValueError, match="weight_support"):
        run(cloud, model, weight_support=0)


def test_fast_and_plain_model_agree(cloud, model):
    radius = pipeline.normalize(cloud)[1].scale
    assert_mostly_close(run(cloud, model, fast=False), run(cloud, model), radius)


def test_progress_bar(cloud, model, capsys):
    run(cloud, model, progress=True)
    assert "patch" in capsys.readouterr().err


def test_argument_errors(cloud, model):
    with pytest.raises(ValueError, match="shape \\(N, 3\\)"):
        run(cloud[:, :2], model)
    with pytest.raises(ValueError, match="patch_size"):
        ipfn_fast.denoise(cloud, model, patch_size=5)
    with pytest.raises(ValueError, match="niters"):
        run(cloud, model, niters=0)
    with pytest.raises(ValueError, match="seed_k"):
        run(cloud, model, seed_k=0)
    with pytest.raises(ValueError, match="batch_size"):
        run(cloud, model, batch_size=0)
    with pytest.raises(ValueError, match="model must be"):
        run(cloud, 42)


def test_missing_shipped_weights_explain_how_to_get_them(cloud, monkeypatch, tmp_path):
    from ipfn_fast import weights

    monkeypatch.setattr(weights, "shipped_weights_dir", lambda: tmp_path)
    with pytest.raises(FileNotFoundError, match="ipfn-fast train"):
        ipfn_fast.denoise(cloud)


def test_saved_model_by_path(cloud, model, tmp_path):
    ipfn_fast.save_model(model, tmp_path / "w")
    np.testing.assert_array_equal(run(cloud, str(tmp_path / "w.safetensors")), run(cloud, model))


# GPU test: skipped on machines without CUDA (the CI runner); benches/gpu_check.py runs the
# full-size comparison on a GPU machine.
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(cloud, model):
    cpu = run(cloud, model)
    gpu = ipfn_fast.denoise(cloud, model, patch_size=PATCH, device="cuda")
    assert_mostly_close(gpu, cpu, pipeline.normalize(cloud)[1].scale)
