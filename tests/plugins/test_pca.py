"""The ``pca`` region model: fit on synthetic data of known structure, encode/decode, its training hook,
bad files.  What every region model must do is checked by tests/plugins/test_contract.py."""

from __future__ import annotations

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from facerig.errors import PluginError
from facerig.region_model import WEIGHTS_FILE
from facerig_plugins.pca import PCARegionModel

H, W, V, N = 6, 8, 5, 40


def synthetic(n: int = N, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Patches and vertices driven by two known factors: a (a bright bar, vertices up) and b."""
    rng = np.random.default_rng(seed)
    factors = rng.uniform(-1.0, 1.0, size=(n, 2))
    base_patch = np.full((H, W, 3), 0.5)
    bar = np.zeros((H, W, 3))
    bar[2:4] = 0.2
    tint = np.zeros((H, W, 3))
    tint[..., 0] = np.linspace(-0.15, 0.15, W)[None, :]
    base_verts = np.random.default_rng(99).normal(size=(V, 3)) * 10.0  # the same face for every seed
    up = np.zeros((V, 3))
    up[:, 1] = 2.0
    side = np.zeros((V, 3))
    side[:, 0] = np.linspace(-1.0, 1.0, V)
    a, b = factors[:, 0, None, None, None], factors[:, 1, None, None, None]
    patches = base_patch + a * bar + b * tint
    verts = base_verts + a[..., 0] * up + b[..., 0] * side
    return patches.astype(np.float32), verts.astype(np.float32), factors


@pytest.fixture(scope="module")
def data():
    return synthetic()


@pytest.fixture(scope="module")
def model(data):
    patches, verts, _ = data
    return PCARegionModel.fit(patches, verts, latent_dim=2)


def test_recovers_the_known_two_dimensional_structure(model, data):
    patches, verts, factors = data
    z = model.encode_batch(patches, verts)
    p, v = model.decode_batch(z)
    np.testing.assert_allclose(p, patches, atol=1e-4)
    np.testing.assert_allclose(v, verts, atol=1e-3)
    # The latents are a linear, invertible function of the true factors.
    design = np.c_[factors, np.ones(len(factors))]
    coef, *_ = np.linalg.lstsq(design, z, rcond=None)
    np.testing.assert_allclose(design @ coef, z, atol=1e-3)


def test_encode_decode_round_trip_on_new_frames(model):
    patches, verts, _ = synthetic(n=5, seed=1)
    for patch, vert in zip(patches, verts, strict=True):
        z = model.encode(patch, vert)
        assert z.shape == (2,) and z.dtype == np.float32
        p, v = model.decode(z)
        np.testing.assert_allclose(p, patch, atol=1e-4)
        np.testing.assert_allclose(v, vert, atol=1e-3)
        np.testing.assert_allclose(model.encode(p, v), z, atol=1e-4)


def test_decode_clips_patches_to_unit_range(model):
    patches, _ = model.decode_batch(np.array([[40.0, -40.0], [-40.0, 40.0]], np.float32))
    assert patches.min() >= 0.0 and patches.max() <= 1.0


def test_default_geometry_weight_balances_total_variance(data):
    patches, verts, _ = data
    model = PCARegionModel.fit(patches, verts, latent_dim=2)
    tex_var = np.var(patches.reshape(N, -1).astype(np.float64), axis=0).sum()
    geo_var = np.var(verts.reshape(N, -1).astype(np.float64), axis=0).sum()
    assert model.geometry_weight**2 * geo_var == pytest.approx(tex_var, rel=1e-6)
    explicit = PCARegionModel.fit(patches, verts, latent_dim=2, geometry_weight=3.0)
    assert explicit.geometry_weight == 3.0


def test_training_hook_fits_the_papers_twenty_components_capped_at_n_minus_1(data):
    from facerig.region_model import TrainingData
    from facerig_plugins.pca import TRAIN_LATENT_DIM

    patches, verts, _ = data
    rng = np.random.default_rng(3)  # noise: the two known factors alone have rank 2
    u8 = np.clip(patches * 255 + rng.normal(scale=4.0, size=patches.shape), 0, 255).astype(np.uint8)
    verts = verts + rng.normal(scale=0.1, size=verts.shape).astype(np.float32)
    assert TRAIN_LATENT_DIM == 20
    # The hook takes no options (no presets, one step), so it never reads the context.
    assert PCARegionModel.from_training(TrainingData(u8, verts), ctx=None).latent_dim == 20
    assert PCARegionModel.from_training(TrainingData(u8[:8], verts[:8]), ctx=None).latent_dim == 7
    reference = PCARegionModel.fit(u8.astype(np.float32) / 255.0, verts, latent_dim=20)
    hooked = PCARegionModel.from_training(TrainingData(u8, verts), ctx=None)
    for key, value in reference._tensors().items():
        assert np.array_equal(value, hooked._tensors()[key]), key


def test_fitting_is_deterministic(data):
    patches, verts, _ = data
    a = PCARegionModel.fit(patches, verts, latent_dim=2)
    b = PCARegionModel.fit(patches.copy(), verts.copy(), latent_dim=2)
    for key, value in a._tensors().items():
        assert np.array_equal(value, b._tensors()[key]), key


def test_rotation_keeps_latents_whitened_and_the_model_equivalent(model, data):
    patches, verts, _ = data
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    turned = model.rotated(rotation)
    z = model.encode_batch(patches, verts)
    z2 = turned.encode_batch(patches, verts)
    np.testing.assert_allclose(z2, z @ rotation.T, atol=1e-4)
    np.testing.assert_allclose(np.cov(z2.T.astype(float), bias=True), np.eye(2), atol=1e-4)
    np.testing.assert_allclose(turned.decode_batch(z2)[0], model.decode_batch(z)[0], atol=1e-5)
    with pytest.raises(ValueError, match="orthogonal"):
        model.rotated(np.array([[2.0, 0.0], [0.0, 1.0]]))


def test_fit_rejects_bad_input(data):
    patches, verts, _ = data
    with pytest.raises(ValueError, match="latent_dim"):
        PCARegionModel.fit(patches[:2], verts[:2], latent_dim=2)
    with pytest.raises(ValueError, match="vertices"):
        PCARegionModel.fit(patches, verts[:-1])
    with pytest.raises(ValueError, match="patches"):
        PCARegionModel.fit(patches[..., :2], verts)
    flat = np.repeat(patches[:1], 5, axis=0)
    with pytest.raises(ValueError, match="rank"):
        PCARegionModel.fit(flat, np.repeat(verts[:1], 5, axis=0), latent_dim=2)


def test_truncated_weights_raise_plugin_error_naming_the_folder(model, tmp_path):
    folder = model.save(tmp_path / "mouth")
    weights = folder / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(PluginError, match=str(folder)):
        PCARegionModel.load(folder)


@pytest.mark.parametrize(
    ("tensor", "shape"),
    [("basis_patch", (2, H, W + 1, 3)), ("basis_vertices", (2, V - 1, 3)), ("mean_patch", (H, W)), ("mean_vertices", (V, 2))],
)
def test_wrong_shape_tensors_raise_plugin_error_naming_folder_and_tensor(model, tmp_path, tensor, shape):
    folder = model.save(tmp_path / "eyes")
    tensors = load_file(str(folder / WEIGHTS_FILE))
    tensors[tensor] = np.zeros(shape, np.float32)
    save_file(tensors, str(folder / WEIGHTS_FILE))
    with pytest.raises(PluginError) as err:
        PCARegionModel.load(folder)
    assert str(folder) in str(err.value) and tensor in str(err.value)


def test_missing_tensor_is_named(model, tmp_path):
    folder = model.save(tmp_path / "eyes")
    tensors = load_file(str(folder / WEIGHTS_FILE))
    del tensors["basis_vertices"]
    save_file(tensors, str(folder / WEIGHTS_FILE))
    with pytest.raises(PluginError, match="basis_vertices"):
        PCARegionModel.load(folder)


def test_decode_saturates_outside_the_training_latents(model, data):
    patches, verts, _ = data
    z = model.encode_batch(patches, verts)
    lo, hi = z.min(0), z.max(0)
    span = hi - lo
    edge = hi + 0.15 * span
    far = np.array([[4.0, 4.0]], np.float32)
    assert np.all(edge < 4.0)
    np.testing.assert_allclose(model.decode_batch(far)[1], model.decode_batch(edge[None])[1], atol=1e-5)
    unbounded = type(model)(model.mean_patch, model.mean_vertices, model.basis_patch, model.basis_vertices,
                            model.geometry_weight, model.latent_extent, extrapolate=True)
    assert not np.allclose(unbounded.decode_batch(far)[1], model.decode_batch(far)[1])


def test_saved_folder_has_ordinary_permissions(model, tmp_path):
    import os
    import stat

    path = model.save(tmp_path / "m")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o777 & ~umask
    assert stat.S_IMODE(os.stat(path / "model.safetensors").st_mode) == 0o666 & ~umask
