"""The region-model folder format's loader on a file too large to read (issue 15 part 6)."""

from __future__ import annotations

import numpy as np
import pytest

from facerig.config import MAX_MODEL_BYTES
from facerig.errors import PluginError
from facerig.region_model import WEIGHTS_FILE


def test_a_weights_file_too_large_to_read_is_refused_before_reading(tmp_path):
    from facerig_plugins.pca import PCARegionModel

    rng = np.random.default_rng(0)
    model = PCARegionModel.fit(rng.random((6, 4, 5, 3)).astype(np.float32), rng.random((6, 3, 3)).astype(np.float32),
                               latent_dim=2)
    folder = model.save(tmp_path / "m")
    assert PCARegionModel.load(folder).latent_dim == 2
    with open(folder / WEIGHTS_FILE, "r+b") as f:
        f.truncate(MAX_MODEL_BYTES + 1)  # sparse: no disk is used
    with pytest.raises(PluginError, match="larger than a region model's weights file may be"):
        PCARegionModel.load(folder)
