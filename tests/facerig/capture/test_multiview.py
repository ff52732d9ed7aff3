"""Multi-view texture extraction against synthetic ground truth the project makes itself.

The template head, textured with the demo head's texture (256 x 256), is rendered unlit by
``multiview.render_view`` (facerig.geom.raster, perspective-correct) from three cameras 35 degrees apart
(256 x 256 images) over six frames of a small head rotation.  The graph cut picks a camera per triangle
and frame, the texture is re-assembled and compared with the ground truth on the covered texels.

Run as a script to write the figures somewhere: ``python tests/facerig/capture/test_multiview.py DIR``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from facerig.capture import multiview as mv
from facerig.capture.camera import FRONTAL, PinholeCamera, rodrigues

pytest.importorskip("gco")

SIZE = 256  # image and texture size
ETAS = (0.0, 0.05, 0.3, 1.0)
LAM = 1.0


def _camera(yaw_deg: float, size: int = SIZE, dist: float = 500.0, height_mm: float = 170.0) -> PinholeCamera:
    """A camera ``dist`` mm from the origin at ``yaw_deg`` about the vertical axis, looking at the origin."""
    f = 0.8 * size * dist / height_mm
    r = FRONTAL @ rodrigues(np.array([0.0, math.radians(yaw_deg), 0.0])).T
    c = dist * np.array([math.sin(math.radians(yaw_deg)), 0.0, math.cos(math.radians(yaw_deg))])
    e = np.eye(4)
    e[:3, :3], e[:3, 3] = r, -r @ c
    return PinholeCamera(size, size, f, f, size / 2, size / 2, e)


def _ground_truth_texture(size: int = SIZE) -> np.ndarray:
    from PIL import Image

    from facerig.head import demo_head_path, load_head

    im = Image.fromarray(load_head(demo_head_path()).texture).resize((size, size), Image.LANCZOS)
    return np.asarray(im, dtype=np.float64) / 255.0


def make_scene(gains=(1.0, 1.0, 1.0), n_frames: int = 6):
    """(template, ground-truth texture, cameras, frames): the head turns from -12 to +12 degrees."""
    from facerig.capture.template import Template

    tpl = Template.default()
    gt = _ground_truth_texture()
    cams = [_camera(-35.0), _camera(0.0), _camera(35.0)]
    centre = tpl.vertices.mean(0)
    frames = []
    for k in range(n_frames):
        yaw = -12.0 + 24.0 * k / max(n_frames - 1, 1)
        pitch = 4.0 * math.sin(k)
        r = rodrigues(np.radians([pitch, yaw, 0.0]))
        v = (tpl.vertices - centre) @ r.T
        images = np.stack([
            np.clip(g * mv.render_view(v, tpl.triangles, tpl.uvs, gt, cam, background=0.3)[0], 0.0, 1.0)
            for cam, g in zip(cams, gains, strict=True)
        ])
        frames.append(mv.MultiviewFrame(v, images))
    return tpl, gt, cams, frames


def textures(tpl, cams, frames, labels, poisson: bool, layout):
    return [mv.assemble_texture(f.vertices, tpl.triangles, tpl.uvs, cams, f.images, labels[k], SIZE,
                                poisson=poisson, layout=layout) for k, f in enumerate(frames)]


def mae(results, gt) -> float:
    return float(np.mean([np.abs(tex - gt)[mask].mean() for tex, mask in results]))


def seam_gradient_error(tex, gt, texel_labels) -> float:
    """Mean |(f_p - f_q) - (gt_p - gt_q)| over 4-neighbour texel pairs on different cameras."""
    errs = []
    for a, b in (((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
                 ((slice(0, -1), slice(None)), (slice(1, None), slice(None)))):
        la, lb = texel_labels[a], texel_labels[b]
        seam = (la >= 0) & (lb >= 0) & (la != lb)
        errs.append(np.abs((tex[a] - tex[b]) - (gt[a] - gt[b]))[seam])
    return float(np.concatenate(errs).mean())


def texel_labels(layout, labels):
    tri_id, _ = layout
    return np.where(tri_id >= 0, labels[np.maximum(tri_id, 0)], -1)


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture(scope="module")
def layout(scene):
    tpl = scene[0]
    return mv.uv_layout(tpl.triangles, tpl.uvs, SIZE)


@pytest.fixture(scope="module")
def sweep(scene, layout):
    """Labels, switches and texture MAE for each eta in ETAS."""
    tpl, gt, cams, frames = scene
    out = {}
    for eta in ETAS:
        labels = mv.select_cameras(frames, tpl.triangles, cams, lam=LAM, eta=eta)
        out[eta] = (labels, mv.camera_switches(labels), mae(textures(tpl, cams, frames, labels, False, layout), gt))
    return out


# --------------------------------------------------------------------------------------------------


def test_triangle_adjacency_pairs_share_an_edge(scene):
    tpl = scene[0]
    pairs, verts = mv.triangle_adjacency(tpl.triangles)
    assert np.all(pairs[:, 0] < pairs[:, 1])
    for (i, j), (a, b) in zip(pairs, verts, strict=True):
        assert {a, b} <= set(tpl.triangles[i]) and {a, b} <= set(tpl.triangles[j])
    # Every edge of a manifold mesh with boundary: 3T = 2 * interior + boundary.
    e = np.sort(np.concatenate([tpl.triangles[:, [0, 1]], tpl.triangles[:, [1, 2]], tpl.triangles[:, [2, 0]]]), 1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert len(pairs) == int((counts == 2).sum())


def test_visibility_occlusion_back_faces_and_area():
    cam = _camera(0.0, size=128)
    # Two triangles facing the camera (+z), the near one (z = 50) hiding the far one (z = -50).
    far = np.array([[-30, -30, -50], [30, -30, -50], [0, 30, -50]], float)
    near = far * [1.5, 1.5, 1] + [0, 0, 100]
    aside = far * [0.5, 0.5, 1] + [80, 0, 0]  # off to the side: not hidden
    outside = far + [300, 0, 0]  # outside the image
    v = np.concatenate([far, near, aside, outside])
    tri = np.arange(12).reshape(4, 3)
    frac, area = mv.visibility(v, tri, cam, max_size=None)
    np.testing.assert_array_equal(frac, [0.0, 1.0, 1.0, 0.0])
    # Half hidden: a near triangle over the left half (x < 0) of the far one.
    half = np.concatenate([far, [[-200, -200, 50], [0, -200, 50], [0, 200, 50]]])
    frac, _ = mv.visibility(half, tri[:2], cam, max_size=None)
    assert 0.2 < frac[0] < 0.8
    # The projected area is the exact triangle area in pixels, occluded or not.
    xy, _ = cam.project(v)
    for k in range(4):
        d1, d2 = xy[tri[k, 1]] - xy[tri[k, 0]], xy[tri[k, 2]] - xy[tri[k, 0]]
        assert area[k] == pytest.approx(0.5 * abs(d1[0] * d2[1] - d1[1] * d2[0]))
    # Seen from behind, every triangle is back-facing.
    frac, _ = mv.visibility(v, tri, _camera(180.0, size=128), max_size=None)
    assert np.all(frac == 0.0)
    # Reversed winding: back-facing for the front camera.
    frac, _ = mv.visibility(v, tri[:, ::-1], cam, max_size=None)
    assert np.all(frac == 0.0)


def test_visibility_on_the_head(scene):
    tpl, _, cams, frames = scene
    v, tri = frames[-1].vertices, tpl.triangles  # head turned +12 degrees, towards camera 2
    frac_front, _ = mv.visibility(v, tri, cams[1])
    assert (frac_front >= 0.9).mean() > 0.85
    frac_side, area_side = mv.visibility(v, tri, cams[0])  # 47 degrees off: the nose hides some cheek
    cam = cams[0].to_camera(v)[tri]
    facing = np.einsum("tk,tk->t", np.cross(cam[:, 1] - cam[:, 0], cam[:, 2] - cam[:, 0]), -cam.mean(1)) > 0
    occluded = facing & (frac_side < 0.5)
    assert occluded.sum() >= 5
    assert np.all(frac_side[~facing] == 0)
    # The occluded triangles lie near the face's centre line (behind the nose), not at its rim.
    x = (v[tri].mean(1))[:, 0]
    assert np.median(np.abs(x[occluded])) < np.median(np.abs(x[facing]))
    # A reduced z-buffer gives nearly the same answer as the full one.
    full, _ = mv.visibility(v, tri, cams[0], max_size=None)
    small, _ = mv.visibility(v, tri, cams[0], max_size=128)
    assert np.mean((full >= 0.9) == (small >= 0.9)) > 0.95


def _tiny_scene():
    """A tent of four triangles (two slopes, one towards each camera), two cameras with different gains,
    three frames of a turn: small enough to brute-force all 2^12 labellings."""
    xs, ys = np.meshgrid([-40.0, 0.0, 40.0], [-30.0, 30.0])
    v0 = np.stack([xs.ravel(), ys.ravel(), np.where(xs.ravel() == 0, 30.0, 0.0)], 1)
    tri = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]])
    uvs = (v0[:, :2] - v0[:, :2].min(0)) / np.ptp(v0[:, :2], 0)
    yy, xx = np.mgrid[0:64, 0:64] / 64.0
    tex = np.stack([0.5 + 0.4 * np.sin(6 * xx), 0.3 + 0.5 * yy, 0.5 + 0.3 * np.cos(9 * xx * yy)], -1)
    cams = [_camera(-30.0, size=64, height_mm=100.0), _camera(30.0, size=64, height_mm=100.0)]
    frames = []
    for yaw, gains in ((0.0, (0.8, 1.2)), (12.0, (0.85, 1.15)), (24.0, (0.8, 1.2))):
        v = v0 @ rodrigues(np.radians([0.0, yaw, 0.0])).T
        imgs = np.stack([np.clip(g * mv.render_view(v, tri, uvs, tex, c)[0], 0, 1) for c, g in zip(cams, gains, strict=True)])
        frames.append((v, imgs))
    return tri, cams, frames


@pytest.mark.parametrize("lam, eta", [(0.0, 0.0), (0.3, 0.02), (0.3, 0.2), (2.0, 0.05), (8.0, 0.3)])
def test_two_camera_selection_is_the_brute_force_minimum(lam, eta):
    tri, cams, frames = _tiny_scene()
    terms = mv.selection_terms(frames, tri, cams, max_size=None)
    # In the last frame the right slope faces away from camera 0: an infinite data cost.
    assert np.isinf(terms.data[2, 2:, 0]).all() and np.isfinite(terms.data[:2]).all()
    labels = mv.select_cameras(frames, tri, cams, lam=lam, eta=eta, terms=terms)
    assert labels.shape == (3, 4)
    np.testing.assert_array_equal(labels, mv.select_cameras(frames, tri, cams, lam=lam, eta=eta, max_size=None))
    got = terms.energy(labels, lam, eta)["total"]
    assert got == pytest.approx(mv.selection_energy(frames, tri, cams, labels, lam, eta, max_size=None)["total"])
    energies = {bits: terms.energy(np.array(bits).reshape(3, 4), lam, eta)["total"] for bits in np.ndindex(*(2,) * 12)}
    best = min(energies, key=energies.get)
    # With two labels, alpha expansion finds the global optimum of the integer energy; rounding to
    # 1/COST_SCALE per term is all that separates it from the float one.
    assert got <= energies[best] + 40 / mv.COST_SCALE, (labels.ravel(), best)


def test_brute_force_scene_is_not_trivial():
    """The weights above move the optimum: split by slope, uniform per frame, uniform over time."""
    tri, cams, frames = _tiny_scene()
    terms = mv.selection_terms(frames, tri, cams, max_size=None)
    optima = set()
    for lam, eta in [(0.0, 0.0), (0.3, 0.02), (0.3, 0.2), (2.0, 0.05), (8.0, 0.3)]:
        optima.add(tuple(mv.select_cameras(frames, tri, cams, lam=lam, eta=eta, terms=terms).ravel()))
    assert len(optima) >= 3, optima


def test_reconstruction_matches_ground_truth(scene, layout, sweep):
    tpl, gt, cams, frames = scene
    labels = sweep[0.3][0]
    assert labels.shape == (len(frames), len(tpl.triangles))
    assert set(np.unique(labels)) <= {-1, 0, 1, 2}
    assert len(np.unique(labels)) >= 3  # all three cameras are used
    # Every labelled triangle is seen by its camera.
    for k, f in enumerate(frames):
        vis = np.stack([mv.visibility(f.vertices, tpl.triangles, c)[0] for c in cams], 1)
        ok = labels[k] >= 0
        assert np.all(vis[np.flatnonzero(ok), labels[k][ok]] >= 0.9)
    plain = textures(tpl, cams, frames, labels, False, layout)
    blended = textures(tpl, cams, frames, labels, True, layout)
    err_plain, err_blend = mae(plain, gt), mae(blended, gt)
    print(f"texture MAE vs GT: {err_plain:.4f} sampled, {err_blend:.4f} with Poisson seams")
    assert err_plain < 0.006  # measured 0.0025
    assert err_blend < 0.008  # measured 0.0028: equal exposures, so blending has nothing to fix
    coverage = float(np.mean([m.mean() for _, m in plain]))
    assert coverage > 0.5  # the face covers most of the texture


def test_temporal_term_reduces_camera_switches(scene, sweep, tmp_path):
    switches = [sweep[eta][1] for eta in ETAS]
    errors = [sweep[eta][2] for eta in ETAS]
    print("eta", ETAS, "switches", switches, "MAE", np.round(errors, 5))
    assert switches[0] > 50  # measured 280: without the term labels flicker as the head turns
    assert sweep[0.3][1] < 0.25 * switches[0]  # measured 6
    assert all(b <= a for a, b in zip(switches, switches[1:], strict=False))
    assert errors[ETAS.index(0.3)] < errors[0] + 0.002  # the texture barely changes
    path = mv.save_switches_figure(tmp_path / "switches_vs_eta.png", ETAS, switches, errors)
    assert path.stat().st_size > 1000


def test_poisson_blending_hides_exposure_seams(layout, tmp_path):
    tpl, gt, cams, frames = make_scene(gains=(0.8, 1.0, 1.2), n_frames=2)
    labels = mv.select_cameras(frames, tpl.triangles, cams, lam=LAM, eta=0.3)
    f = frames[1]
    plain, mask = mv.assemble_texture(f.vertices, tpl.triangles, tpl.uvs, cams, f.images, labels[1], SIZE,
                                      poisson=False, layout=layout)
    blended, mask2 = mv.assemble_texture(f.vertices, tpl.triangles, tpl.uvs, cams, f.images, labels[1], SIZE,
                                         layout=layout)
    assert np.array_equal(mask, mask2)
    lt = texel_labels(layout, labels[1])
    e_plain, e_blend = seam_gradient_error(plain, gt, lt), seam_gradient_error(blended, gt, lt)
    print(f"seam gradient error: {e_plain:.4f} sampled, {e_blend:.4f} Poisson; "
          f"MAE {np.abs(plain - gt)[mask].mean():.4f} / {np.abs(blended - gt)[mask].mean():.4f}")
    assert e_plain > 0.05  # measured 0.14: a 20% exposure step
    assert e_blend < 0.2 * e_plain  # measured 0.008
    # Away from seams the texture's own gradients are kept (up to the gains).
    gx_plain, gx_blend = np.diff(plain, axis=1), np.diff(blended, axis=1)
    inner = mask[:, 1:] & mask[:, :-1] & (lt[:, 1:] == lt[:, :-1]) & (lt[:, 1:] == 1)
    assert np.abs(gx_blend - gx_plain)[inner].mean() < 0.01
    assert np.all(blended[~mask] == 0)
    mv.save_figures(tmp_path, tpl.triangles, tpl.uvs, labels, {"sampled": plain, "Poisson": blended}, gt, mask)
    assert (tmp_path / "labels_uv.png").stat().st_size > 1000
    assert (tmp_path / "texture_vs_gt.png").stat().st_size > 1000


def test_exact_pairwise_beats_potts_and_the_data_only_labels(scene):
    tpl, _, cams, frames = make_scene(gains=(0.8, 1.0, 1.2), n_frames=3)
    kw = {"lam": LAM, "eta": 0.3}
    exact = mv.select_cameras(frames, tpl.triangles, cams, pairwise="exact", **kw)
    potts = mv.select_cameras(frames, tpl.triangles, cams, pairwise="potts", **kw)
    data_only = mv.select_cameras(frames, tpl.triangles, cams, lam=0.0, eta=0.0)
    e = {name: mv.selection_energy(frames, tpl.triangles, cams, lab, **kw)["total"]
         for name, lab in (("exact", exact), ("potts", potts), ("data", data_only))}
    print("energy", e)
    assert e["exact"] <= e["potts"] + 0.01 and e["exact"] < e["data"]
    with pytest.raises(ValueError, match="pairwise"):
        mv.select_cameras(frames, tpl.triangles, cams, pairwise="nope")


def test_single_camera(scene, layout):
    tpl, gt, cams, frames = scene
    one = [mv.MultiviewFrame(f.vertices, f.images[1:2]) for f in frames[:2]]
    labels = mv.select_cameras(one, tpl.triangles, cams[1:2])
    assert set(np.unique(labels)) <= {-1, 0}
    assert (labels == 0).mean() > 0.85
    tex, mask = mv.assemble_texture(one[0].vertices, tpl.triangles, tpl.uvs, cams[1:2], one[0].images, labels[0],
                                    SIZE, layout=layout)
    assert np.abs(tex - gt)[mask].mean() < 0.01
    with pytest.raises(ValueError, match="images for"):
        mv.assemble_texture(one[0].vertices, tpl.triangles, tpl.uvs, cams, one[0].images, labels[0], SIZE)


def test_unlabelled_triangles_are_masked_out(scene, layout):
    tpl, gt, cams, frames = scene
    f = frames[2]
    labels = mv.select_cameras(frames[2:3], tpl.triangles, cams, lam=LAM, eta=0.0)[0].copy()
    labels[::7] = -1  # pretend no camera saw every 7th triangle
    tex, mask = mv.assemble_texture(f.vertices, tpl.triangles, tpl.uvs, cams, f.images, labels, SIZE, layout=layout)
    lt = texel_labels(layout, labels)
    np.testing.assert_array_equal(mask, lt >= 0)
    assert np.all(tex[~mask] == 0)
    assert np.abs(tex - gt)[mask].mean() < 0.006
    # The Poisson matrix depends on the UV layout only: the same answer from a cached factorisation.
    again, _ = mv.assemble_texture(f.vertices, tpl.triangles, tpl.uvs, cams, f.images, labels, SIZE, layout=layout)
    np.testing.assert_allclose(again, tex, atol=1e-12)


def write_figures(figures_dir: Path) -> None:
    """The experiment of these tests, its figures written to ``figures_dir``."""
    tpl, gt, cams, frames = make_scene()
    lay = mv.uv_layout(tpl.triangles, tpl.uvs, SIZE)
    sw, errs, labels = [], [], {}
    for eta in ETAS:
        labels[eta] = mv.select_cameras(frames, tpl.triangles, cams, lam=LAM, eta=eta)
        sw.append(mv.camera_switches(labels[eta]))
        errs.append(mae(textures(tpl, cams, frames, labels[eta], False, lay), gt))
    names = ["left (-35)", "front", "right (+35)"]
    lab = labels[0.3]
    f = frames[-1]
    plain, mask = mv.assemble_texture(f.vertices, tpl.triangles, tpl.uvs, cams, f.images, lab[-1], SIZE,
                                      poisson=False, layout=lay)
    blended, _ = mv.assemble_texture(f.vertices, tpl.triangles, tpl.uvs, cams, f.images, lab[-1], SIZE, layout=lay)
    mv.save_texture_figure(figures_dir / "texture_vs_gt.png", {"sampled, eta 0.3": plain, "Poisson seams": blended},
                           gt, mask)
    mv.save_switches_figure(figures_dir / "switches_vs_eta.png", ETAS, sw, errs)
    mv.save_label_figure(figures_dir / "labels_uv_eta0.png", tpl.triangles, tpl.uvs, labels[0.0], camera_names=names,
                         title="source camera per triangle (UV), eta = 0")
    mv.save_label_figure(figures_dir / "labels_uv.png", tpl.triangles, tpl.uvs, labels[0.3], camera_names=names,
                         title="source camera per triangle (UV), eta = 0.3")
    tpl, gt, cams, frames = make_scene(gains=(0.8, 1.0, 1.2), n_frames=2)
    lab = mv.select_cameras(frames, tpl.triangles, cams, lam=LAM, eta=0.3)
    f = frames[1]
    plain, mask = mv.assemble_texture(f.vertices, tpl.triangles, tpl.uvs, cams, f.images, lab[1], SIZE,
                                      poisson=False, layout=lay)
    blended, _ = mv.assemble_texture(f.vertices, tpl.triangles, tpl.uvs, cams, f.images, lab[1], SIZE, layout=lay)
    mv.save_texture_figure(figures_dir / "texture_vs_gt_gains.png", {"sampled (gains .8/1/1.2)": plain,
                                                               "Poisson seams": blended}, gt, mask)
    mv.save_label_figure(figures_dir / "labels_uv_gains.png", tpl.triangles, tpl.uvs, lab, camera_names=names,
                         title="source camera per triangle (UV), cameras with gains 0.8 / 1.0 / 1.2")
    from PIL import Image

    Image.fromarray((np.concatenate(list(f.images), 1) * 255).astype(np.uint8)).save(figures_dir / "views.png")


if __name__ == "__main__":
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/multiview_figures")
    out.mkdir(parents=True, exist_ok=True)
    write_figures(out)
    print(f"figures in {out}")
