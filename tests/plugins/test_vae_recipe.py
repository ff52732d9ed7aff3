"""The VAE's default (cpu) recipe learns: the guard of issue 10 against a recipe that does not carry over.

A small synthetic region (an opening bar and a sliding highlight: two factors, as a mouth or an eye has),
64 train and 12 val frames, trained briefly through ``facerig train``'s own path with the cpu preset; its
held-out reconstruction must beat the mean training patch's error by at least 30%.  Also: too few frames
and a run that learned nothing are refused with one line, and a saved config without the recipe's keys
(a head trained before them) loads as it was trained.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from facerig.capture.dataset import ClipEntry, FrameEntry, Manifest, RegionEntry, save_arrays
from facerig.head import HeadSpec, MeshSpec, TextureSpec, save_head, vertices_in_roi
from facerig.models.training import train_region
from facerig.region_model import TrainingError

TEX = 96
ROI = (8, 30, 48, 32)  # x, y, w, h: patches 32 x 48


def make_dataset(root, n_train: int = 64, n_val: int = 12, still: bool = False, seed: int = 0):
    """Two factors: ``a`` opens a dark bar, ``b`` slides a bright spot; vertices follow ``a``."""
    grid = 12
    u, v = np.meshgrid(np.linspace(0, 1, grid), np.linspace(0, 1, grid))
    uvs = np.stack([u.ravel(), v.ravel()], 1).astype(np.float32)
    verts = np.stack([(uvs[:, 0] - 0.5) * 100, (uvs[:, 1] - 0.5) * 100, 10 * np.cos(uvs[:, 0] * np.pi)], 1)
    verts = verts.astype(np.float32)
    tris = np.array([(r * grid + c, r * grid + c + 1, (r + 1) * grid + c)
                     for r in range(grid - 1) for c in range(grid - 1)], np.int32)
    save_head(root / "head", HeadSpec(name="recipe", texture=TextureSpec("texture.png", TEX, TEX),
                                      mesh=MeshSpec("mesh.safetensors"), metres_per_unit=0.001),
              np.full((TEX, TEX, 3), 150, np.uint8), verts, tris, uvs)
    idx = vertices_in_roi(uvs, ROI, TEX, TEX)
    rng = np.random.default_rng(seed)
    n = n_train + n_val
    a, b = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    if still:
        a[:], b[:] = 0.5, 0.5
    x0, y0, w, h = ROI
    yy, xx = np.mgrid[0:h, 0:w]
    base = 150 + 40 * np.sin(xx / 3.0)[..., None] * np.float32([1, 0.8, 0.6])  # texture detail
    patches = np.empty((n, h, w, 3), np.float32)
    for i in range(n):
        p = base.copy()
        rows = 2 + a[i] * (h - 8)
        p[np.abs(yy - h / 2) < rows / 2] = 25
        spot = np.exp(-((xx - 6 - b[i] * (w - 12)) ** 2 + (yy - 6) ** 2) / 8.0)
        patches[i] = p + 90 * spot[..., None]
    patches = np.clip(patches + rng.normal(scale=3, size=patches.shape), 0, 255).astype(np.uint8)
    region_verts = verts[idx][None] + a[:, None, None] * np.float32([0, -3, 0])
    save_arrays(root / "regions" / "mouth" / "c0.safetensors", {
        "patches": patches, "vertices": region_verts.astype(np.float32), "frame": np.arange(n, dtype=np.int32)})
    frames = [FrameEntry("c0", i, i / 25, True, "train" if i < n_train else "val") for i in range(n)]
    Manifest(texture_size=TEX, regions=[RegionEntry("mouth", list(ROI), idx.tolist())],
             clips=[ClipEntry("c0", "c0.mp4", 25.0, 64, 64, n)], frames=frames).save(root)
    return root, patches[:n_train], patches[n_train:]


@pytest.mark.parametrize(("preset", "epochs", "architecture"),
                         [("cpu", 60, "basis"), ("cpu-adversarial", 60, "basis"), ("cpu-conv", 12, "conv")])
def test_the_cpu_recipe_beats_the_mean_patch_by_30_percent_on_held_out_frames(tmp_path, preset, epochs, architecture):
    from facerig_plugins.vae import VAERegionModel

    ds, train, val = make_dataset(tmp_path / "ds")
    summary = train_region(ds, "mouth", "vae", tmp_path / "head", preset=preset, epochs=epochs, progress=False, seed=0)
    model = VAERegionModel.load(tmp_path / "head" / "regions" / "mouth")
    assert model.config.architecture == architecture and model.config.lr_schedule == "cosine"
    mean = train.astype(np.float64).mean(0) / 255
    vals = val.astype(np.float64) / 255
    mean_mae = np.abs(vals - mean).mean()
    vae_mae = summary["metrics"]["val"]["texture_mae"]
    assert vae_mae <= 0.7 * mean_mae, (vae_mae, mean_mae)
    # No step's loss far above its epoch's median (the spikes of the old recipe: 10-60x).
    assert max(h["max_step_over_median"] for h in summary["history"]) < 10


def test_the_adversarial_basis_run_checkpoints_its_discriminator_and_resumes_exactly(tmp_path, monkeypatch):
    """cpu-adversarial cut off after 25 of 40 epochs (the discriminator joined at epoch 20) and resumed: the
    same weights as the run that was not cut off."""
    import dataclasses

    from safetensors.numpy import load_file

    from facerig.models.training import CHECKPOINT_FILE, TRAIN_DIR, load_checkpoint
    from facerig_plugins import vae, vae_training

    ds, _, _ = make_dataset(tmp_path / "ds")
    monkeypatch.setitem(vae.PRESETS, "cpu-adversarial",
                        dataclasses.replace(vae.PRESETS["cpu-adversarial"], checkpoint_seconds=0.0))
    straight = train_region(ds, "mouth", "vae", tmp_path / "a", preset="cpu-adversarial", epochs=40, progress=False)
    assert straight["history"][-1]["discriminator"] > 0 and straight["history"][19]["discriminator"] == 0

    real_epoch = vae_training._epoch

    def cut_off(ctx, plan, nets, b, epoch, bar):
        if epoch == 25:
            raise KeyboardInterrupt
        return real_epoch(ctx, plan, nets, b, epoch, bar)

    monkeypatch.setattr(vae_training, "_epoch", cut_off)
    with pytest.raises(KeyboardInterrupt):
        train_region(ds, "mouth", "vae", tmp_path / "b", preset="cpu-adversarial", epochs=40, progress=False)
    tensors, meta = load_checkpoint(tmp_path / "b" / TRAIN_DIR / "mouth" / CHECKPOINT_FILE)
    assert any(k.startswith("disc.") for k in tensors) and "opt_d" in meta and meta["steps"] == 25 * 2
    monkeypatch.setattr(vae_training, "_epoch", real_epoch)
    resumed = train_region(ds, "mouth", "vae", tmp_path / "b", epochs=40, resume=True, progress=False)
    assert resumed["resumed_from_epoch"] == 25
    a = load_file(str(tmp_path / "a" / "regions" / "mouth" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "regions" / "mouth" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=k)


def test_too_few_frames_and_a_run_that_learned_nothing_are_refused(tmp_path):
    short, _, _ = make_dataset(tmp_path / "short", n_train=20, n_val=4)
    with pytest.raises(TrainingError, match="20 training frames; the vae needs at least 48"):
        train_region(short, "mouth", "vae", tmp_path / "h1", preset="cpu", epochs=1, progress=False)
    still, _, _ = make_dataset(tmp_path / "still", still=True)
    with pytest.raises(TrainingError, match="learned nothing, so no model is written"):
        train_region(still, "mouth", "vae", tmp_path / "h2", preset="cpu", epochs=2, progress=False)
    assert not (tmp_path / "h2" / "regions" / "mouth" / "model.safetensors").exists()


def test_target_steps_sets_the_epochs_and_epochs_overrides_it(tmp_path, monkeypatch):
    import dataclasses

    from facerig_plugins import vae

    ds, _, _ = make_dataset(tmp_path / "ds", n_train=24, n_val=2)
    monkeypatch.setitem(vae.PRESETS, "tiny", dataclasses.replace(vae.PRESETS["tiny"], target_steps=9, batch_size=8))
    s = train_region(ds, "mouth", "vae", tmp_path / "h", preset="tiny", progress=False)
    assert s["steps_per_epoch"] == 3 and s["epochs"] == 3
    s = train_region(ds, "mouth", "vae", tmp_path / "h2", preset="tiny", epochs=1, progress=False)
    assert s["epochs"] == 1


def test_a_config_saved_before_the_recipe_keys_loads_as_trained(tmp_path):
    from facerig_plugins.vae import VAEConfig

    legacy = VAEConfig.preset("cpu").to_dict()
    for key in ("residual_mean", "lr_schedule", "warmup_steps", "grad_clip", "kl_warmup", "target_steps", "amp",
                "min_frames", "min_gain"):
        legacy.pop(key)
    legacy["work_texels"], legacy["batch_size"] = 65536, 4
    cfg = VAEConfig.from_dict(json.loads(json.dumps(legacy)))
    assert not cfg.residual_mean and cfg.lr_schedule == "constant" and cfg.grad_clip == 0 and cfg.min_gain == 0


def test_the_paper_preset_trains_with_its_adversarial_term_and_resumes_on_cpu(tmp_path, monkeypatch):
    """``--preset paper`` at a tiny size on the CPU: the GAN's two losses are in the history, the checkpoint
    holds the discriminator and its optimiser, and ``--resume`` continues with them (amp is CUDA-only).
    Two epochs of 2 steps on 8 frames teach the paper's network nothing, which train would refuse
    (min_frames, min_gain): both off here."""
    import dataclasses

    from facerig.models.training import CHECKPOINT_FILE, TRAIN_DIR, load_checkpoint
    from facerig_plugins import vae

    monkeypatch.setitem(vae.PRESETS, "paper", dataclasses.replace(vae.PRESETS["paper"], min_gain=0.0, min_frames=8))
    ds, _, _ = make_dataset(tmp_path / "ds", n_train=8, n_val=2)
    head = tmp_path / "head"
    first = train_region(ds, "mouth", "vae", head, preset="paper", epochs=1, progress=False)
    assert first["preset"] == "paper" and first["parameters"] > 5_000_000
    h = first["history"][-1]
    assert h["adversarial"] > 0 and h["discriminator"] > 0
    tensors, meta = load_checkpoint(head / TRAIN_DIR / "mouth" / CHECKPOINT_FILE)
    assert any(k.startswith("disc.") for k in tensors) and "opt_d" in meta and meta["config"]["amp"] is True
    second = train_region(ds, "mouth", "vae", head, epochs=2, resume=True, progress=False)
    assert second["resumed_from_epoch"] == 1 and [e["epoch"] for e in second["history"]] == [1, 2]
