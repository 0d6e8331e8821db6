"""The shipped ``default`` weights, loaded from the installed package, really denoise.

A broken, missing or mis-packaged weights file fails here: a noisy procedural surface (no
file from outside the repository) must come out clearly closer to the clean surface.
"""

from __future__ import annotations

import ipfn_fast
import numpy as np
import pytest
import trimesh
from ipfn_fast.metrics import chamfer_distance, point_to_mesh_distance
from ipfn_fast.noise import add_noise
from ipfn_fast.sampling import poisson_disk_sample


@pytest.fixture(scope="module")
def surface():
    # A torus with a bump field: curvature of both signs and no sharp edges, not a training
    # mesh. 5000 points keep the test at a few seconds on 2 cores.
    mesh = trimesh.creation.torus(1.0, 0.35, major_sections=96, minor_sections=48)
    v = np.asarray(mesh.vertices)
    v = v * (1.0 + 0.04 * np.sin(5 * np.arctan2(v[:, 1], v[:, 0])))[:, None]
    faces = np.asarray(mesh.faces)
    return v, faces, poisson_disk_sample(v, faces, 5000, seed=3)


def test_default_weights_come_from_the_installed_package():
    from ipfn_fast.weights import read_model_info, resolve_weights_path

    path = resolve_weights_path(None).with_suffix(".safetensors")
    assert path.is_file() and path.parent.name == "weights"
    assert path.parent.parent == __import__("pathlib").Path(ipfn_fast.__file__).parent
    info = read_model_info(None)
    assert info["num_parameters"] > 100_000


@pytest.mark.parametrize("noise", [0.01, 0.02])
def test_default_weights_lower_the_error_of_a_noisy_surface(surface, noise):
    v, faces, clean = surface
    noisy = add_noise(clean, "gaussian", noise, seed=11)
    out = ipfn_fast.denoise(noisy, device="cpu")
    cd_in, cd_out = chamfer_distance(noisy, clean), chamfer_distance(out, clean)
    p2m_in = point_to_mesh_distance(noisy, v, faces)
    p2m_out = point_to_mesh_distance(out, v, faces)
    # Measured with the v0.1 weights (CD / P2M x 1e5): 1 %: 52.7 / 18.5 -> 36.4 / 5.0,
    # 2 %: 121.7 / 59.2 -> 66.5 / 13.2. A model that does nothing, or harm, fails.
    assert cd_out < 0.8 * cd_in, (cd_in, cd_out)
    assert p2m_out < 0.5 * p2m_in, (p2m_in, p2m_out)


def test_bfloat16_matches_float32_quality(surface):
    """The bf16 network (first layer, distances and updates in float32) filters as well as
    float32: same CD within 1 %, and the points within a small fraction of the noise."""
    import torch
    from ipfn_fast.geometry import unit_sphere

    clean = surface[2]
    noisy = add_noise(clean, "gaussian", 0.01, seed=12)
    f32 = ipfn_fast.denoise(noisy, device="cpu", precision="float32")
    b16 = ipfn_fast.denoise(noisy, device="cpu", precision="bfloat16")
    cd32, cd16 = chamfer_distance(f32, clean), chamfer_distance(b16, clean)
    assert abs(cd16 - cd32) < 0.01 * cd32, (cd32, cd16)
    moved = np.linalg.norm(b16 - f32, axis=1) / unit_sphere(noisy).scale
    assert np.median(moved) < 0.001  # 0.1 % of the radius: a tenth of the noise
    auto = ipfn_fast.denoise(noisy, device="cpu", precision="auto")
    from ipfn_fast.nn.precision import bf16_supported

    expected = b16 if bf16_supported("cpu") else f32
    np.testing.assert_array_equal(auto, expected)
    with pytest.raises(ValueError, match="precision"):
        ipfn_fast.denoise(noisy, precision="fp16")
    assert torch.get_default_dtype() == torch.float32


def test_guard_caps_every_move_and_helps_a_clean_scan(surface):
    """guard=c: no point moves farther than c x the estimated noise; on a very clean input
    (0.1 %) that keeps the shipped weights from roughening it."""
    from ipfn_fast.geometry import unit_sphere
    from ipfn_fast.noise import estimate_noise

    clean = surface[2]
    noisy = add_noise(clean, "gaussian", 0.001, seed=13)
    free = ipfn_fast.denoise(noisy, precision="float32")
    guarded = ipfn_fast.denoise(noisy, precision="float32", guard=1.5)
    limit = 1.5 * estimate_noise(noisy) * unit_sphere(noisy).scale
    assert np.linalg.norm(guarded - noisy, axis=1).max() <= limit * (1 + 1e-9)
    assert chamfer_distance(guarded, clean) < 0.5 * chamfer_distance(free, clean)
    with pytest.raises(ValueError, match="guard"):
        ipfn_fast.denoise(noisy, guard=0)
    # A known noise level replaces the estimate.
    sigma = 0.5 * estimate_noise(noisy) * unit_sphere(noisy).scale
    given = ipfn_fast.denoise(noisy, precision="float32", guard=1.0, noise=sigma)
    assert np.linalg.norm(given - noisy, axis=1).max() <= sigma * (1 + 1e-9)
    with pytest.raises(ValueError, match="noise must be None or a positive number"):
        ipfn_fast.denoise(noisy, guard=1.0, noise=-1.0)
    with pytest.raises(ValueError, match="pass guard=c as well"):
        ipfn_fast.denoise(noisy, noise=sigma)
