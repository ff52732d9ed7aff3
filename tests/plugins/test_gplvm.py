"""The ``gplvm`` region model: a 1-D manifold embedded non-linearly, encode/decode, fitting, bad files.

What every region model must do (shapes, whitening, batches, files, light import) is checked by
tests/plugins/test_contract.py."""

from __future__ import annotations

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from facerig.errors import PluginError
from facerig.region_model import WEIGHTS_FILE
from facerig_plugins.gplvm import GPLVMRegionModel
from facerig_plugins.pca import PCARegionModel

H, W, V, N = 6, 8, 5, 48


def manifold(n: int = N, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames driven by one factor t through sines (texture) and a helix (vertices): a curve that no
    2-D linear model can follow."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(-1.0, 1.0, n))
    phase = np.linspace(0.0, 6.0, H * W * 3).reshape(1, H, W, 3)
    patches = 0.5 + 0.4 * np.sin(4.0 * t[:, None, None, None] + phase)
    helix = np.stack([np.cos(3.0 * t), np.sin(3.0 * t), t], 1)[:, None, :]
    verts = 5.0 * helix * np.ones((1, V, 1)) + np.arange(V)[None, :, None]
    return patches.astype(np.float32), verts.astype(np.float32), t


def reconstruction_error(model, patches, verts) -> tuple[float, float]:
    z = np.stack([model.encode(p, v) for p, v in zip(patches, verts, strict=True)])
    rp, rv = model.decode_batch(z)
    return float(np.abs(rp - patches).mean()), float(np.abs(rv - verts).mean())


@pytest.fixture(scope="module")
def data():
    return manifold()


@pytest.fixture(scope="module")
def model(data):
    patches, verts, _ = data
    return GPLVMRegionModel.fit(patches, verts, latent_dim=2)


def test_nonlinear_manifold_beats_linear_pca(model, data):
    patches, verts, _ = data
    gp_tex, gp_geo = reconstruction_error(model, patches, verts)
    pca_tex, pca_geo = reconstruction_error(PCARegionModel.fit(patches, verts, latent_dim=2), patches, verts)
    assert gp_tex < 0.2 * pca_tex and gp_geo < 0.2 * pca_geo
    assert gp_tex < 0.01


def test_new_frames_on_the_manifold_are_reconstructed(model):
    patches, verts, _ = manifold(12, seed=5)  # other points of the same curve
    tex, geo = reconstruction_error(model, patches, verts)
    assert tex < 0.02 and geo < 0.2


def test_far_latents_revert_to_the_mean_frame_within_range(model):
    patches, verts = model.decode_batch(np.array([[-4.0, 4.0], [9.0, 9.0]], np.float32))
    assert patches.min() >= 0.0 and patches.max() <= 1.0
    # Far from every training latent the GP reverts to the mean frame.
    np.testing.assert_allclose(verts[1], model.mean_vertices, atol=1e-3)


def test_encode_is_within_bounds_and_round_trips(model):
    z0 = model.training_latents[7]
    p, v = model.decode(z0)
    z = model.encode(p, v)
    assert z.shape == (2,) and np.all(np.abs(z) <= 4.0)
    p2, v2 = model.decode(z)
    assert np.abs(p2 - p).mean() < 1e-3 and np.abs(v2 - v).mean() < 1e-2
    batch = model.encode_batch(np.stack([p, p]), np.stack([v, v]))
    np.testing.assert_allclose(batch[0], z, atol=1e-5)


def test_encode_rejects_wrong_shapes_and_nan(model, data):
    patches, verts, _ = data
    with pytest.raises(ValueError, match="patch"):
        model.encode(patches[0, :3], verts[0])
    with pytest.raises(ValueError, match="vertices"):
        model.encode(patches[0], verts[0, :2])
    bad = patches[0].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        model.encode(bad, verts[0])


def test_fit_validates_its_input(data):
    patches, verts, _ = data
    with pytest.raises(ValueError, match="patches"):
        GPLVMRegionModel.fit(patches[..., 0], verts)
    with pytest.raises(ValueError, match="vertices"):
        GPLVMRegionModel.fit(patches, verts[:5])
    with pytest.raises(ValueError, match="latent_dim"):
        GPLVMRegionModel.fit(patches[:3], verts[:3], latent_dim=3)
    with pytest.raises(ValueError, match="identical"):
        GPLVMRegionModel.fit(np.repeat(patches[:1], 5, 0), np.repeat(verts[:1], 5, 0))


def test_max_points_subsamples_and_is_deterministic(data):
    patches, verts, _ = data
    a = GPLVMRegionModel.fit(patches, verts, max_points=20, max_iterations=50)
    b = GPLVMRegionModel.fit(patches, verts, max_points=20, max_iterations=50)
    assert a.latents.shape == (20, 2)
    np.testing.assert_array_equal(a.latents, b.latents)


def test_load_reports_missing_and_bad_tensors(model, tmp_path):
    path = model.save(tmp_path / "m")
    tensors = load_file(str(path / WEIGHTS_FILE))
    del tensors["alpha"]
    save_file(tensors, str(path / WEIGHTS_FILE))
    with pytest.raises(PluginError, match="alpha: missing"):
        GPLVMRegionModel.load(path)
    tensors = load_file(str(model.save(tmp_path / "m2") / WEIGHTS_FILE))
    tensors["kernel"] = np.array([1.0, -1.0, 0.1])
    save_file(tensors, str(tmp_path / "m2" / WEIGHTS_FILE))
    with pytest.raises(PluginError, match="kernel"):
        GPLVMRegionModel.load(tmp_path / "m2")

