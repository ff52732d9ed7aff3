"""The demo-head builder: a small rebuild, its topology and latent meaning, and the committed head."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from facerig.demo import build
from facerig.head import demo_head_path, load_head
from facerig_plugins.pca import PCARegionModel


@pytest.fixture(scope="module")
def small_head(tmp_path_factory) -> Path:
    pytest.importorskip("mediapipe", reason="building the demo head needs mediapipe (FaceMesh)")
    pytest.importorskip("skimage", reason="building the demo head needs scikit-image (the astronaut photo)")
    out = tmp_path_factory.mktemp("demo") / "head"
    assert build.main(["--out", str(out), "--size", "128", "--grid", "3", "--quiet"]) == 0
    return out


def _models(head):
    return {r.name: PCARegionModel.load(head.region_path(r.name)) for r in head.regions}


def _decode(model, head, name: str, z: tuple[float, float]) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Patch and region vertices keyed by mesh vertex index."""
    patch, verts = model.decode(np.array(z, np.float32))
    return patch, dict(zip(head.region_vertices[name].tolist(), verts, strict=True))


def test_rebuild_loads_with_both_regions(small_head):
    head = load_head(small_head)
    assert [r.name for r in head.regions] == ["eyes", "mouth"]
    assert head.texture.shape == (128, 128, 3)
    assert head.vertices.shape == (build.MESH_VERTICES, 3) and head.triangles.shape == (910, 3)
    assert head.spec.metres_per_unit == 0.001
    assert sorted(p.name for p in small_head.iterdir()) == ["head.toml", "mesh.safetensors", "plate.png", "regions",
                                                           "texture.png"]
    assert head.plate_path == small_head / "plate.png"
    eyes, mouth = head.region("eyes").roi, head.region("mouth").roi
    assert eyes[1] + eyes[3] <= mouth[1], "eye and mouth rectangles must not overlap"
    for name, model in _models(head).items():
        roi = head.region(name).roi
        assert model.patch_shape == (roi[3], roi[2])
        assert model.vertex_count == len(head.region_vertices[name])


def test_latent_y_changes_the_patch_substantially(small_head):
    head = load_head(small_head)
    for name, model in _models(head).items():
        low, _ = model.decode(np.array([0.0, -3.0], np.float32))
        high, _ = model.decode(np.array([0.0, 3.0], np.float32))
        assert np.abs(high - low).mean() > 0.02, name


def test_latent_axes_mean_what_the_docs_say(small_head):
    head = load_head(small_head)
    models = _models(head)
    # Mesh y is up.  eyes y: + more open (upper lid 159 further above lower lid 145).
    _, shut = _decode(models["eyes"], head, "eyes", (0.0, -2.0))
    _, wide = _decode(models["eyes"], head, "eyes", (0.0, 1.0))
    assert wide[159][1] - wide[145][1] > shut[159][1] - shut[145][1] + 1.0
    # eyes x: + the iris (mesh vertex 468) moves towards +x.
    _, left = _decode(models["eyes"], head, "eyes", (-2.0, 0.0))
    _, right = _decode(models["eyes"], head, "eyes", (2.0, 0.0))
    assert right[468][0] > left[468][0] + 0.5
    # mouth y: + open (inner lips 13 / 14 apart); x: + wider (corners 61 / 291 apart).
    _, closed = _decode(models["mouth"], head, "mouth", (0.0, -2.0))
    _, opened = _decode(models["mouth"], head, "mouth", (0.0, 2.0))
    assert opened[13][1] - opened[14][1] > closed[13][1] - closed[14][1] + 3.0
    _, narrow = _decode(models["mouth"], head, "mouth", (-2.0, 0.0))
    _, broad = _decode(models["mouth"], head, "mouth", (2.0, 0.0))
    assert broad[291][0] - broad[61][0] > narrow[291][0] - narrow[61][0] + 3.0


def test_topology_is_a_manifold_disc(small_head):
    head = load_head(small_head)
    edges: dict[tuple[int, int], int] = {}
    directed: set[tuple[int, int]] = set()
    for tri in head.triangles.tolist():
        for a, b in zip(tri, tri[1:] + tri[:1], strict=True):
            edges[(min(a, b), max(a, b))] = edges.get((min(a, b), max(a, b)), 0) + 1
            assert (a, b) not in directed, "inconsistent winding"
            directed.add((a, b))
    assert max(edges.values()) == 2
    assert sum(1 for n in edges.values() if n == 1) == 36  # only the face outline is open
    assert len({v for e in edges for v in e}) == build.MESH_VERTICES  # no unused vertex
    xy = head.vertices[:, :2].astype(np.float64)
    assert (build.signed_areas(xy, head.triangles) > 0).mean() > 0.95  # counter-clockwise from the front
    assert (build.signed_areas(head.uvs.astype(np.float64), head.triangles) > 0).all()  # UVs unfolded


def test_texels_off_the_mesh_are_filled_not_black(small_head):
    head = load_head(small_head)
    size = head.texture.shape[0]
    tex_px = np.stack([head.uvs[:, 0] * size, (1.0 - head.uvs[:, 1]) * size], 1).astype(np.float64)
    ids, _ = build.rasterize(tex_px[head.triangles], size, size)
    off = head.texture[ids < 0].astype(int)
    assert len(off) > 0 and off.sum(1).min() > 60


def test_camera_looks_at_the_face_from_the_front(small_head):
    cam = load_head(small_head).spec.camera
    assert cam.position[2] > cam.target[2] + 100.0
    assert cam.near < cam.position[2] - 100.0 < cam.far


def test_rasterize_covers_each_pixel_once_with_exact_weights():
    square = np.array([[[0, 0], [8, 0], [8, 6]], [[0, 0], [8, 6], [0, 6]]], np.float64)
    ids, bary = build.rasterize(square, 8, 6)
    assert (ids >= 0).all()
    np.testing.assert_allclose(bary.sum(-1), 1.0)
    rows, cols = np.mgrid[0:6, 0:8]
    centres = np.stack([cols + 0.5, rows + 0.5], -1)
    rebuilt = np.einsum("hwk,hwkd->hwd", bary, square[ids])
    np.testing.assert_allclose(rebuilt, centres, atol=1e-9)


def test_locate_is_exact_near_edges():
    tris = np.array([[[0, 0], [4, 0], [0, 4]], [[4, 0], [4, 4], [0, 4]]], np.float64)
    pts = np.random.default_rng(0).uniform(0.01, 3.99, size=(500, 2))
    t, lam = build.locate(pts, tris)
    assert (t >= 0).all() and (lam.min(1) >= -1e-9).all()
    np.testing.assert_array_equal(t, (pts.sum(1) > 4).astype(int))


def test_dataset_from_the_virtual_capture_trains_vaes_into_the_head(tmp_path, monkeypatch):
    import dataclasses

    from facerig_plugins import vae

    pytest.importorskip("mediapipe", reason="building the demo head needs mediapipe (FaceMesh)")
    # The cpu-conv preset's network (the committed demo head's; its tensors are stored as float16), on 14 frames:
    # its refusals of too few frames and of a run that learned nothing are beside this test's point.
    monkeypatch.setitem(vae.PRESETS, "cpu-conv", dataclasses.replace(vae.PRESETS["cpu-conv"], min_frames=2, min_gain=0.0))
    pytest.importorskip("skimage", reason="building the demo head needs scikit-image (the astronaut photo)")
    from facerig.capture.dataset import Manifest, load_region_frames
    from facerig.demo.neural import train_demo_vae
    from facerig.registry import Registry, load_region_models

    head_dir, ds = tmp_path / "head", tmp_path / "ds"
    assert build.main(["--out", str(head_dir), "--size", "96", "--grid", "3", "--dataset", str(ds),
                       "--dataset-grid", "4", "--quiet"]) == 0
    manifest = Manifest.load(ds)
    assert [f.split for f in manifest.frames].count("val") == 16 // build.VAL_EVERY
    train = load_region_frames(ds, "mouth", "train")
    assert train["patches"].dtype == np.uint8 and len(train["patches"]) == 16 - 16 // build.VAL_EVERY
    # The cpu-conv preset: its tensors are large enough to be stored as float16 (tiny's are not).
    train_demo_vae(ds, head_dir, preset="cpu-conv", epochs=1, progress=False)
    head = load_head(head_dir)
    assert {r.plugin for r in head.regions} == {"vae"}
    assert (head_dir / "regions" / "mouth_pca" / "model.safetensors").is_file()  # the PCA models kept aside
    assert not (head_dir / ".train").exists()  # checkpoints stay out of the head
    models = load_region_models(head, Registry())
    assert all(m.store_float16 for m in models.values())  # stored as the committed demo head is
    patch, verts = models["eyes"].decode(np.float32([1.0, -1.0]))
    assert patch.shape == (head.region("eyes").roi[3], head.region("eyes").roi[2], 3) and np.isfinite(verts).all()


def test_committed_demo_head_loads_and_decodes():
    from facerig.registry import Registry, load_region_models

    head = load_head(demo_head_path())
    assert [r.name for r in head.regions] == ["eyes", "mouth"]
    root = demo_head_path()
    files = {p.relative_to(root): p.stat().st_size for p in root.rglob("*") if p.is_file()}
    # SPEC §3: committed demo-head assets, 20 MB at most in all.  Two cpu-preset VAEs stored in float16
    # (~9.6 MB), the PCA models beside them (~3 MB), mesh and texture: ~12.8 MB; the plate 0.4 MB.
    assert sum(files.values()) <= 20_000_000, sorted(files.items(), key=lambda kv: -kv[1])
    models = load_region_models(head, Registry())
    assert all(m.store_float16 for m in models.values())
    for name, model in models.items():
        patches, verts = model.decode_batch(np.array([[0, 0], [-3, 3], [4, -4]], np.float32))
        roi = head.region(name).roi
        assert patches.shape == (3, roi[3], roi[2], 3)
        assert verts.shape == (3, len(head.region_vertices[name]), 3)
        assert np.isfinite(verts).all() and patches.min() >= 0.0 and patches.max() <= 1.0


@pytest.mark.gl
def test_committed_plate_is_the_portrait_at_the_heads_camera(gl_context):
    """The neutral face rendered over the demo head's plate, with the texture's own light, shows what the
    plate shows: the plate is the portrait seen through the head's camera, aligned with the mesh."""
    from facerig.render.plate import border_distance, feather_width, fit_plate, read_plate
    from facerig.render.renderer import Renderer

    head = load_head(demo_head_path())
    plate = read_plate(head.plate_path)
    assert plate.shape == (512, 910, 3)  # 16:9 at the camera's vertical field
    fitted = fit_plate(plate, 256, 256)
    r = Renderer(head.triangles, head.uvs, head.spec.camera, (256, 256), samples=0, ctx=gl_context)
    r.set_texture(head.texture)
    plain = r.render(head.vertices).copy()
    face = np.abs(plain.astype(float) - np.round(np.array(r.background) * 255)).sum(-1) > 3
    cam = head.spec.camera
    r.set_plate(fitted, border_distance(head.vertices, head.triangles, np.subtract(cam.target, cam.position)),
                feather_width(head.vertices))
    r.set_shading("relative", head.vertices)
    over = r.render(head.vertices).astype(float)
    r.release()
    from scipy import ndimage

    assert face.mean() > 0.3
    band = face & (ndimage.distance_transform_edt(face) < 12)  # where the face is blended into the plate

    def error(dx: int, dy: int) -> float:
        return float(np.abs(over - np.roll(fitted, (dy, dx), axis=(0, 1))).mean(-1)[band].mean())

    aligned = error(0, 0)
    assert aligned < 10.0  # 0..255, texture detail included
    # Shifted by a few pixels either way the plate is further from the render: aligned, not merely similar.
    assert all(error(dx, dy) > aligned + 0.5 for dx, dy in ((3, 0), (-3, 0), (0, 3), (0, -3)))
