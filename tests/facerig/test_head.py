"""Head asset: load, validate (errors name file and field), save."""

import shutil

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from facerig.errors import ConfigError
from facerig.head import load_head, vertices_in_roi


@pytest.fixture
def head_dir(synthetic_head, tmp_path):
    d = tmp_path / "h"
    shutil.copytree(synthetic_head, d)
    return d


def edit_toml(d, old, new):
    p = d / "head.toml"
    text = p.read_text()
    assert old in text, (old, text)
    p.write_text(text.replace(old, new, 1))


def test_loads_and_selects_region_vertices_by_uv(head_dir):
    head = load_head(head_dir)
    assert head.spec.name == "synthetic"
    assert head.texture.shape == (128, 128, 3)
    assert {r.name for r in head.regions} == {"eyes", "mouth"}
    for r in head.regions:
        idx = head.region_vertices[r.name]
        x, y, w, h = r.roi
        col = head.uvs[idx, 0] * 128
        row = (1 - head.uvs[idx, 1]) * 128
        assert len(idx) > 0
        assert np.all((col >= x) & (col < x + w) & (row >= y) & (row < y + h))
    assert not head.vertices.flags.writeable


def test_uv_v_maps_to_rows_from_the_top():
    uvs = np.array([[0.5, 1.0], [0.5, 0.0], [0.5, 0.75]], np.float32)
    # v = 1 is the top row (row 0), v = 0.75 is row 25 of 100
    assert list(vertices_in_roi(uvs, (0, 0, 100, 1), 100, 100)) == [0]
    assert list(vertices_in_roi(uvs, (0, 25, 100, 1), 100, 100)) == [2]


@pytest.mark.parametrize(
    "old, new, message",
    [
        ('name = "synthetic"', "name = 3", r"head.toml: name: expected a string"),
        ("metres_per_unit = 0.001", "metres_per_unit = -1.0", r"head.toml: metres_per_unit: must be positive"),
        ("version = 1", "version = 9", r"head.toml: version: this facerig reads head format 1"),
        ("width = 128", "width = 64", r"head.toml: texture: texture.png is 128x128, head.toml says 64x128"),
        ('file = "texture.png"', 'file = "missing.png"', r"head.toml: texture.file: file .*missing.png does not exist"),
        ('name = "eyes"', 'name = "Eyes!"', r"head.toml: regions\[0\].name: must be lower-case"),
        ('name = "eyes"', 'name = "mouth"', r"head.toml: regions: region name 'mouth' appears twice"),
        ('name = "eyes"', 'name = "ping"', r"regions\[0\].name: 'ping' is reserved"),
        ('path = "regions/eyes"', 'path = "regions/none"', r"regions\[0\].path: model folder .* does not exist"),
        ("fov_y_deg = 30.0", "fov_y_deg = 0.0", r"head.toml: camera.fov_y_deg: must be between"),
        ("fov_y_deg = 30.0", "fov_y_deg = 30.0\ncolour = 1", r"head.toml: camera.colour: unknown key"),
    ],
)
def test_validation_errors_name_file_and_field(head_dir, old, new, message):
    edit_toml(head_dir, old, new)
    with pytest.raises(ConfigError, match=message):
        load_head(head_dir)


def test_roi_outside_texture(head_dir):
    text = (head_dir / "head.toml").read_text()
    start = text.index("roi = [")
    end = text.index("]", start)
    (head_dir / "head.toml").write_text(text[:start] + "roi = [100, 0, 60, 10" + text[end:])
    with pytest.raises(ConfigError, match=r"regions\[0\].roi: \[100, 0, 60, 10\] lies outside the 128x128 texture"):
        load_head(head_dir)


def test_roi_without_vertices(head_dir):
    text = (head_dir / "head.toml").read_text()
    start = text.index("roi = [")
    end = text.index("]", start)
    (head_dir / "head.toml").write_text(text[:start] + "roi = [1, 1, 1, 1" + text[end:])
    with pytest.raises(ConfigError, match=r"regions\[0\].roi: no mesh vertex"):
        load_head(head_dir)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("triangles", np.array([[0, 1, 99999]], np.int32), r"mesh.safetensors: triangles: indices must lie in"),
        ("uvs", np.full((576, 2), 2.0, np.float32), r"mesh.safetensors: uvs: must lie in \[0, 1\]"),
        ("uvs", np.zeros((5, 2), np.float32), r"mesh.safetensors: uvs: expected shape \(576, 2\)"),
        ("vertices", np.full((576, 3), np.nan, np.float32), r"mesh.safetensors: vertices: contains NaN"),
        ("basis", np.zeros((2, 5, 3), np.float32), r"mesh.safetensors: basis: expected shape \(K, 576, 3\)"),
    ],
)
def test_mesh_errors_name_the_tensor(head_dir, key, value, message):
    path = head_dir / "mesh.safetensors"
    tensors = load_file(str(path))
    tensors[key] = value
    save_file(tensors, str(path))
    with pytest.raises(ConfigError, match=message):
        load_head(head_dir)


def test_corrupt_mesh_file(head_dir):
    (head_dir / "mesh.safetensors").write_bytes(b"garbage")
    with pytest.raises(ConfigError, match="mesh.file: .*not a readable safetensors file"):
        load_head(head_dir)


def test_missing_head_toml(tmp_path):
    with pytest.raises(ConfigError, match="head.toml: no such file"):
        load_head(tmp_path)


# -- a head folder is outside data: it names only files inside itself (issue 15) --------------------------
@pytest.mark.parametrize("old,new,message", [
    ('file = "texture.png"', 'file = "/etc/passwd"', "texture.file: '/etc/passwd' must be a path inside the folder"),
    ('file = "texture.png"', 'file = "../texture.png"', "texture.file: '../texture.png' must be a path inside"),
    ('file = "mesh.safetensors"', 'file = "sub/../../mesh.safetensors"', "mesh.file: 'sub/../../mesh.safetensors'"),
    ('path = "regions/eyes"', 'path = "/tmp"', "regions[0].path: '/tmp' must be a path inside the folder"),
])
def test_paths_outside_the_head_folder_are_refused(head_dir, old, new, message):
    edit_toml(head_dir, old, new)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_head(head_dir)


def test_a_symlink_out_of_the_head_folder_is_refused(head_dir, tmp_path):
    outside = tmp_path / "elsewhere.png"
    shutil.copy(head_dir / "texture.png", outside)
    (head_dir / "link.png").symlink_to(outside)
    edit_toml(head_dir, 'file = "texture.png"', 'file = "link.png"')
    with pytest.raises(ConfigError, match="texture.file: 'link.png' leads outside the folder"):
        load_head(head_dir)
    (head_dir / "inner.png").symlink_to(head_dir / "texture.png")  # a link that stays inside is fine
    edit_toml(head_dir, 'file = "link.png"', 'file = "inner.png"')
    assert load_head(head_dir).texture.shape == (128, 128, 3)


def test_a_png_whose_header_claims_a_huge_image_is_one_clear_error(head_dir):
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", 30000, 30000, 8, 2, 0, 0, 0)  # 30000 x 30000 RGB, no pixel data behind it
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")
    (head_dir / "texture.png").write_bytes(png)
    # Pillow refuses it as a decompression bomb before facerig's own limit of 16384 a side would
    with pytest.raises(ConfigError, match=r"texture.file: .*(claims 30000x30000|DecompressionBombError)") as err:
        load_head(head_dir)
    assert "\n" not in str(err.value)


def test_a_mesh_file_too_large_to_read_is_refused_before_reading(head_dir):
    from facerig.config import MAX_MESH_BYTES

    with open(head_dir / "mesh.safetensors", "r+b") as f:
        f.truncate(MAX_MESH_BYTES + 1)  # sparse: no disk is used
    with pytest.raises(ConfigError, match="larger than a head mesh may be"):
        load_head(head_dir)
