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
    with pytest.raises(ValueError, match="texture_loss"):
        _cfg(texture_loss="l1").validate()
    with pytest.raises(ValueError, match="architecture"):
        _cfg(architecture="mlp").validate()
    with pytest.raises(ValueError, match="basis_size"):
        _cfg(basis_size=0).validate()
    with pytest.raises(ValueError, match="mlp_hidden"):
        VAEConfig.from_dict({**_cfg().to_dict(), "mlp_hidden": 64})


def test_the_discriminator_judges_coefficients_and_the_fakes_lie_between_frames(model, frames):
    import torch

    disc = model.make_discriminator()
    assert float(disc.coefficient_scale) == float(model.net.coefficient_scale) > 0
    patches, verts = frames
    x, v = _tensors(model, patches, verts)
    with torch.no_grad():
        c = model.net.coefficients(x, v)
        assert tuple(disc(c).shape) == (N, 1)
        mu, _ = model.net.encode_coefficients(c)
        same = model.net.between(mu[:1].repeat(4, 1))  # between a latent and itself: its decode
        np.testing.assert_allclose(same.numpy(), model.net.decode_coefficients(mu[:1]).repeat(4, 1).numpy(),
                                   rtol=1e-5, atol=1e-6)
        two = torch.stack([mu[0], mu[1]])
        torch.manual_seed(0)
        fake = model.net.between(two)  # row 0 between mu[0] and mu[1], row 1 between mu[1] and mu[0]
        torch.manual_seed(0)
        a = torch.rand(2, 1)
        want = model.net.decode_coefficients(a * two + (1 - a) * two.roll(1, 0))
    np.testing.assert_allclose(fake.numpy(), want.numpy(), rtol=1e-6)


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


# -- encoding by refinement (refine_steps, refine_grid) ------------------------------------------------------
def _frames(n: int, seed: int):
    """Frames on a curved 1-D path (a blink, say) with noise: the held-out ones lie between training ones."""
    rng = np.random.default_rng(11)
    base = rng.uniform(0.3, 0.7, (H, W, 3))
    d1, d2 = rng.uniform(-0.25, 0.25, (2, H, W, 3))
    dv1, dv2 = rng.normal(size=(2, V, 3))
    a = np.random.default_rng(seed).uniform(-1, 1, n)
    noise = np.random.default_rng(seed + 1)
    patches = base + a[:, None, None, None] * d1 + (a**2)[:, None, None, None] * d2
    patches = np.clip(patches + noise.normal(scale=0.01, size=patches.shape), 0, 1).astype(np.float32)
    verts = (a[:, None, None] * dv1 + (a**2)[:, None, None] * dv2).astype(np.float32)
    return patches, verts


@pytest.fixture(scope="module")
def fitted():
    """A basis VAE fitted (plain autoencoder steps, no KL) to 40 frames, whitened on them."""
    import torch

    torch.manual_seed(1)
    patches, verts = _frames(40, seed=1)
    m = VAERegionModel.create(_cfg(basis_size=39), patches, verts, preset="cpu")
    net = m.net
    x, v = _tensors(m, patches, verts)
    with torch.no_grad():
        c = net.coefficients(x, v)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(400):
        opt.zero_grad()
        out, _, _, _ = net(c, None, sample=False)
        (out - c).pow(2).sum(1).mean().backward()
        opt.step()
    net.eval()
    m.fit_whitening(patches, verts)
    return m


def _refining(model, steps: int, grid: int):
    import copy

    out = copy.deepcopy(model)
    out.config = dataclasses.replace(model.config, refine_steps=steps, refine_grid=grid)
    return out


def _joint_errors(model, z, patches, verts) -> np.ndarray:
    """Per frame squared error of the decoded joint vector (what refinement lowers)."""
    import torch

    net = model.net
    x, v = _tensors(model, patches, verts)
    raw = torch.from_numpy(model.latent_mean + np.asarray(z, np.float32) @ model._unwhiten.T)
    with torch.no_grad():
        return (net.decode_coefficients(raw) - net.coefficients(x, v)).pow(2).sum(1).numpy()


def test_refined_latents_are_nearer_held_out_frames_than_the_encoder_means(fitted):
    patches, verts = _frames(12, seed=7)
    plain = _refining(fitted, 0, 0).encode_batch(patches, verts)
    refined = fitted.encode_batch(patches, verts)  # the preset's refinement
    assert fitted.config.refine_steps > 0 and fitted.config.refine_grid > 0
    e0, e1 = _joint_errors(fitted, plain, patches, verts), _joint_errors(fitted, refined, patches, verts)
    assert np.all(e1 <= e0 * (1 + 1e-5))  # never further: the encoder's mean is one of the candidates
    assert e1.mean() < 0.8 * e0.mean()
    # and so the reconstructed patches are nearer too
    t0 = np.abs(fitted.decode_batch(plain)[0] - patches).mean()
    t1 = np.abs(fitted.decode_batch(refined)[0] - patches).mean()
    assert t1 < t0


def test_without_refinement_encode_is_the_whitened_encoder_mean(fitted):
    patches, verts = _frames(5, seed=9)
    plain = _refining(fitted, 0, 0)
    mu = plain.encoder_means(patches, verts)
    want = (mu - plain.latent_mean) @ plain.whiten.astype(np.float64).T
    np.testing.assert_allclose(plain.encode_batch(patches, verts), want, atol=1e-6)


def test_a_frames_refined_latent_does_not_depend_on_its_batch(fitted):
    patches, verts = _frames(9, seed=13)
    together = fitted.encode_batch(patches, verts)
    alone = np.stack([fitted.encode(p, v) for p, v in zip(patches, verts, strict=True)])
    np.testing.assert_allclose(together, alone, atol=1e-4)
    assert fitted.encode_batch(patches[:0], verts[:0]).shape == (0, 2)


@pytest.mark.parametrize(("steps", "grid"), [(0, 9), (50, 32)])
def test_a_quarter_turn_of_the_latents_turns_the_refined_ones(fitted, steps, grid):
    """The grid is symmetric under a quarter turn and Adam under swapping and negating axes, so a rotated
    model's refined latents are the rotated ones (a grid kept from before the turn would not give this)."""
    patches, verts = _frames(8, seed=17)
    m = _refining(fitted, steps, grid)
    before = m.encode_batch(patches, verts)
    turn = np.array([[0.0, -1.0], [1.0, 0.0]])
    after = m.rotated(turn).encode_batch(patches, verts)
    np.testing.assert_allclose(after, before @ turn.T, atol=1e-4)


def test_refinement_settings_are_checked_by_name():
    with pytest.raises(ValueError, match="refine_steps"):
        dataclasses.replace(VAEConfig.preset("cpu-conv"), refine_steps=10).validate()
    with pytest.raises(ValueError, match="refine_steps"):
        _cfg(refine_steps=-1).validate()
    with pytest.raises(ValueError, match="refine_grid"):
        _cfg(refine_grid=300).validate()
    legacy = _cfg().to_dict()
    for key in ("refine_steps", "refine_grid"):
        legacy.pop(key)
    cfg = VAEConfig.from_dict(legacy)  # a basis model saved before refinement encodes as it did
    assert cfg.refine_steps == 0 and cfg.refine_grid == 0


def test_refinement_follows_a_decoder_that_trained_on(fitted, tmp_path):
    """Encode, train the decoder a little more, encode again: the same as a freshly loaded model's."""
    import torch

    patches, verts = _frames(6, seed=19)
    m = _refining(fitted, 0, 32)
    first = m.encode_batch(patches, verts)
    with torch.no_grad():
        for p in m.net.dec.parameters():
            p.mul_(1.5)
    again = m.encode_batch(patches, verts)
    fresh = VAERegionModel.load(m.save(tmp_path / "m")).encode_batch(patches, verts)
    np.testing.assert_allclose(again, fresh, atol=1e-5)
    assert np.abs(again - first).max() > 1e-3
