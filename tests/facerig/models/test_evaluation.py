"""``facerig eval``: metrics on known cases, the JSON shape of SPEC §1, the table, figures, the CLI."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from facerig.capture import dataset as ds
from facerig.cli import eval as eval_cli
from facerig.errors import FacerigError
from facerig.models.evaluation import (
    INTERP_POINTS,
    PSNR_CAP,
    closed_open_frames,
    evaluate,
    figures,
    format_table,
    geometry_mad,
    gradient_magnitude,
    interpolation_pairs,
    interpolation_score,
    nearest_patches,
    psnr,
    sharpness_ratio,
    ssim,
    texture_mae,
)
from facerig.region_model import RegionModel
from facerig_plugins.gplvm import GPLVMRegionModel
from facerig_plugins.pca import PCARegionModel

TEX, GRID, ROI = 32, 9, (4, 8, 24, 12)
N_TRAIN, N_VAL = 16, 6


class LookupModel(RegionModel):
    """A 'perfect' model for tests: remembers frames; encode = index of the nearest, decode = that
    frame plus a fixed offset (0 for a perfect reconstruction)."""

    plugin_name = "lookup"

    def __init__(self, patches, vertices, offset_patch=0.0, offset_vertices=0.0):
        self.patches = np.asarray(patches, np.float32)
        self.vertices = np.asarray(vertices, np.float32)
        self.offset_patch, self.offset_vertices = float(offset_patch), float(offset_vertices)
        self.latent_dim = 1
        self.latent_bounds = np.float32([[-4.0, 4.0]])
        self.patch_shape = self.patches.shape[1:3]
        self.vertex_count = self.vertices.shape[1]

    def decode_batch(self, z):
        i = np.clip(np.round(np.asarray(z)[:, 0]).astype(int), 0, len(self.patches) - 1)
        return self.patches[i] + self.offset_patch, self.vertices[i] + self.offset_vertices

    def encode(self, patch, vertices):
        d = (np.abs(self.patches - patch).reshape(len(self.patches), -1).sum(1)
             + np.abs(self.vertices - vertices).reshape(len(self.vertices), -1).sum(1))
        return np.float32([np.argmin(d)])

    def _config(self) -> dict[str, Any]:
        return {"offset_patch": self.offset_patch, "offset_vertices": self.offset_vertices}

    def _tensors(self):
        return {"patches": self.patches, "vertices": self.vertices}

    @classmethod
    def _from_saved(cls, config, tensors):
        return cls(tensors["patches"], tensors["vertices"], config["offset_patch"], config["offset_vertices"])


class FakeRegistry:
    classes = {"lookup": LookupModel, "pca": PCARegionModel, "gplvm": GPLVMRegionModel}

    def get(self, group, name):
        return self.classes[name]


REGISTRY = FakeRegistry()


def _mesh():
    u, v = np.meshgrid(np.linspace(0, 1, GRID), np.linspace(0, 1, GRID))
    uvs = np.stack([u.ravel(), v.ravel()], 1).astype(np.float32)
    verts = np.stack([(uvs[:, 0] - 0.5) * 80, (uvs[:, 1] - 0.5) * 80, np.zeros(len(uvs))], 1).astype(np.float32)
    tris = []
    for r in range(GRID - 1):
        for c in range(GRID - 1):
            a = r * GRID + c
            tris += [(a, a + 1, a + GRID), (a + 1, a + GRID + 1, a + GRID)]
    return verts, np.array(tris, np.int32), uvs


def _frames(n: int, seed: int, idx: np.ndarray, base_verts: np.ndarray):
    """Patches (uint8) with a dark bar of varying height (the "opening") and vertices that move with it."""
    rng = np.random.default_rng(seed)
    h, w = ROI[3], ROI[2]
    a = np.linspace(0, 1, n) if seed == 0 else rng.uniform(0, 1, n)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([0.6 + 0.1 * np.sin(xx / 3), 0.5 + 0.1 * np.cos(yy / 2), 0.45 + 0 * xx], -1)
    patches, verts = [], []
    for ai in a:
        p = base.copy()
        half = ai * (h / 2 - 1)
        p[np.abs(yy - h / 2 + 0.5) < half] = 0.1
        patches.append(p)
        vv = base_verts[idx].copy()
        vv[:, 1] -= 3.0 * ai
        verts.append(vv)
    return (np.stack(patches) * 255 + 0.5).astype(np.uint8), np.stack(verts).astype(np.float32)


def make_dataset_and_head(root: Path, plugin: str = "lookup", **offsets) -> tuple[Path, Path]:
    """A dataset (manifest, one clip, region 'eyes', train and val frames, head/) and a head whose 'eyes'
    model is ``plugin`` fitted on the train frames."""
    from facerig.head import (
        CameraSpec,
        HeadSpec,
        MeshSpec,
        RegionSpec,
        TextureSpec,
        save_head,
        vertices_in_roi,
    )

    verts, tris, uvs = _mesh()
    texture = np.full((TEX, TEX, 3), 128, np.uint8)
    idx = vertices_in_roi(uvs, ROI, TEX, TEX)
    tp, tv = _frames(N_TRAIN, 0, idx, verts)
    vp, vv = _frames(N_VAL, 1, idx, verts)
    data = root / "dataset"
    spec = HeadSpec(name="t", texture=TextureSpec("texture.png", TEX, TEX), mesh=MeshSpec("mesh.safetensors"),
                    metres_per_unit=0.001, camera=CameraSpec())
    save_head(data / "head", spec, texture, verts, tris, uvs)
    n = N_TRAIN + N_VAL
    ds.save_arrays(data / "regions" / "eyes" / "c.safetensors", {
        "patches": np.concatenate([tp, vp]), "vertices": np.concatenate([tv, vv]),
        "frame": np.arange(n, dtype=np.int32)})
    manifest = ds.Manifest(texture_size=TEX, regions=[ds.RegionEntry("eyes", list(ROI), idx.tolist())],
                           clips=[ds.ClipEntry("c", "c.mp4", 25.0, 64, 64, n)],
                           frames=[ds.FrameEntry("c", i, i / 25, True, "train" if i < N_TRAIN else "val")
                                   for i in range(n)])
    data.mkdir(exist_ok=True)
    manifest.save(data)

    head = root / f"head_{plugin}"
    train_p = tp.astype(np.float32) / 255
    if plugin == "lookup":
        model = LookupModel(np.concatenate([train_p, vp / 255]), np.concatenate([tv, vv]), **offsets)
    elif plugin == "pca":
        model = PCARegionModel.fit(train_p, tv, latent_dim=3)
    else:
        model = GPLVMRegionModel.fit(train_p, tv, latent_dim=2, max_iterations=100)
    model.save(head / "regions" / "eyes")
    save_head(head, HeadSpec(name="t", texture=TextureSpec("texture.png", TEX, TEX), mesh=MeshSpec("mesh.safetensors"),
                             metres_per_unit=0.001, camera=CameraSpec(),
                             regions=(RegionSpec("eyes", ROI, plugin, "regions/eyes"),)),
              texture, verts, tris, uvs)
    return head, data


# -- metrics ------------------------------------------------------------------------------------------
def test_metrics_of_a_perfect_reconstruction():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (3, 20, 24, 3))
    np.testing.assert_array_equal(texture_mae(a, a), 0.0)
    np.testing.assert_array_equal(psnr(a, a), PSNR_CAP)
    np.testing.assert_allclose(ssim(a, a), 1.0, atol=1e-12)
    v = rng.normal(size=(3, 7, 3))
    np.testing.assert_array_equal(geometry_mad(v, v, 0.001), 0.0)


def test_metrics_of_a_constant_offset():
    a = np.full((2, 16, 16, 3), 0.4)
    np.testing.assert_allclose(texture_mae(a + 0.1, a), 0.1)
    np.testing.assert_allclose(psnr(a + 0.1, a), 20.0)  # MSE 0.01
    v = np.zeros((2, 5, 3))
    np.testing.assert_allclose(geometry_mad(v + 2.0, v, 0.001), 0.002)  # 2 mm in metres


def test_the_blended_error_drops_smooth_shading_and_keeps_detail():
    from facerig.models.evaluation import blended_mae

    rng = np.random.default_rng(3)
    truth = rng.uniform(0.3, 0.7, (2, 20, 30, 3))
    yy, xx = np.mgrid[0:20, 0:30]
    shading = (0.002 * xx + 0.003 * yy)[None, :, :, None]  # a linear ramp: harmonic, all from the border
    np.testing.assert_allclose(texture_mae(truth + shading, truth), shading.mean(), rtol=1e-6)
    assert blended_mae(truth + shading, truth).max() < 1e-5
    blob = np.zeros_like(truth)
    blob[:, 8:12, 12:18] = 0.2  # detail the model got wrong: the blend keeps it
    raw = texture_mae(truth + blob, truth)
    assert np.all(blended_mae(truth + blob, truth) > 0.5 * raw)
    np.testing.assert_array_equal(blended_mae(truth[:, :2], truth[:, :2]), 0.0)  # no inside: nothing to show


def test_the_nearest_training_patch_error_is_each_val_frames_closest_one():
    from facerig.models.evaluation import nearest_training_mae

    rng = np.random.default_rng(5)
    train = rng.integers(40, 200, (6, 8, 10, 3)).astype(np.uint8)
    seen = train[3].copy()  # a val frame the training frames show exactly
    near = train[1].astype(np.int16)
    near[:4] += 10  # another 10 levels off on half its texels from its nearest training frame, train[1]
    val = np.stack([seen, near.astype(np.uint8)])
    res = nearest_training_mae({"train": train, "val": val})
    assert res["train"] is None
    assert res["val"] == pytest.approx((0.0 + 5.0 / 255.0) / 2, rel=1e-6)
    assert nearest_training_mae({"train": train, "val": val[:0]}) == {"train": None, "val": None}


def test_ssim_matches_scikit_image_and_handles_tiny_patches():
    metrics = pytest.importorskip("skimage.metrics")
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 1, (2, 30, 41, 3))
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1)
    ours = ssim(a, b)
    for i in range(2):
        ref = metrics.structural_similarity(a[i], b[i], data_range=1.0, channel_axis=-1, gaussian_weights=True,
                                            sigma=1.5, use_sample_covariance=False)
        assert ours[i] == pytest.approx(ref, abs=1e-6)
    small = ssim(a[:, :6, :5], b[:, :6, :5])  # smaller than the 11-texel window: still defined
    assert np.all((small > -1) & (small < 1))


def test_closed_open_frames_picks_the_ends_of_the_opening():
    _, _, uvs = _mesh()
    idx = np.arange(4)
    patches, _ = _frames(10, 0, idx, np.zeros((GRID * GRID, 3)))
    closed, opened = closed_open_frames(patches)
    assert (closed, opened) == (0, 9)  # frame 9 has the widest dark bar


# -- sharpness and interpolation --------------------------------------------------------------------------
def _textured(n: int, h: int = 24, w: int = 32, seed: int = 0) -> np.ndarray:
    """(n, h, w, 3) images in [0, 1] with edges and fine texture."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for _ in range(n):
        img = 0.5 + 0.3 * np.sign(np.sin(xx / rng.uniform(1.5, 3.0) + rng.uniform(0, 6)))[..., None] * np.ones(3)
        img += rng.normal(0, 0.05, (h, w, 3))
        img[yy > h * rng.uniform(0.3, 0.7)] *= 0.5
        out.append(np.clip(img, 0, 1))
    return np.stack(out)


def test_gradient_magnitude_of_known_images():
    flat = np.full((2, 8, 8, 3), 0.3)
    np.testing.assert_array_equal(gradient_magnitude(flat), 0.0)
    ramp = np.broadcast_to(np.arange(8.0)[None, None, :, None] * 0.1, (1, 8, 8, 3))
    np.testing.assert_allclose(gradient_magnitude(ramp), 0.1, rtol=1e-5)  # dx = 0.1 everywhere, dy = 0
    assert sharpness_ratio(flat, flat) is None  # nothing to compare with


def test_a_blurred_reconstruction_scores_worse_sharpness_than_the_exact_one():
    from scipy.ndimage import gaussian_filter

    truth = _textured(4)
    blurred = gaussian_filter(truth, sigma=(0, 1.5, 1.5, 0))
    assert sharpness_ratio(truth, truth) == pytest.approx(1.0)
    ratio = sharpness_ratio(blurred, truth)
    assert ratio < 0.7  # blurred: less gradient than the truth
    assert abs(ratio - 1) > abs(sharpness_ratio(truth, truth) - 1) + 0.3


def test_evaluate_reports_sharpness_per_split(tmp_path):
    head, data = make_dataset_and_head(tmp_path)  # a perfect reconstruction
    entry = evaluate(head, data, registry=REGISTRY)["eyes"]
    for split in ("train", "val"):
        assert entry["sharpness"][split] == pytest.approx(1.0)
        assert entry["sharpness_score"][split] == pytest.approx(0.0, abs=1e-9)
    assert entry["interpolation_score"] is not None and entry["interpolation_score"] >= 0
    assert entry["interpolation"]["points"] == INTERP_POINTS and entry["interpolation"]["pairs"]
    json.dumps(entry, allow_nan=False)


def test_nearest_patches_is_exact(monkeypatch):
    from facerig.models import evaluation

    monkeypatch.setattr(evaluation, "_NEAREST_CHUNK", 32)
    rng = np.random.default_rng(3)
    refs = rng.integers(0, 256, (70, 5, 6, 3), dtype=np.uint8)  # more than one chunk
    queries = refs[[3, 41, 69]].astype(np.float32) / 255 + 0.01
    idx, dist = nearest_patches(queries, refs)
    assert idx.tolist() == [3, 41, 69]
    np.testing.assert_allclose(dist, 0.01, atol=1e-5)


class _PathModel(RegionModel):
    """A 1-D model of the synthetic 'opening' patches: decode(z) is the patch with the bar opened by
    ``z`` (``manifold``: a real expression for every z) or the cross-fade of the closed and open patches
    (``crossfade``: PCA's path); encode(patch) reads the opening off the patch."""

    plugin_name = "path"

    def __init__(self, kind: str, closed: np.ndarray, opened: np.ndarray, vertices: np.ndarray):
        self.kind, self.closed, self.opened, self.v = kind, closed, opened, vertices
        self.latent_dim = 1
        self.latent_bounds = np.float32([[-4.0, 4.0]])
        self.patch_shape = closed.shape[:2]
        self.vertex_count = len(vertices)

    def decode_batch(self, z):
        a = np.clip(np.asarray(z, np.float32)[:, 0], 0, 1)
        if self.kind == "crossfade":
            p = (1 - a)[:, None, None, None] * self.closed + a[:, None, None, None] * self.opened
        else:
            p = np.stack([_bar(ai, *self.patch_shape) for ai in a])
        return p.astype(np.float32), np.repeat(self.v[None], len(a), 0)

    def encode(self, patch, vertices):
        return np.float32([(patch[..., 0] < 0.2).mean() / (self.opened[..., 0] < 0.2).mean()])

    def _config(self):
        return {}

    def _tensors(self):
        return {}

    @classmethod
    def _from_saved(cls, config, tensors):
        raise NotImplementedError


def _bar(a: float, h: int, w: int) -> np.ndarray:
    """A 'mouth' patch opened by a in [0, 1]: a dark bar of height a * (h - 2) on a textured skin."""
    yy, xx = np.mgrid[0:h, 0:w]
    p = np.stack([0.6 + 0.1 * np.sin(xx / 3), 0.5 + 0.1 * np.cos(yy / 2), 0.45 + 0 * xx], -1)
    p[np.abs(yy - h / 2 + 0.5) < a * (h / 2 - 1)] = 0.1
    return p


def test_a_crossfade_scores_worse_interpolation_than_a_path_through_real_frames():
    h, w = 16, 20
    openings = np.linspace(0, 1, 30)
    patches = (np.stack([_bar(a, h, w) for a in openings]) * 255 + 0.5).astype(np.uint8)
    vertices = np.zeros((len(openings), 4, 3), np.float32)
    pairs = interpolation_pairs(patches, 3)
    assert len(pairs) == 3  # closed frames paired with open ones
    assert all(openings[c] < 0.2 and openings[o] > 0.8 for c, o in pairs)
    closed, opened = _bar(0, h, w), _bar(1, h, w)
    through = interpolation_score(_PathModel("manifold", closed, opened, vertices[0]), patches, vertices)
    fade = interpolation_score(_PathModel("crossfade", closed, opened, vertices[0]), patches, vertices)
    assert through["score"] < 0.01  # every intermediate is (nearly) a real frame
    assert fade["score"] > 3 * through["score"] + 0.01  # the cross-fade's half-dark bars exist in no frame
    assert fade["score"] > 3 * fade["ends"]  # and not for want of reconstructing the ends


# -- evaluate ----------------------------------------------------------------------------------------------
def test_evaluate_perfect_model_and_json_shape(tmp_path):
    head, data = make_dataset_and_head(tmp_path)
    res = evaluate(head, data, registry=REGISTRY)
    assert set(res) == {"eyes"}
    entry = res["eyes"]
    assert entry["model"] == "lookup"
    for metric in ("geometry_mad", "texture_mae", "psnr", "ssim", "blended_mae", "mean_patch_blended_mae"):
        assert set(entry[metric]) == {"train", "val"}
    assert entry["frames"] == {"train": N_TRAIN, "val": N_VAL}
    for split in ("train", "val"):
        assert entry["geometry_mad"][split] == 0.0
        assert entry["texture_mae"][split] == 0.0
        assert entry["psnr"][split] == PSNR_CAP
        assert entry["ssim"][split] == pytest.approx(1.0)
        assert entry["blended_mae"][split] == pytest.approx(0.0, abs=1e-6)
    # every val frame's bar height is one a training frame has (texel rows are discrete): nothing new held out
    assert entry["nearest_training_mae"] == {"train": None, "val": 0.0}
    json.dumps(res, allow_nan=False)


def test_evaluate_known_offset(tmp_path):
    head, data = make_dataset_and_head(tmp_path, offset_patch=0.05, offset_vertices=1.0)
    entry = evaluate(head, data, registry=REGISTRY)["eyes"]
    for split in ("train", "val"):
        assert entry["texture_mae"][split] == pytest.approx(0.05, abs=1e-6)
        assert entry["psnr"][split] == pytest.approx(20 * np.log10(1 / 0.05), abs=1e-3)
        assert entry["geometry_mad"][split] == pytest.approx(0.001, rel=1e-5)  # 1 mm, metres_per_unit 0.001
        assert entry["blended_mae"][split] < 0.1 * entry["texture_mae"][split]  # an offset the blend removes
        assert 0 < entry["mean_patch_blended_mae"][split] < 1  # random frames: the blend does not explain them


def test_the_data_only_figures_are_computed_once_for_heads_sharing_a_dict(tmp_path, monkeypatch):
    """``data_figures``: a second head on the same dataset reuses the mean patch's and the nearest training
    patch's figures (the model campaign evaluates three heads per clip); another dataset, or the same one
    with other frames, computes them anew."""
    from facerig.models import evaluation

    calls = []
    real_mean, real_nearest = evaluation.mean_patch_mae, evaluation.nearest_training_mae
    monkeypatch.setattr(evaluation, "mean_patch_mae", lambda *a, **k: calls.append("mean") or real_mean(*a, **k))
    monkeypatch.setattr(evaluation, "nearest_training_mae", lambda p: calls.append("nearest") or real_nearest(p))
    head, data = make_dataset_and_head(tmp_path / "a")
    alone = evaluate(head, data, registry=REGISTRY)["eyes"]
    assert calls == ["mean", "mean", "nearest"]
    shared: dict = {}
    first = evaluate(head, data, registry=REGISTRY, data_figures=shared)["eyes"]
    second = evaluate(head, data, registry=REGISTRY, data_figures=shared)["eyes"]
    assert calls == ["mean", "mean", "nearest"] * 2
    for key in ("mean_patch_mae", "mean_patch_blended_mae", "nearest_training_mae"):
        assert first[key] == second[key] == alone[key]
    first["mean_patch_mae"]["val"] = -1.0  # one head's results are its own
    assert evaluate(head, data, registry=REGISTRY, data_figures=shared)["eyes"]["mean_patch_mae"] == alone["mean_patch_mae"]
    other_head, other = make_dataset_and_head(tmp_path / "b", offset_patch=0.05)
    evaluate(other_head, other, registry=REGISTRY, data_figures=shared)
    assert calls == ["mean", "mean", "nearest"] * 3
    entry = shared[(str(data.resolve()), "eyes")]
    entry["frames"]["val"][0] += 1  # as if the val split now had another count
    evaluate(head, data, registry=REGISTRY, data_figures=shared)
    assert calls == ["mean", "mean", "nearest"] * 4


def test_evaluate_refuses_a_dataset_from_another_head(tmp_path):
    head, data = make_dataset_and_head(tmp_path)
    from safetensors.numpy import load_file, save_file

    mesh = data / "head" / "mesh.safetensors"
    arrays = load_file(str(mesh))
    arrays["vertices"] = arrays["vertices"] * 1.2
    save_file(arrays, str(mesh))
    with pytest.raises(FacerigError, match="prepared for another head"):
        evaluate(head, data, registry=REGISTRY)
    manifest = ds.Manifest.load(data)
    manifest.regions[0].roi = [4, 8, 20, 12]
    manifest.save(data)
    with pytest.raises(FacerigError, match="another head"):
        evaluate(head, data, registry=REGISTRY, allow_other_head=True)
    with pytest.raises(FacerigError, match="not a facerig dataset"):
        evaluate(head, tmp_path / "nowhere", registry=REGISTRY)


def test_evaluate_empty_val_split_gives_null(tmp_path):
    head, data = make_dataset_and_head(tmp_path)
    manifest = ds.Manifest.load(data)
    for f in manifest.frames:
        f.split = "train"
    manifest.save(data)
    entry = evaluate(head, data, registry=REGISTRY)["eyes"]
    assert entry["texture_mae"]["val"] is None and entry["frames"]["val"] == 0
    assert entry["frames"]["train"] == N_TRAIN + N_VAL


def test_table_has_every_row_and_the_paper_values(tmp_path):
    head, data = make_dataset_and_head(tmp_path, offset_patch=0.05)
    res = evaluate(head, data, registry=REGISTRY)
    table = format_table(res)
    lines = table.splitlines()
    assert lines[0].startswith("| region") and "PSNR" in lines[0] and "paper VAE geometry" in lines[0]
    assert len(lines) == 2 + 2  # header, rule, train, val
    assert "0.000274" in table and "0.0163" in table and "0.0500" in table
    assert "sharpness score" in lines[0] and "interpolation score" in lines[0]
    two = format_table([("a", res), ("b", res)])
    assert len(two.splitlines()) == 2 + 4


# -- figures and CLI ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def three_heads(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval3")
    heads = {}
    for plugin in ("lookup", "pca", "gplvm"):
        head, data = make_dataset_and_head(root / plugin, plugin)
        heads[plugin] = head
    # All three heads share one dataset (identical content), as one head per model would.
    for plugin in ("pca", "gplvm"):
        shutil.rmtree(root / plugin / "dataset")
    return heads, root / "lookup" / "dataset"


def test_figures_are_written(three_heads, tmp_path):
    heads, data = three_heads
    written = figures([heads["pca"], heads["gplvm"], heads["lookup"]], data, tmp_path / "fig", registry=REGISTRY,
                      grid=5, steps=4)
    names = sorted(p.name for p in written)
    assert names == ["interpolation_eyes.png", "interpolation_nearest_eyes.png", "manifold_eyes_gplvm.png",
                     "manifold_eyes_lookup.png", "manifold_eyes_pca.png", "sharpness.png"]
    for p in written:
        assert p.stat().st_size > 1000
        with Image.open(p) as im:
            assert im.size[0] > 50 and im.size[1] > 50


def test_eval_cli_writes_json_and_prints_the_table(three_heads, tmp_path, capsys):
    heads, data = three_heads
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    eval_cli.add_parser(sub)
    out = tmp_path / "m.json"
    args = parser.parse_args(["eval", str(heads["pca"]), str(data), "--json", str(out),
                              "--compare", str(heads["gplvm"])])
    assert eval_cli.run(args, registry=REGISTRY) == 0
    res = json.loads(out.read_text())
    assert res["eyes"]["model"] == "pca"
    assert json.loads(eval_cli.compare_path(out, 1).read_text())["eyes"]["model"] == "gplvm"
    printed = capsys.readouterr().out
    assert "| eyes" in printed and "gplvm" in printed and "pca" in printed
    args = parser.parse_args(["eval", str(tmp_path / "missing"), str(data), "--json", str(out)])
    with pytest.raises(FacerigError, match="no such head"):
        eval_cli.run(args, registry=REGISTRY)


def test_mean_patch_baseline_is_the_floor_a_model_must_beat():
    from facerig.models.evaluation import mean_patch_mae

    train = np.stack([np.full((2, 3, 3), 0, np.uint8), np.full((2, 3, 3), 255, np.uint8)])
    val = np.full((1, 2, 3, 3), 255, np.uint8)
    out = mean_patch_mae({"train": train, "val": val})
    assert out["train"] == pytest.approx(127.5 / 255)
    assert out["val"] == pytest.approx(127.5 / 255)
    assert mean_patch_mae({"train": train[:0], "val": val}) == {"train": None, "val": None}
