"""Compositor: patches land inside their ROI with a feathered edge; vertices fade in from the border."""

import numpy as np

from facerig.compositor import Compositor, RegionLayout, feather_ramp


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
    from facerig.head import vertices_in_roi

    idx = vertices_in_roi(uvs, roi, 64, 64)
    comp = Compositor(tex, verts, uvs, [RegionLayout("r", roi, idx)], texture_feather_px=3, geometry_feather=0.2)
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
