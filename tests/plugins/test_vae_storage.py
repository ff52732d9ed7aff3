"""The VAE's float16 weight storage (``store_float16``, used by the demo head to stay within SPEC §3's
20 MB): half the file, float32 in memory, exact float32 files by default, and grid caches keyed apart."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from safetensors.numpy import load_file

from facerig.compose.decodecache import cache_key
from facerig.region_model import WEIGHTS_FILE
from facerig_plugins.vae import VAEConfig, VAERegionModel

H, W, V = 12, 20, 60  # 3 V x 128 hidden = 23,040 values: large enough to be stored as float16


@pytest.fixture(scope="module")
def model():
    import torch

    torch.manual_seed(1)
    rng = np.random.default_rng(1)
    patches = rng.uniform(0, 1, (6, H, W, 3)).astype(np.float32)
    verts = rng.normal(size=(6, V, 3)).astype(np.float32)
    cfg = dataclasses.replace(VAEConfig.preset("tiny"), geometry_hidden=(128,))
    m = VAERegionModel.create(cfg, patches, verts, preset="tiny")
    m.fit_whitening(patches, verts)
    return m


def _dtypes(folder) -> dict[str, np.dtype]:
    return {k: v.dtype for k, v in load_file(str(folder / WEIGHTS_FILE)).items()}


def test_default_files_are_float32_and_load_as_such(model, tmp_path):
    assert not model.store_float16
    path = model.save(tmp_path / "fp32")
    assert np.float16 not in _dtypes(path).values()
    assert not VAERegionModel.load(path).store_float16


def test_float16_storage_halves_the_large_weights_and_loads_as_float32(model, tmp_path):
    import torch

    full = model.save(tmp_path / "fp32")
    model.store_float16 = True
    try:
        half = model.save(tmp_path / "fp16")
    finally:
        model.store_float16 = False
    dtypes = _dtypes(half)
    state = model.net.state_dict()
    large = {f"net.{k}" for k, v in state.items() if v.ndim >= 2 and v.numel() >= 1 << 14}
    assert large and {k for k, d in dtypes.items() if d == np.float16} == large
    assert dtypes["net.to_rgb.weight"] == np.float32 and dtypes["whiten"] == np.float32  # small ones stay
    saved_bytes = sum(state[k[4:]].numel() * 4 for k in large)
    assert (full / WEIGHTS_FILE).stat().st_size - (half / WEIGHTS_FILE).stat().st_size == pytest.approx(
        saved_bytes / 2, abs=256)

    loaded = VAERegionModel.load(half)
    assert loaded.store_float16
    for k, v in loaded.net.state_dict().items():
        assert v.dtype == state[k].dtype, k
        want = state[k].half().float() if f"net.{k}" in large else state[k]
        assert torch.equal(v, want), k
    z = np.float32([[0.0, 0.0], [3.0, -2.0]])
    for a, b in zip(model.decode_batch(z), loaded.decode_batch(z), strict=True):
        np.testing.assert_allclose(a, b, atol=5e-3)
    # A loaded model keeps its storage: saving it again writes the same bytes.
    again = loaded.save(tmp_path / "again")
    assert (again / WEIGHTS_FILE).read_bytes() == (half / WEIGHTS_FILE).read_bytes()


def test_a_weight_beyond_float16_range_stays_float32(model, tmp_path):
    import torch

    m = VAERegionModel.load(model.save(tmp_path / "src"))
    name = next(k for k, v in m.net.state_dict().items() if v.ndim >= 2 and v.numel() >= 1 << 14)
    with torch.no_grad():
        m.net.state_dict()[name].view(-1)[0] = 1e5  # float16 overflows to inf above 65504
    m.store_float16 = True
    path = m.save(tmp_path / "big")
    assert _dtypes(path)[f"net.{name}"] == np.float32
    assert VAERegionModel.load(path).net.state_dict()[name].view(-1)[0].item() == 1e5


def test_grid_cache_keys_tell_the_storages_apart(model, tmp_path):
    """A latent grid decoded from the float32 file is not served for the float16 one (the key hashes the
    model files), and re-storing the same precision keeps the key."""
    full = model.save(tmp_path / "fp32")
    model.store_float16 = True
    try:
        half = model.save(tmp_path / "fp16")
    finally:
        model.store_float16 = False
    extra = {"cells": 17}
    assert cache_key(full, extra) != cache_key(half, extra)
    assert cache_key(VAERegionModel.load(half).save(tmp_path / "again"), extra) == cache_key(half, extra)
