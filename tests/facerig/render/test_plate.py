"""The face on its plate: reading and fitting a plate (bad files as one line), the outer border and its
distances (seams welded, holes left hard, a closed mesh unfeathered), and the renderer drawing the plate
behind the face with the feathered border, on a real EGL context."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from facerig.errors import ConfigError
from facerig.head import load_head
from facerig.render.plate import (
    border_distance,
    feather_width,
    fit_plate,
    outer_border,
    read_plate,
    weld,
)
from facerig.render.renderer import Renderer


def grid_mesh(n: int = 6, hole: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """An n x n vertex grid in the z = 0 plane (unit spacing), optionally with its middle quad left out."""
    y, x = np.mgrid[0:n, 0:n]
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1).astype(np.float64)
    tris = []
    mid = (n - 1) // 2
    for r in range(n - 1):
        for c in range(n - 1):
            if hole and r == mid and c == mid:
                continue
            a = r * n + c
            tris += [(a, a + 1, a + n), (a + 1, a + n + 1, a + n)]
    return v, np.array(tris, np.int64)


# -- files ----------------------------------------------------------------------------------------------
def test_a_plate_is_read_as_rgb(tmp_path):
    path = tmp_path / "plate.png"
    Image.fromarray(np.full((20, 30, 4), 200, np.uint8), "RGBA").save(path)
    img = read_plate(path)
    assert img.shape == (20, 30, 3) and img.dtype == np.uint8


def _one_line(exc: pytest.ExceptionInfo, *words: str) -> None:
    text = str(exc.value)
    assert "\n" not in text
    for w in words:
        assert w in text


def test_a_missing_plate(tmp_path):
    with pytest.raises(ConfigError) as exc:
        read_plate(tmp_path / "nope.png")
    _one_line(exc, "--plate", "nope.png", "no such file")


def test_a_folder_is_not_a_plate(tmp_path):
    with pytest.raises(ConfigError) as exc:
        read_plate(tmp_path)
    _one_line(exc, "not a file")


def test_a_file_that_is_not_an_image(tmp_path):
    path = tmp_path / "plate.png"
    path.write_text("not an image at all")
    with pytest.raises(ConfigError) as exc:
        read_plate(path)
    _one_line(exc, "not a readable image")


def test_a_truncated_image(tmp_path):
    path = tmp_path / "plate.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)).save(path)
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(ConfigError) as exc:
        read_plate(path)
    _one_line(exc, "plate.png")


def _png_header_claiming(path, width: int, height: int) -> None:
    """A PNG whose header says width x height, with a tiny (wrong) body: only the header is read."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 16))
                     + chunk(b"IEND", b""))


@pytest.mark.parametrize("side", [12000, 30000])  # beyond facerig's limit; beyond Pillow's bomb limit too
def test_a_huge_plate_is_refused_from_its_header(tmp_path, side):
    path = tmp_path / "huge.png"
    _png_header_claiming(path, side, side)
    with pytest.raises(ConfigError) as exc:
        read_plate(path)
    _one_line(exc, "huge.png", "too large")


def test_fit_crops_a_wider_plate_at_its_sides():
    plate = np.zeros((10, 40, 3), np.uint8)
    plate[:, :, 0] = np.arange(40)[None, :] * 6  # a ramp across: which columns survive shows the crop
    out = fit_plate(plate, 20, 10)
    assert out.shape == (10, 20, 3)
    assert np.array_equal(out[:, :, 0], plate[:, 10:30, 0])  # the middle half: same height, centred


def test_fit_scales_to_the_output_height():
    plate = np.full((100, 100, 3), 90, np.uint8)
    assert fit_plate(plate, 50, 50).shape == (50, 50, 3)
    assert fit_plate(plate, 30, 60).shape == (60, 30, 3)  # scaled to 60 high, then cropped to 30 wide


def test_fit_repeats_the_edges_of_a_narrower_plate(caplog):
    plate = np.zeros((10, 10, 3), np.uint8)
    plate[:, 0] = 50
    plate[:, -1] = 200
    with caplog.at_level("WARNING"):
        out = fit_plate(plate, 30, 10, "plate x.png")
    assert out.shape == (10, 30, 3)
    assert (out[:, :10, 0] == 50).all() and (out[:, -10:, 0] == 200).all()
    assert "narrower" in caplog.text and "x.png" in caplog.text


# -- the border -----------------------------------------------------------------------------------------
def test_the_outer_border_of_a_grid():
    v, t = grid_mesh(6)
    border = set(outer_border(v, t).tolist())
    expected = {i for i in range(36) if i // 6 in (0, 5) or i % 6 in (0, 5)}
    assert border == expected
    d = border_distance(v, t)
    assert d[expected.pop()] == 0.0
    assert d[2 * 6 + 2] == pytest.approx(2.0)  # two steps in from the nearest side


def test_a_hole_is_not_the_outer_border():
    v, t = grid_mesh(7, hole=True)
    border = set(outer_border(v, t).tolist())
    hole = {3 * 7 + 3 - 1 - 7 + 1}  # a corner of the missing middle quad
    assert not border & hole
    assert len(border) == 24  # the outer square only


def test_a_uv_seam_is_welded():
    """The grid split down its middle column into two copies of those vertices: still one border."""
    v, t = grid_mesh(5)
    seam = np.flatnonzero(v[:, 0] == 2)
    copies = v[seam]
    v2 = np.concatenate([v, copies])
    remap = {int(s): len(v) + k for k, s in enumerate(seam)}
    t2 = t.copy()
    right = v[t].mean(1)[:, 0] > 2  # the triangles right of the seam use the copies
    t2[right] = np.vectorize(lambda i: remap.get(int(i), int(i)))(t[right])
    ids = weld(v2)
    assert (ids[len(v):] == seam).all()
    d = border_distance(v2, t2)
    centre = 2 * 5 + 2
    assert d[centre] == pytest.approx(2.0) and d[remap[centre]] == pytest.approx(2.0)


def test_a_closed_mesh_has_no_border():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    t = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    assert len(outer_border(v, t)) == 0
    assert np.isinf(border_distance(v, t)).all()


def test_the_distance_as_the_camera_sees_it():
    """A strip that bends away from the camera: flattened along the view, the far side counts less."""
    v, t = grid_mesh(5)
    bent = v.copy()
    bent[:, 2] = -3.0 * (v[:, 0] >= 3) * (v[:, 0] - 2)  # the right columns run away from the camera (-z)
    along_surface = border_distance(bent, t)
    seen = border_distance(bent, t, view_dir=np.array([0.0, 0.0, -1.0]))
    assert np.allclose(seen, border_distance(v, t))  # flattened: as the flat grid
    assert along_surface[2 * 5 + 3] > seen[2 * 5 + 3]


def test_feather_width_is_a_share_of_the_mesh_width():
    v, _ = grid_mesh(11)
    assert feather_width(v, 0.1) == pytest.approx(1.0)


# -- the renderer ---------------------------------------------------------------------------------------
def _renderer(head, ctx, size=(96, 80), samples=0) -> Renderer:
    r = Renderer(head.triangles, head.uvs, head.spec.camera, size, samples=samples, ctx=ctx)
    r.set_texture(head.texture)
    return r


def _plate(size) -> np.ndarray:
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([xx * 255 // w, yy * 255 // h, np.full_like(xx, 40)], -1).astype(np.uint8)


def test_the_plate_shows_where_the_face_is_not(synthetic_head, gl_context):
    head = load_head(synthetic_head)
    r = _renderer(head, gl_context)
    plain = r.render(head.vertices).copy()
    plate = _plate((96, 80))
    border = border_distance(head.vertices, head.triangles, np.array([0.0, 0.0, -1.0]))
    r.set_plate(plate, border, feather_width(head.vertices))
    over = r.render(head.vertices).copy()
    assert gl_context.error == "GL_NO_ERROR"
    bg = np.round(np.array(r.background) * 255)
    empty = (np.abs(plain.astype(float) - bg).sum(-1) < 1)  # where the plain render shows the background
    assert empty.mean() > 0.1
    assert np.array_equal(over[empty], plate[empty])  # exactly the plate there (one texel a pixel)
    # Well inside the face the face is drawn as before (the feather is only at the border).
    inner = np.zeros_like(empty)
    inner[30:50, 38:58] = True
    assert np.abs(over[inner].astype(int) - plain[inner]).max() <= 1
    # In the band at the border the pixel lies between the face and the plate.
    row = over[40].astype(int)
    face_cols = np.flatnonzero(~empty[40])
    edge = face_cols[0] + 1
    between = (np.minimum(plain[40, edge], plate[40, edge]) - 1 <= row[edge]) & \
              (row[edge] <= np.maximum(plain[40, edge], plate[40, edge]) + 1)
    assert between.all()
    assert np.abs(row[edge] - plain[40, edge]).sum() > 3  # and it is blended, not the face alone
    r.set_plate(None)
    assert np.array_equal(r.render(head.vertices), plain)  # back to the plain background
    r.release()


def test_a_hard_edge_without_feather(synthetic_head, gl_context):
    head = load_head(synthetic_head)
    r = _renderer(head, gl_context)
    plain = r.render(head.vertices).copy()
    plate = _plate((96, 80))
    r.set_plate(plate)  # no border distances, no feather: the face as it is, the plate around it
    over = r.render(head.vertices)
    bg = np.round(np.array(r.background) * 255)
    face = np.abs(plain.astype(float) - bg).sum(-1) >= 1
    assert np.array_equal(over[face], plain[face])
    assert np.array_equal(over[~face], plate[~face])
    r.release()


def test_a_plate_of_the_wrong_size_or_feather_without_distances(synthetic_head, gl_context):
    head = load_head(synthetic_head)
    r = _renderer(head, gl_context)
    with pytest.raises(ValueError, match="fit it first"):
        r.set_plate(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="border distances"):
        r.set_plate(_plate((96, 80)), None, 2.0)
    r.release()


def test_relative_shading_renders_the_neutral_face_as_its_texture(synthetic_head, gl_context):
    head = load_head(synthetic_head)
    r = _renderer(head, gl_context)
    r.set_shading("none")
    unlit = r.render(head.vertices).copy()
    r.set_shading("relative", head.vertices)
    relative = r.render(head.vertices).copy()
    assert np.abs(relative.astype(int) - unlit).max() <= 2  # the neutral face: its texture's own light
    r.set_shading("lambert")
    lit = r.render(head.vertices).copy()
    assert np.abs(lit.astype(int) - unlit).mean() > 5  # the lambert light darkens it
    # A vertex turned away from the light gets darker under relative shading too.
    r.set_shading("relative", head.vertices)
    from facerig.render.renderer import pose_matrix

    turned = r.render(head.vertices, model=pose_matrix((0.0, -40.0, 0.0), np.zeros(3)))
    assert turned.mean() != relative.mean()
    with pytest.raises(ValueError):
        r.set_shading("phong")
    with pytest.raises(ValueError):
        r.set_shading("relative")
    r.release()
