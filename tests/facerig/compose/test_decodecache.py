"""Latent grids: exact for affine decoders, blended patches baked in, disk cache keyed and atomic."""

import numpy as np
import pytest

from facerig.compose.decodecache import LatentGrid, build_grid, cache_key, grid_error
from facerig.compose.texblend import TextureBlender

H, W, V = 12, 16, 5
rng = np.random.default_rng(0)
A, B, C = (rng.uniform(0.2, 0.4, (H, W, 3)).astype(np.float32) for _ in range(3))
VA, VB = rng.normal(size=(V, 3)).astype(np.float32), rng.normal(size=(V, 3)).astype(np.float32)


def affine(z):
    z = np.asarray(z, np.float32)
    p = A + z[:, 0, None, None, None] * 0.05 * B + z[:, 1, None, None, None] * 0.05 * C
    v = VA + z[:, 0, None, None] * VB
    return p, v


def wavy(z):
    z = np.asarray(z, np.float32)
    p = 0.5 + 0.4 * np.sin(2.5 * z[:, 0, None, None, None] + A * 10) * np.cos(1.7 * z[:, 1, None, None, None])
    return np.broadcast_to(p, (len(z), H, W, 3)).astype(np.float32), np.repeat(VA[None], len(z), 0)


LOW, HIGH = np.array([-4.0, -4.0]), np.array([4.0, 4.0])


def test_bilinear_lookup_reproduces_an_affine_decoder_to_quantisation():
    grid = build_grid(affine, LOW, HIGH, cells=5)
    for z in ([0.3, -2.2], [-4, 4], [3.99, 0.01], [1.0, 1.0]):
        p, v = grid.lookup(np.float32(z))
        ep, ev = affine(np.float32([z]))
        assert np.abs(p - ep[0]).max() <= 0.5 / 255 + 1e-6
        np.testing.assert_allclose(v, ev[0], atol=1e-4)


def test_lookup_clamps_outside_the_box_and_reuses_the_buffer():
    grid = build_grid(affine, LOW, HIGH, cells=3)
    buf = np.empty((H, W, 3), np.float32)
    p, _ = grid.lookup(np.float32([9, -9]), out=buf)
    assert p is buf
    np.testing.assert_allclose(p, grid.lookup(np.float32([4, -4]))[0])


def test_blended_grid_equals_blending_the_exact_decode():
    """Poisson blending with a fixed border is affine in the patch, so blending can be baked into the grid."""
    base = (rng.uniform(0, 1, (40, 50, 3)) * 255).astype(np.uint8)
    blender = TextureBlender(base, (20, 10, W, H), method="dst")
    grid = build_grid(affine, LOW, HIGH, cells=5, blend_batch=blender.blend_batch)
    z = np.float32([[1.3, -0.4]])
    p, _ = grid.lookup(z[0])
    exact = blender.blend_batch(affine(z)[0])[0]
    assert np.abs(p - exact).max() < 2.0 / 255


def test_grid_error_falls_with_a_finer_grid():
    coarse = grid_error(build_grid(wavy, LOW, HIGH, cells=3), wavy, samples=16)
    fine = grid_error(build_grid(wavy, LOW, HIGH, cells=33), wavy, samples=16)
    assert fine["texture_mae"] < coarse["texture_mae"] / 5
    assert fine["texture_mae_max"] >= fine["texture_mae"]


def test_disk_cache_round_trip_key_and_corruption(tmp_path):
    grid = build_grid(affine, LOW, HIGH, cells=4)
    path = grid.save(tmp_path / "g.safetensors", key="abc")
    back = LatentGrid.load(path, "abc")
    np.testing.assert_array_equal(back.patches, grid.patches)
    np.testing.assert_array_equal(back.vertices, grid.vertices)
    assert LatentGrid.load(path, "other") is None  # built for another model or setting: rebuild
    assert LatentGrid.load(tmp_path / "missing.safetensors", "abc") is None
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # truncated
    assert LatentGrid.load(path, "abc") is None
    assert not list(tmp_path.glob(".g.safetensors.*"))  # no temporary files left behind


def test_cache_key_follows_the_model_files_and_settings(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "model.safetensors").write_bytes(b"1234")
    k = cache_key(tmp_path, {"cells": 17})
    assert cache_key(tmp_path, {"cells": 17}) == k
    assert cache_key(tmp_path, {"cells": 9}) != k
    (tmp_path / "model.safetensors").write_bytes(b"1235")
    assert cache_key(tmp_path, {"cells": 17}) != k


def test_bad_grid_arguments():
    with pytest.raises(ValueError, match="cells"):
        build_grid(affine, LOW, HIGH, cells=1)
    with pytest.raises(ValueError, match="highs"):
        build_grid(affine, HIGH, LOW, cells=3)
