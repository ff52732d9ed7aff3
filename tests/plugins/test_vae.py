"""The ``vae`` region model: presets and parameter counts, padding, encoding, bf16, bad files.

What every region model must do is checked by tests/plugins/test_contract.py; the training loop by
tests/facerig/models/test_training.py."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from facerig.errors import PluginError
from facerig.region_model import CONFIG_FILE, WEIGHTS_FILE
from facerig_plugins.vae import PRESETS, VAEConfig, VAERegionModel, padded_shape, parameter_count

H, W, V, N = 13, 21, 7, 24  # odd sizes on purpose: the network pads and crops


def synthetic(n: int = N, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 1, n)
    patches = np.full((n, H, W, 3), 0.6, np.float32)
    for i in range(n):
        rows = 2 + int(a[i] * (H - 4))
        patches[i, 2 : 2 + rows, 4:-4] = 0.1
    verts = np.random.default_rng(9).normal(size=(V, 3)).astype(np.float32) * 10
    verts = verts[None] + a[:, None, None] * np.float32([0, 3, 0])
    return patches, verts.astype(np.float32)


@pytest.fixture(scope="module")
def data():
    return synthetic()


@pytest.fixture(scope="module")
def model(data):
    import torch

    torch.manual_seed(0)
    patches, verts = data
    m = VAERegionModel.create(VAEConfig.preset("tiny"), patches, verts, preset="tiny")
    # A few optimiser steps so the batch-norm statistics and the latents are not trivial.
    opt = torch.optim.Adam(m.net.parameters(), lr=1e-3)
    x = torch.from_numpy(patches).permute(0, 3, 1, 2)
    v = torch.from_numpy(m.normalise_vertices(verts))
    m.net.train()
    for _ in range(5):
        tex, geo, mu, logvar = m.net(x, v)
        loss = (tex - x).abs().mean() + ((geo - v) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.net.eval()
    m.fit_whitening(patches, verts)
    return m


@pytest.mark.parametrize("shape", [(100, 360), (380, 470)])  # the paper's eyes and mouth
def test_paper_preset_has_about_9_6_million_parameters(shape):
    cfg = VAEConfig.preset("paper")
    assert (cfg.blocks, cfg.base_channels, cfg.batch_size, cfg.epochs, cfg.lr) == (6, 32, 4, 100, 1e-4)
    count = parameter_count(cfg, shape, 141)
    assert 8.0e6 < count < 11.0e6, count
    if shape == (100, 360):  # the formula is the network's own count (one size checked: it builds fast)
        from facerig_plugins.vae import nets

        VAENet, _ = nets()
        assert sum(p.numel() for p in VAENet(cfg, shape, 141).parameters()) == count


def test_presets_by_name_and_unknown_preset():
    assert set(PRESETS) >= {"paper", "cpu", "tiny"}
    assert VAERegionModel.preset_config("cpu") is PRESETS["cpu"]
    for cfg in PRESETS.values():
        cfg.validate()
        assert VAEConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="no vae preset 'huge'.*paper"):
        VAEConfig.preset("huge")
    with pytest.raises(ValueError, match="unknown vae setting 'depth'"):
        VAEConfig.from_dict({"depth": 3})
    with pytest.raises(ValueError, match="texture_loss"):
        dataclasses.replace(PRESETS["tiny"], texture_loss="l3").validate()


def test_padding_eval_mode_and_input_errors(model):
    assert padded_shape((H, W), 3) == (16, 24)
    patches, _ = model.decode_batch(np.zeros((3, 2), np.float32))
    assert patches.shape == (3, H, W, 3)  # padded inside the network, cropped back
    assert not model.net.training
    with pytest.raises(ValueError, match=r"z: expected shape \(N, 2\)"):
        model.decode_batch(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="patch: expected shape"):
        model.encode(np.zeros((H + 1, W, 3)), np.zeros((V, 3)))


def test_work_texels_scales_inside_and_keeps_the_output_size():
    cfg = dataclasses.replace(VAEConfig.preset("tiny"), work_texels=100)
    patches, verts = synthetic(4)
    m = VAERegionModel.create(cfg, patches, verts)
    assert m.net.work_shape[0] * m.net.work_shape[1] <= 100
    out, _ = m.decode_batch(np.zeros((2, 2), np.float32))
    assert out.shape == (2, H, W, 3)
    assert parameter_count(cfg, (H, W), V) == m.parameter_count()


def test_discriminator_is_a_patchgan():
    import torch

    cfg = VAEConfig.preset("tiny")
    d = VAERegionModel.create(cfg, *synthetic(4)).make_discriminator()
    convs = [m for m in d.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.stride for c in convs] == [(2, 2)] * 4 + [(1, 1)]
    assert convs[-1].kernel_size == (1, 1) and convs[-1].out_channels == 1
    assert d(torch.rand(2, 3, 64, 96)).shape == (2, 1, 4, 6)
    assert d(torch.rand(2, 3, H, W)).shape[:2] == (2, 1)  # small patches are padded to 16


def test_encode_reads_uint8_patches_as_255ths(model, data):
    z = model.encode_batch(*data)
    np.testing.assert_allclose(model.encode(data[0][0], data[1][0]), z[0], atol=1e-5)
    z8 = model.encode_batch((data[0] * 255 + 0.5).astype(np.uint8), data[1])
    np.testing.assert_allclose(z8, z, atol=0.05)


def test_reduced_precision_is_bfloat16_autocast(model):
    import torch

    low = model.reduced_precision("cpu")
    assert isinstance(low, torch.autocast) and low.fast_dtype == torch.bfloat16
    z = np.float32([[1.0, -2.0]])
    with low:
        bf = model.decode_batch(z)[0]
    exact = model.decode_batch(z)[0]
    assert bf.dtype == np.float32 and not np.array_equal(bf, exact)  # really computed in fewer bits
    assert np.abs(bf - exact).mean() < 0.02


def test_rotation_keeps_latents_whitened_and_decodes_the_same_faces(model, data, tmp_path):
    import copy

    z = model.encode_batch(*data)
    c, s_ = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s_], [s_, c]])
    turned = copy.deepcopy(model).rotated(rot)
    zr = turned.encode_batch(*data)
    np.testing.assert_allclose(zr, z @ rot.T, atol=1e-4)
    np.testing.assert_allclose(np.cov(zr, rowvar=False, bias=True), np.eye(2), atol=1e-3)
    for a, b in zip(model.decode_batch(z[:3]), turned.decode_batch(zr[:3]), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4)
    with pytest.raises(ValueError, match="orthogonal"):
        turned.rotated(np.diag([1.0, 2.0]))


def test_config_json_records_the_preset_and_the_network(model, tmp_path):
    cfg = json.loads((model.save(tmp_path / "vae") / CONFIG_FILE).read_text())
    assert cfg["config"]["preset"] == "tiny" and cfg["config"]["network"]["blocks"] == 3
    assert VAEConfig.from_dict(cfg["config"]["network"]) == VAEConfig.preset("tiny")


def test_wrong_shapes_and_corrupt_files_are_clear_errors(model, tmp_path):
    path = model.save(tmp_path / "vae")
    tensors = load_file(str(path / WEIGHTS_FILE))
    key = "net.to_rgb.weight"
    bad = dict(tensors)
    bad[key] = np.zeros((3, 4, 3, 3), np.float32)
    save_file(bad, str(path / WEIGHTS_FILE))
    with pytest.raises(PluginError, match=r"net\.to_rgb\.weight: expected shape \(3, 8, 3, 3\)"):
        VAERegionModel.load(path)
    bad = {k: v for k, v in tensors.items() if k != "whiten"}
    save_file(bad, str(path / WEIGHTS_FILE))
    with pytest.raises(PluginError, match="whiten: missing tensor"):
        VAERegionModel.load(path)
    bad = dict(tensors)
    bad["net.extra.weight"] = np.zeros(3, np.float32)
    save_file(bad, str(path / WEIGHTS_FILE))
    with pytest.raises(PluginError, match="net.extra.weight: unexpected tensor"):
        VAERegionModel.load(path)
    save_file(tensors, str(path / WEIGHTS_FILE))
    blob = (path / WEIGHTS_FILE).read_bytes()
    (path / WEIGHTS_FILE).write_bytes(blob[: len(blob) // 2])
    with pytest.raises(PluginError, match="corrupt or truncated"):
        VAERegionModel.load(path)
    save_file(tensors, str(path / WEIGHTS_FILE))
    cfg = json.loads((path / CONFIG_FILE).read_text())
    cfg["config"]["network"]["depth"] = 3
    (path / CONFIG_FILE).write_text(json.dumps(cfg))
    with pytest.raises(PluginError, match="unknown vae setting 'depth'"):
        VAERegionModel.load(path)


def test_training_clamps_the_posterior_log_variance():
    """One bad step cannot sample a z of 1e30 (a run with Fourier features diverged to kl inf): the
    forward pass clamps log variance to LOGVAR_RANGE before sampling, and the KL term sees the clamped one."""
    import torch

    from facerig_plugins.vae import LOGVAR_RANGE

    patches, verts = synthetic(4)
    m = VAERegionModel.create(VAEConfig.preset("tiny"), patches, verts)
    with torch.no_grad():
        m.net.fc_logvar.bias.fill_(500.0)  # exp(250) overflows float32
        x = torch.from_numpy(patches).permute(0, 3, 1, 2).float()
        v = torch.from_numpy(m.normalise_vertices(verts))
        tex, geo, mu, logvar = m.net(x, v)
    assert float(logvar.max()) == LOGVAR_RANGE[1]
    assert torch.isfinite(tex).all() and torch.isfinite(geo).all()
