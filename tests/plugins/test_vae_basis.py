"""The cpu preset's basis network (``architecture = "basis"``): a VAE whose encoder's first and decoder's last
layer are the training frames' principal directions, trained on coefficients alone.

What must hold for that to be the same VAE as the conv one to everything around it: the basis spans the
training frames (they come back exactly through it), the coefficient losses are the full-size losses, a
saved model decodes as trained, and the settings that make no sense for it are refused by name.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from facerig_plugins.vae import VAEConfig, VAERegionModel, parameter_count

H, W, V, N = 10, 14, 9, 12


def _cfg(**kw) -> VAEConfig:
    return dataclasses.replace(VAEConfig.preset("cpu"), **{"basis_size": 16, "mlp_hidden": (32, 16), **kw})


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 1, N)
    base = rng.uniform(0.2, 0.8, (H, W, 3))
    patches = np.clip(base + a[:, None, None, None] * rng.uniform(-0.2, 0.2, (H, W, 3))
                      + rng.normal(scale=0.02, size=(N, H, W, 3)), 0, 1).astype(np.float32)
    verts = (rng.normal(size=(V, 3)) + a[:, None, None] * rng.normal(size=(V, 3))).astype(np.float32)
    return patches, verts


@pytest.fixture(scope="module")
def model(frames):
    import torch

    torch.manual_seed(0)
    patches, verts = frames
    m = VAERegionModel.create(_cfg(), patches, verts, preset="cpu")
    m.fit_whitening(patches, verts)
    return m


def _tensors(model, patches, verts):
    import torch

    x = torch.from_numpy(patches).permute(0, 3, 1, 2).contiguous()
    v = torch.from_numpy(model.normalise_vertices(verts))
    return x, v


def test_the_basis_spans_the_training_frames_and_is_orthonormal(model, frames):
    import torch

    patches, verts = frames
    net = model.net
    live = int(net.live.sum())
    # N centred frames span N - 1 directions: the model keeps that many rows (not basis_size's 16 zeros and all)
    assert live == N - 1 and model.config.basis_size == N - 1 and tuple(net.basis.shape) == (N - 1, net.mean.numel())
    b = net.basis.double()
    assert torch.allclose(b @ b.T, torch.eye(live, dtype=torch.float64), atol=1e-4)
    x, v = _tensors(model, patches, verts)
    with torch.no_grad():
        tex, geo = net.expand(net.coefficients(x, v))
    assert np.abs(tex.numpy() - x.numpy()).max() < 1e-4
    assert np.abs(geo.numpy() - v.numpy()).max() < 1e-3


def test_coefficient_terms_are_the_full_size_squared_errors(model, frames):
    import torch

    patches, verts = frames
    net = model.net
    x, v = _tensors(model, patches, verts)
    with torch.no_grad():
        target = net.coefficients(x, v)
        guess = target + 0.05 * torch.randn_like(target) * net.live
        terms = net.coefficient_terms(guess, target)
        j_guess = guess @ net.basis + net.mean
        j_true = target @ net.basis + net.mean
    tex_mse = float(((j_guess - j_true)[:, : net.texels] ** 2).mean())
    geo = float(((j_guess - j_true)[:, net.texels :] ** 2).sum(1).mean()) / net.texels
    assert float(terms["texture"]) == pytest.approx(tex_mse, rel=1e-3)
    assert float(terms["geometry"]) == pytest.approx(geo, rel=1e-3)


def test_a_saved_model_decodes_as_trained(model, tmp_path):
    z = np.random.default_rng(0).normal(size=(5, 2)).astype(np.float32)
    p0, v0 = model.decode_batch(z)
    back = VAERegionModel.load(model.save(tmp_path / "m"))
    assert back.config.architecture == "basis"
    p1, v1 = back.decode_batch(z)
    np.testing.assert_array_equal(p0, p1)
    np.testing.assert_array_equal(v0, v1)
    assert p0.shape == (5, H, W, 3) and p0.min() >= 0 and p0.max() <= 1


def test_parameter_count_without_torch_matches_the_network(model):
    assert parameter_count(model.config, (H, W), V) == model.parameter_count()


def test_settings_the_basis_network_cannot_honour_are_refused_by_name():
    with pytest.raises(ValueError, match="adversarial_weight"):
        _cfg(adversarial_weight=0.01).validate()
    with pytest.raises(ValueError, match="texture_loss"):
        _cfg(texture_loss="l1").validate()
    with pytest.raises(ValueError, match="architecture"):
        _cfg(architecture="mlp").validate()
    with pytest.raises(ValueError, match="basis_size"):
        _cfg(basis_size=0).validate()
    with pytest.raises(ValueError, match="mlp_hidden"):
        VAEConfig.from_dict({**_cfg().to_dict(), "mlp_hidden": 64})


def test_a_config_saved_before_the_architecture_key_is_the_conv_network():
    legacy = VAEConfig.preset("cpu-conv").to_dict()
    for key in ("architecture", "basis_size", "mlp_hidden", "kl_weight_per_texel", "checkpoint_seconds"):
        legacy.pop(key)
    cfg = VAEConfig.from_dict(json.loads(json.dumps(legacy)))
    assert cfg.architecture == "conv" and cfg.kl_weight_per_texel == 0 and cfg.checkpoint_seconds == 0
    assert cfg == VAEConfig.preset("cpu-conv")


def test_the_kl_weight_per_texel_scales_with_the_patch():
    from facerig_plugins.vae_training import kl_weight

    cfg = _cfg()
    assert kl_weight(cfg, (10, 20)) == pytest.approx(1.0 / 600)
    assert kl_weight(cfg, (20, 20)) == pytest.approx(1.0 / 1200)
    assert kl_weight(VAEConfig.preset("cpu-conv"), (10, 20)) == VAEConfig.preset("cpu-conv").kl_weight


def test_held_out_losses_from_coefficients_and_the_rest_are_the_full_size_ones(model, frames):
    """What the val curve reports without expanding a patch: a frame the basis does not span exactly."""
    import torch

    patches, verts = frames
    net = model.net
    rng = np.random.default_rng(5)
    new_p = np.clip(patches[:3] + rng.normal(scale=0.05, size=patches[:3].shape), 0, 1).astype(np.float32)
    new_v = (verts[:3] + rng.normal(scale=0.1, size=verts[:3].shape)).astype(np.float32)
    x, v = _tensors(model, new_p, new_v)
    with torch.no_grad():
        c, tex_rest, geo_rest = net.residual(x, v)
        guess = c + 0.05 * torch.randn_like(c)
        terms = net.coefficient_terms(guess, c)
        j = torch.cat([x.reshape(3, -1), v * net.geometry_scale], 1)
        err = (guess @ net.basis + net.mean) - j
    assert float(tex_rest.mean()) > 0.1 * float(terms["texture"])  # the frames are off the span
    want_tex = float(err[:, : net.texels].pow(2).mean())
    want_geo = float(err[:, net.texels :].pow(2).sum(1).mean()) / net.texels
    got_tex, got_geo = float(terms["texture"] + tex_rest.mean()), float(terms["geometry"] + geo_rest.mean())
    # The sum is exact (what the basis misses is orthogonal to it); the split between texture and geometry
    # leaves out a cross term of the two parts, which the sum cancels.
    assert got_tex + got_geo == pytest.approx(want_tex + want_geo, rel=1e-4)
    assert got_tex == pytest.approx(want_tex, rel=0.05) and got_geo == pytest.approx(want_geo, rel=0.3)
