"""Poisson texture integration (paper §5.2): exact solvers agree, the ring is the base, seams vanish."""

import numpy as np
import pytest

from facerig.compose.texblend import METHODS, TextureBlender, seam_gradient_error

BLENDING = ("jacobi", "exact", "dst")


def _texture(h=64, w=80, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _patch(roi, seed=1, lo=0.2, hi=0.8):
    x, y, w, h = roi
    return np.random.default_rng(seed).uniform(lo, hi, (h, w, 3)).astype(np.float32)


def _crop(tex, roi):
    x, y, w, h = roi
    return tex[y : y + h, x : x + w]


def _composite(base, roi, patch):
    out = base.astype(np.float64) / 255.0 if base.dtype == np.uint8 else base.astype(np.float64).copy()
    x, y, w, h = roi
    out[y : y + h, x : x + w] = patch
    return out


def _seam_case(size=128, roi=(30, 40, 64, 48)):
    """A smooth gradient plus fine detail, and a patch of the ROI under other lighting (gain + offset)."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    rng = np.random.default_rng(7)
    detail = 0.04 * np.sin(2 * np.pi * 9 * xx) * np.cos(2 * np.pi * 7 * yy) + 0.02 * rng.standard_normal(
        (size, size)
    )
    tex = np.stack([0.25 + 0.3 * xx + 0.1 * yy, 0.3 + 0.2 * yy, 0.35 + 0.1 * xx], -1) + detail[..., None]
    tex = np.round(np.clip(tex, 0, 1) * 255).astype(np.uint8)
    gain, offset = np.array([1.2, 1.1, 1.05]), np.array([0.12, 0.08, 0.03])
    patch = np.clip(_crop(tex, roi) / 255.0 * gain + offset, 0, 1).astype(np.float32)
    return tex, roi, patch


def test_methods_are_listed():
    assert set(METHODS) == {"jacobi", "exact", "dst", "none"}


@pytest.mark.parametrize(
    "roi", [(3, 4, 20, 13), (0, 0, 80, 64), (10, 10, 3, 3), (5, 5, 4, 3), (2, 1, 3, 17), (1, 1, 31, 5)]
)
def test_dst_equals_exact(roi):
    tex, p = _texture(), _patch(roi)
    exact = TextureBlender(tex, roi, "exact").blend(p)
    dst = TextureBlender(tex, roi, "dst").blend(p)
    assert exact.dtype == dst.dtype == np.float32 and exact.shape == p.shape
    np.testing.assert_allclose(dst, exact, atol=1e-5, rtol=0)
    if min(roi[2:]) >= 3:
        assert np.abs(exact - p)[1:-1, 1:-1].max() > 1e-3  # the interior did change


@pytest.mark.parametrize("method", ["exact", "dst", "jacobi"])
def test_blend_batch_equals_blend(method):
    tex, roi = _texture(), (3, 4, 20, 13)
    patches = np.stack([_patch(roi, seed=s) for s in range(3)])
    b = TextureBlender(tex, roi, method)
    batch = b.blend_batch(patches)
    assert batch.shape == patches.shape and batch.dtype == np.float32
    for p, out in zip(patches, batch, strict=True):
        np.testing.assert_allclose(out, b.blend(p), atol=1e-6, rtol=0)


@pytest.mark.parametrize("roi", [(4, 4, 1, 9), (4, 4, 9, 1), (4, 4, 2, 2), (4, 4, 2, 7), (0, 0, 1, 1)])
@pytest.mark.parametrize("method", BLENDING)
def test_roi_without_interior_returns_the_base(roi, method):
    tex = _texture()
    p = _patch(roi)
    out = TextureBlender(tex, roi, method).blend(p)
    np.testing.assert_array_equal(out, _crop(tex, roi).astype(np.float32) / 255)
    np.testing.assert_array_equal(TextureBlender(tex, roi, "none").blend(p), p)


@pytest.mark.parametrize("method", BLENDING)
def test_ring_equals_base_exactly_and_outside_is_untouched(method):
    tex, roi = _texture(), (7, 5, 33, 21)
    p = _patch(roi, lo=0.0, hi=1.0)
    tex_before = tex.copy()
    b = TextureBlender(tex, roi, method)
    out = b.blend(p)
    b.blend(p)  # a second call sees the same base
    ring = np.ones(p.shape[:2], bool)
    ring[1:-1, 1:-1] = False
    base = _crop(tex, roi).astype(np.float32) / 255
    np.testing.assert_array_equal(out[ring], base[ring])
    assert out.min() >= 0.0 and out.max() <= 1.0
    np.testing.assert_array_equal(tex, tex_before)
    np.testing.assert_array_equal(b.blend(p), out)


@pytest.mark.parametrize("method", ["exact", "dst"])
def test_a_constant_offset_is_removed(method):
    tex = (30 + _texture() * 0.6).astype(np.uint8)  # 30..183: room for the offsets without clipping
    roi = (9, 6, 41, 30)
    base = _crop(tex, roi) / 255.0
    p = np.clip(base + np.array([0.1, -0.1, 0.2]), 0, 1).astype(np.float32)
    assert np.abs(p - base).min() > 0.099  # nothing was clipped back onto the base
    np.testing.assert_allclose(TextureBlender(tex, roi, method).blend(p), base, atol=1e-5, rtol=0)


def test_blending_is_affine_in_the_patch():
    tex, roi = _texture(), (3, 4, 20, 13)
    p1, p2 = _patch(roi, seed=2, lo=0.4, hi=0.6), _patch(roi, seed=3, lo=0.4, hi=0.6)
    b = TextureBlender(tex, roi, "dst")
    r1, r2 = b._solve(p1[None])[0], b._solve(p2[None])[0]  # unclipped: affinity holds before the clip
    mixed = b._solve((0.3 * p1 + 0.7 * p2)[None])[0]
    np.testing.assert_allclose(mixed, 0.3 * r1 + 0.7 * r2, atol=1e-5, rtol=0)


def test_jacobi_converges_to_exact():
    # 8x6 interior: Jacobi's spectral radius (cos(pi/9) + cos(pi/7)) / 2 = 0.92, so 600 steps are plenty
    # (kept small: each step is a torch call, and torch's threads are slow on a busy 2-core machine).
    tex, roi = _texture(), (3, 4, 10, 8)
    p = _patch(roi)
    exact = TextureBlender(tex, roi, "exact").blend(p)
    jac = TextureBlender(tex, roi, "jacobi", iterations=600).blend(p)
    np.testing.assert_allclose(jac, exact, atol=1e-4, rtol=0)
    few = TextureBlender(tex, roi, "jacobi", iterations=25).blend(p)
    assert np.abs(few - exact).mean() > np.abs(jac - exact).mean()


def test_blending_removes_the_seam_of_a_patch_under_other_lighting():
    tex, roi, patch = _seam_case()
    ref = tex / 255.0
    err = {
        m: seam_gradient_error(_composite(tex, roi, TextureBlender(tex, roi, m).blend(patch)), ref, roi)
        for m in ("none", "dst", "exact", "jacobi")
    }
    assert err["none"] > 0.03  # the pasted patch shows a seam
    assert err["dst"] < err["none"] / 20  # measured: ~67x
    assert err["exact"] == pytest.approx(err["dst"], abs=1e-5)
    assert err["jacobi"] < err["none"] / 3  # 25 iterations already hide most of it


def test_seam_gradient_error_averages_the_pairs_that_touch_the_ring():
    rng = np.random.default_rng(4)
    a, b = rng.random((9, 11, 3)), rng.random((9, 11, 3))
    roi = (2, 3, 5, 4)
    x, y, w, h = roi

    def on_ring(r, c):
        inside = y <= r < y + h and x <= c < x + w
        return inside and (r in (y, y + h - 1) or c in (x, x + w - 1))

    vals = []
    for r in range(9):
        for c in range(11):
            for r2, c2 in ((r, c + 1), (r + 1, c)):
                if r2 < 9 and c2 < 11 and (on_ring(r, c) or on_ring(r2, c2)):
                    vals.extend(np.abs((a[r2, c2] - a[r, c]) - (b[r2, c2] - b[r, c])))
    assert seam_gradient_error(a, b, roi) == pytest.approx(np.mean(vals), rel=1e-12)
    assert seam_gradient_error(a, a, roi) == 0.0


def test_bad_input_raises_value_error_naming_it():
    tex = _texture()
    with pytest.raises(ValueError, match="method"):
        TextureBlender(tex, (0, 0, 8, 8), "laplace")
    with pytest.raises(ValueError, match="outside"):
        TextureBlender(tex, (75, 0, 8, 8))
    with pytest.raises(ValueError, match="outside"):
        TextureBlender(tex, (-1, 0, 8, 8))
    with pytest.raises(ValueError, match="positive"):
        TextureBlender(tex, (0, 0, 0, 8))
    with pytest.raises(ValueError, match="roi"):
        TextureBlender(tex, (0, 0, 8))
    with pytest.raises(ValueError, match="base_texture"):
        TextureBlender(tex[..., 0], (0, 0, 8, 8))
    b = TextureBlender(tex, (0, 0, 8, 6))
    with pytest.raises(ValueError, match=r"patch.*\(6, 8, 3\)"):
        b.blend(np.zeros((8, 6, 3), np.float32))
    with pytest.raises(ValueError, match="patch: expected floats"):
        b.blend(np.zeros((6, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="patches"):
        b.blend_batch(np.zeros((6, 8, 3), np.float32))
    with pytest.raises(ValueError, match="patches"):
        b.blend_batch(np.zeros((2, 6, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="outside"):
        seam_gradient_error(tex / 255.0, tex / 255.0, (70, 0, 20, 4))
