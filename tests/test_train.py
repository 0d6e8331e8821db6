"""Training: the adaptive-target loss, the patch sampler, and exact checkpoint resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from ipfn_fast import train as T
from ipfn_fast.nn import config_from_preset
from safetensors.torch import load_file

TINY = config_from_preset("lite", k=8, encoder_widths=(8, 8), embed_dim=16, decoder_widths=(8,))


@pytest.fixture(scope="module")
def tiny_mesh(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "ico.obj"
    trimesh.creation.icosphere(subdivisions=2).export(path)
    return path


def _trainer(tiny_mesh, run_dir, **overrides):
    cfg = T.TrainConfig(patch_size=64, batch_size=2, lr=1e-3, patches_per_cloud=4, streams=2,
                        val_every=10**6, checkpoint_every=10**6, **overrides)
    bank = T.CloudBank([tiny_mesh], resolutions=(400,), cache_dir=run_dir / "cache")
    return T.Trainer(TINY, cfg, bank, run_dir)


def test_target_sigmas_follow_the_schedule():
    sigma0 = np.array([0.02, 0.01])
    sig = T.target_sigmas(sigma0, 4)
    np.testing.assert_allclose(sig[0], sigma0 / 4)
    np.testing.assert_allclose(sig[1], sigma0 / 16)
    np.testing.assert_allclose(sig[2], sigma0 / 64)
    np.testing.assert_array_equal(sig[3], 0)
    assert all((s == 0).all() for s in T.target_sigmas(sigma0, 4, "fixed"))
    # delta = 16 / T: with T = 2 the first target keeps sigma0 / 8.
    np.testing.assert_allclose(T.target_sigmas(sigma0, 2)[0], sigma0 / 8)


def test_loss_is_zero_on_the_clean_surface_and_positive_off_it():
    g = np.random.default_rng(0)
    clean = torch.from_numpy(g.normal(size=(2, 30, 3)).astype(np.float32))
    noisy = clean[:, :20] + 1e-3  # close enough that NN(noisy_i) is clean_i
    weights = torch.full((2, 20), 1 / 20)
    perfect = clean[:, :20].clone()
    loss, per_module = T.adaptive_loss([perfect], noisy, clean, weights, np.zeros(2),
                                       np.random.default_rng(1))
    assert float(loss) == 0.0 and per_module == [0.0]
    off = perfect + 0.05
    loss, _ = T.adaptive_loss([off], noisy, clean, weights, np.zeros(2), np.random.default_rng(1))
    assert float(loss) > 0


def test_patches_are_centred_and_weighted(tiny_mesh, tmp_path):
    trainer = _trainer(tiny_mesh, tmp_path)
    noisy, clean, weights, sigma0 = trainer.sampler.patch(5)
    assert noisy.shape == (64, 3) and clean.shape == (77, 3)
    np.testing.assert_allclose(noisy[0], 0, atol=1e-7)  # the seed is the first point
    assert weights.argmax() == 0 and abs(weights.sum() - 1) < 1e-5
    assert 0.005 * 0.8 <= sigma0 <= 0.02 * 1.2
    # The stream is a pure function of the index: a fresh sampler gives the same patch.
    again = _trainer(tiny_mesh, tmp_path).sampler.patch(5)
    np.testing.assert_array_equal(noisy, again[0])


def test_identity_start_leaves_patches_unchanged(tiny_mesh, tmp_path):
    trainer = _trainer(tiny_mesh, tmp_path)
    noisy = torch.from_numpy(trainer.sampler.patch(0)[0])[None]
    with torch.no_grad():
        assert torch.equal(trainer.model(noisy), noisy)


def test_a_few_steps_reduce_the_loss(tiny_mesh, tmp_path):
    torch.set_num_threads(1)
    trainer = _trainer(tiny_mesh, tmp_path, identity_start=False)  # random start: big loss
    losses = [trainer.train_step()[0] for _ in range(40)]
    assert np.mean(losses[-8:]) < 0.7 * np.mean(losses[:8])


def test_checkpoint_resumes_to_the_same_state(tiny_mesh, tmp_path):
    torch.set_num_threads(1)
    a = _trainer(tiny_mesh, tmp_path / "a")
    for _ in range(3):
        a.train_step()
    a.save()
    later = [a.train_step()[0] for _ in range(2)]

    b = _trainer(tiny_mesh, tmp_path / "a")
    assert b.load() and b.step == 3
    resumed = [b.train_step()[0] for _ in range(2)]
    assert resumed == later
    for (name, pa), (_, pb) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert torch.equal(pa, pb), name
    meta = json.loads((tmp_path / "a" / "checkpoint.json").read_text())
    assert meta["samples_seen"] == 6 and meta["model_config"]["k"] == 8

    import ipfn_fast

    exported = T.export_checkpoint(tmp_path / "a", tmp_path / "w.safetensors")
    loaded = ipfn_fast.load_model(exported)
    assert loaded.config == TINY
    # The exported weights are the checkpoint's (step 3), not a's current ones (step 5).
    c = _trainer(tiny_mesh, tmp_path / "a")
    c.load()
    for (name, pa), (_, pb) in zip(c.model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(pa, pb), name


def test_set_lr_on_resume_is_used_and_saved(tiny_mesh, tmp_path):
    a = _trainer(tiny_mesh, tmp_path)
    a.train_step()
    a.save()
    b = _trainer(tiny_mesh, tmp_path)
    assert b.load()
    b.set_lr(3e-4)
    b.train_step()
    assert b.optimizer.param_groups[0]["lr"] == 3e-4
    b.scheduler.step(1.0)  # one validation: the schedule goes on from the new lr
    assert b.optimizer.param_groups[0]["lr"] == 3e-4
    b.save()
    c = _trainer(tiny_mesh, tmp_path)
    assert c.load() and c.optimizer.param_groups[0]["lr"] == 3e-4
    with pytest.raises(ValueError, match="lr"):
        c.set_lr(0)


def test_snapshots_and_their_average(tiny_mesh, tmp_path):
    import ipfn_fast

    a = _trainer(tiny_mesh, tmp_path, snapshot_every=2)
    a.run(4, progress=False)
    snaps = sorted((tmp_path / "snapshots").glob("step_*.safetensors"))
    assert [p.name for p in snaps] == ["step_000002.safetensors", "step_000004.safetensors"]
    assert "optim.state" not in " ".join(load_file(str(snaps[0])))  # model only
    with pytest.raises(ValueError, match="snapshot"):
        _trainer(tiny_mesh, tmp_path).load("snapshots/step_000002")
    out = T.average_checkpoints(snaps, tmp_path / "avg.safetensors")
    avg = ipfn_fast.load_model(out).state_dict()
    one, two = (load_file(str(p)) for p in snaps)
    for name, value in avg.items():
        if value.is_floating_point():
            torch.testing.assert_close(value, (one[f"model.{name}"] + two[f"model.{name}"]) / 2)
    assert json.loads(out.with_suffix(".json").read_text())["training"]["averaged_steps"] == [2, 4]
    with pytest.raises(ValueError, match="at least one"):
        T.average_checkpoints([], tmp_path / "none.safetensors")


def test_resume_refuses_a_different_architecture(tiny_mesh, tmp_path):
    a = _trainer(tiny_mesh, tmp_path)
    a.train_step()
    a.save()
    cfg = T.TrainConfig(patch_size=64, batch_size=2)
    bank = T.CloudBank([tiny_mesh], resolutions=(400,), cache_dir=tmp_path / "cache")
    other = T.Trainer(config_from_preset("lite"), cfg, bank, tmp_path)
    with pytest.raises(ValueError, match="model config"):
        other.load()


def test_trains_from_clean_point_clouds(tmp_path):
    cloud = np.random.default_rng(0).normal(size=(600, 3))
    cloud /= np.linalg.norm(cloud, axis=1, keepdims=True)  # points on a sphere, no mesh
    path = tmp_path / "sphere.xyz"
    np.savetxt(path, cloud)
    bank = T.CloudBank([path])
    assert len(bank.clouds) == 1 and bank.clouds[0].shape == (600, 3)
    cfg = T.TrainConfig(patch_size=64, batch_size=2, checkpoint_every=10**6, val_every=10**6)
    trainer = T.Trainer(TINY, cfg, bank, tmp_path / "run")
    loss, per_module = trainer.train_step()
    assert np.isfinite(loss) and len(per_module) == TINY.num_modules


def test_cli_runs_validates_and_exports(tiny_mesh, tmp_path):
    val_mesh = tmp_path / "torus.obj"
    trimesh.creation.torus(1.0, 0.4, major_sections=24, minor_sections=12).export(val_mesh)
    out = tmp_path / "run"
    weights = tmp_path / "w.safetensors"
    code = T.main(["--meshes", str(tiny_mesh), "--val", str(val_mesh), "--out", str(out),
                   "--preset", "lite", "--resolutions", "400", "--patch-size", "64",
                   "--batch-size", "2", "--steps", "2", "--val-every", "2", "--threads", "1",
                   "--export", str(weights), "--no-progress"])
    assert code == 0
    rows = (out / "log.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,") and rows[-1].split(",")[-1] != ""  # validated at step 2
    assert weights.exists() and weights.with_suffix(".json").exists()
    import ipfn_fast

    model = ipfn_fast.load_model(weights)
    assert model.config == config_from_preset("lite")
