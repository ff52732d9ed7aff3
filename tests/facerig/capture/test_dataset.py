"""The dataset format's loader on bad input (issue 15): one clear error naming the file, never a
traceback, and no clip or region name that would lead outside the dataset folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facerig.capture.dataset import Manifest, load_region_frames, save_arrays
from facerig.errors import FacerigError
from synthetic_dataset import make_dataset


@pytest.fixture
def dataset(tmp_path):
    return make_dataset(tmp_path / "ds")


@pytest.mark.parametrize("text,message", [
    ("[1, 2]", "corrupt manifest \\(a JSON list, not an object\\)"),
    ('"x"', "corrupt manifest \\(a JSON str, not an object\\)"),
    ("{not json", "corrupt manifest"),
    ('{"version": 1, "texture_size": "big", "regions": [], "clips": []}', "corrupt manifest"),
    ('{"version": 1, "texture_size": 64, "regions": [{"name": "mouth"}], "clips": []}', "corrupt manifest"),
])
def test_a_bad_manifest_is_one_clear_error(dataset, text, message):
    (dataset / "manifest.json").write_text(text)
    with pytest.raises(FacerigError, match=message) as err:
        Manifest.load(dataset)
    assert str(dataset / "manifest.json") in str(err.value)


@pytest.mark.parametrize("name", ["../../etc", "a/b", "..", ""])
def test_a_clip_name_that_is_not_a_plain_file_name_is_refused(dataset, name):
    data = json.loads((dataset / "manifest.json").read_text())
    data["clips"][0]["name"] = name
    (dataset / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(FacerigError, match="is not a plain file name"):
        Manifest.load(dataset)


def test_a_region_file_without_its_frame_tensor_names_what_is_missing(dataset):
    path = dataset / "regions" / "mouth" / "c0.safetensors"
    save_arrays(path, {"patches": np.zeros((2, 16, 24, 3), np.uint8), "vertices": np.zeros((2, 3, 3), np.float32)})
    with pytest.raises(FacerigError, match="c0.safetensors: missing tensor 'frame'"):
        load_region_frames(dataset, "mouth")
