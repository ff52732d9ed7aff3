"""Compositor: patches land inside their ROI (Poisson or feathered); vertices through the mesh blend."""

import numpy as np
import pytest

from facerig.compose.compositor import BlendOptions, Compositor, RegionLayout, feather_ramp
from facerig.compose.texblend import seam_gradient_error
from facerig.head import load_head, vertices_in_roi


def test_feather_ramp_is_zero_at_the_border_and_one_inside():
    a = feather_ramp(20, 30, 4.0)[..., 0]
    assert a[0].max() == 0 and a[:, 0].max() == 0 and a[-1].max() == 0
    assert a[10, 15] == 1.0
    assert np.all(np.diff(a[:10, 15]) >= 0)


def test_patch_changes_only_its_roi_and_vertices_only_its_region():
    tex = np.full((64, 64, 3), 100, np.uint8)
    u, v = np.meshgrid(np.linspace(0, 1, 9), np.linspace(0, 1, 9))
    uvs = np.stack([u.ravel(), v.ravel()], 1)
    verts = np.zeros((81, 3), np.float32)
    roi = (8, 8, 40, 30)
    idx = vertices_in_roi(uvs, roi, 64, 64)
    opts = BlendOptions(texture="feather", geometry="feather", texture_feather_px=3, geometry_feather=0.2)
    comp = Compositor(tex, verts, None, uvs, None, [RegionLayout("r", roi, idx)], opts)
    comp.set_region("r", np.ones((30, 40, 3), np.float32), np.full((len(idx), 3), 5.0, np.float32))
    out = comp.texture
    mask = np.zeros((64, 64), bool)
    mask[8:38, 8:48] = True
    assert np.all(out[~mask] == 100)
    assert np.all(out[20, 25] == 255)
    assert out[8, 25, 0] == 100  # outer ring keeps the head's texture
    moved = np.abs(comp.vertices).sum(1) > 0
    assert set(np.flatnonzero(moved)) <= set(idx)
    assert comp.vertices[idx].max() <= 5.0
    assert comp.base_texture[20, 25, 0] == 100  # the base is never written


@pytest.fixture(scope="module")
def demo():
    from facerig.head import demo_head_path

    return load_head(demo_head_path())


def _compositor(head, **kw):
    return Compositor.for_head(head, BlendOptions(**kw))


def test_poisson_default_hides_a_lighting_seam_that_a_paste_shows(demo):
    x, y, w, h = demo.region("mouth").roi
    brighter = np.clip(demo.texture[y : y + h, x : x + w] / 255.0 * 1.15 + 0.05, 0, 1).astype(np.float32)
    ref = demo.texture.astype(np.float32) / 255.0
    errs = {}
    for mode in ("none", "poisson"):
        comp = _compositor(demo, texture=mode)
        comp.store("mouth", comp.blend_patches("mouth", brighter[None])[0], None)
        errs[mode] = seam_gradient_error(comp.texture.astype(np.float32) / 255.0, ref, (x, y, w, h))
    assert errs["poisson"] < errs["none"] / 5


def test_jaw_drop_moves_the_chin_with_laplacian_blending_only(demo):
    idx = demo.region_vertices["mouth"]
    dropped = demo.vertices[idx] + np.float32([0, -8, 0])
    below = demo.vertices[:, 1] < demo.vertices[idx, 1].min() - 1.0  # the chin, outside the mouth ROI
    assert below.any()
    moved = {}
    for mode in ("laplacian", "feather"):
        comp = _compositor(demo, geometry=mode)
        comp.store("mouth", None, dropped)
        moved[mode] = float(np.mean(comp.vertices[below, 1] - demo.vertices[below, 1]))
    assert moved["feather"] == 0.0
    assert moved["laplacian"] < -4.0


def test_store_returns_fresh_texels_and_checks_shapes(demo):
    comp = _compositor(demo)
    x, y, w, h = demo.region("eyes").roi
    a = comp.store("eyes", np.full((h, w, 3), 0.5, np.float32), None)
    b = comp.store("eyes", np.full((h, w, 3), 0.25, np.float32), None)
    assert a is not b and a[0, 0, 0] == 128 and b[0, 0, 0] == 64
    with pytest.raises(ValueError, match="eyes"):
        comp.store("eyes", np.zeros((h + 1, w, 3), np.float32), None)
    with pytest.raises(ValueError, match="vertices"):
        comp.store("eyes", None, np.zeros((3, 3), np.float32))


def test_unknown_blend_option_is_refused():
    with pytest.raises(ValueError, match="texture"):
        BlendOptions(texture="smudge").validate()
    with pytest.raises(ValueError, match="poisson_solver"):
        BlendOptions(poisson_solver="magic").validate()
