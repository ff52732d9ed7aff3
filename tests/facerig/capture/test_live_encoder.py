"""Distilled live encoders (facerig.capture.live_encoder, facerig.models.distill, ``facerig distill``):
the coarse sampling live and in training agree, the student follows its teacher on held-out frames, the
folder round-trips, and a stale or broken one is recognised."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facerig.capture.live_encoder import (
    LiveEncoder,
    LiveEncoderConfig,
    find_live_encoder,
    live_encoder_dir,
    sample_grid,
    subsample,
)
from facerig.errors import FacerigError
from synthetic_dataset import ROI, make_dataset


@pytest.mark.parametrize("length,stride", [(16, 4), (17, 4), (102, 4), (5, 2), (3, 4)])
def test_every_phase_gives_the_same_count_inside_the_patch(length, stride):
    counts = set()
    for phase in range(stride):
        idx = sample_grid(length, stride, phase)
        assert idx.min() >= phase and idx.max() < max(length, stride)
        counts.add(len(idx))
    assert len(counts) == 1


def test_subsample_picks_rows_and_columns_from_the_phase():
    p = np.arange(8 * 12 * 3).reshape(8, 12, 3)
    s = subsample(p, 4, (1, 2))
    assert s.shape == (2, 3, 3)
    assert (s[1, 2] == p[5, 10]).all()
    with pytest.raises(ValueError):
        sample_grid(8, 4, 4)


def test_config_round_trips_and_bad_ones_name_the_file():
    cfg = LiveEncoderConfig(region="eyes", patch_shape=(102, 320), stride=4, phase=2, vertex_count=10, latent_dim=2,
                            fit={"val": {"correlation": [0.99, 0.98]}})
    assert cfg.small_shape == (25, 80)
    back = LiveEncoderConfig.from_json(json.loads(json.dumps(cfg.to_json())), "x")
    assert back == cfg
    bad = {**cfg.to_json(), "stride": 0}
    with pytest.raises(FacerigError, match="where.json"):
        LiveEncoderConfig.from_json(bad, "where.json")
    with pytest.raises(FacerigError, match="format_version"):
        LiveEncoderConfig.from_json({**cfg.to_json(), "format_version": 99}, "where.json")
    with pytest.raises(FacerigError, match="not a JSON object"):
        LiveEncoderConfig.from_json([1], "where.json")


@pytest.fixture(scope="module")
def distilled(tmp_path_factory):
    """A pca head trained on the synthetic dataset, and its mouth distilled at stride 2."""
    from facerig.models.distill import distill_head
    from facerig.models.training import train_region

    root = tmp_path_factory.mktemp("distill")
    ds = make_dataset(root / "ds")
    head = root / "head"
    train_region(ds, "mouth", "pca", head, progress=False)
    reports = distill_head(ds, head, stride=2, steps=400, progress=False)
    return ds, head, reports


def test_the_student_follows_the_teacher_on_held_out_frames(distilled):
    ds, head, reports = distilled
    fit = reports["mouth"]
    assert fit["val_frames"] == 4 and fit["train_frames"] == 16
    assert fit["texels"] == [ROI[2] * ROI[3], (ROI[2] // 2) * (ROI[3] // 2)]
    # Axis 0 is the bar's opening, the one factor of the synthetic set: the student must track it.
    assert fit["val"]["correlation"][0] > 0.9
    assert fit["val"]["rmse_over_std"][0] < 0.5


def test_saved_encoder_reloads_and_gives_what_was_measured(distilled):
    from facerig.capture.dataset import load_region_frames
    from facerig.head import load_head
    from facerig.registry import Registry, load_region_models

    ds, head_dir, reports = distilled
    head = load_head(head_dir)
    enc, why = find_live_encoder(head, "mouth")
    assert enc is not None and why == "distilled"
    val = load_region_frames(ds, "mouth", "val")
    p = val["patches"].astype(np.float32) / 255.0
    teacher = load_region_models(head, Registry())["mouth"].encode_batch(p, val["vertices"])
    small = subsample(p, enc.stride, (enc.phase, enc.phase))
    z = enc.encode_batch(small, val["vertices"])
    rmse = np.sqrt(((z - teacher) ** 2).mean(0))
    np.testing.assert_allclose(rmse, reports["mouth"]["val"]["rmse"], atol=2e-4)
    np.testing.assert_allclose(enc.encode(small[0], val["vertices"][0]), z[0], atol=1e-5)
    with pytest.raises(ValueError, match="patch shape"):
        enc.encode_batch(p, val["vertices"])


def test_a_retrained_region_makes_its_live_encoder_stale(distilled, tmp_path):
    import shutil

    from facerig.head import load_head

    _, head_dir, _ = distilled
    copy = tmp_path / "head"
    shutil.copytree(head_dir, copy)
    cfg = json.loads((copy / "regions" / "mouth" / "config.json").read_text())
    cfg["facerig_version"] = "retrained"
    (copy / "regions" / "mouth" / "config.json").write_text(json.dumps(cfg))
    enc, why = find_live_encoder(load_head(copy), "mouth")
    assert enc is None and "stale" in why
    shutil.rmtree(live_encoder_dir(copy, "mouth"))
    enc, why = find_live_encoder(load_head(copy), "mouth")
    assert enc is None and "facerig distill" in why


def test_a_broken_live_encoder_folder_gives_one_clear_error(distilled, tmp_path):
    import shutil

    _, head_dir, _ = distilled
    folder = tmp_path / "enc"
    shutil.copytree(live_encoder_dir(head_dir, "mouth"), folder)
    (folder / "config.json").write_text("{not json")
    with pytest.raises(FacerigError, match="unreadable"):
        LiveEncoder.load(folder)
    shutil.copy(live_encoder_dir(head_dir, "mouth") / "config.json", folder / "config.json")
    (folder / "model.safetensors").write_bytes(b"\0" * 16)
    with pytest.raises(FacerigError, match="corrupt"):
        LiveEncoder.load(folder)


def test_live_sampling_is_the_full_unwrap_subsampled():
    """The live path samples exactly the texels facerig distill trains on: the full patch's every
    stride-th texel from the live phase."""
    from facerig.capture.camera import PinholeCamera
    from facerig.capture.live import RegionUnwrap, coarse_depth_buffer
    from facerig.capture.texture import UVMap, face_normals
    from facerig.geom.raster import rasterize
    from facerig.head import demo_head_path, load_head

    head = load_head(demo_head_path())
    tw, th = head.spec.texture.width, head.spec.texture.height
    tex_px = np.stack([head.uvs[:, 0] * tw, (1.0 - head.uvs[:, 1]) * th], 1).astype(np.float64)
    tri_id, bary = rasterize(tex_px[head.triangles], tw, th)
    uvmap = UVMap(tw, tri_id, bary)
    static = head.texture.astype(np.float64) / 255.0
    camera = PinholeCamera.from_fov(320, 320, 30.0)
    v = head.vertices.astype(np.float64) * np.array([1.0, -1.0, -1.0])  # OpenCV camera: y down, z forward
    v[:, 2] += 600.0
    normals = face_normals(v, head.triangles)
    zbuf = coarse_depth_buffer(v, head.triangles, camera, 2)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (320, 320, 3), dtype=np.uint8)
    for spec in head.regions:
        full = RegionUnwrap(uvmap, spec.roi, head.triangles, static).patch(frame, v, normals, camera, zbuf, 6.0)
        coarse = RegionUnwrap(uvmap, spec.roi, head.triangles, static, 4, 2).patch(frame, v, normals, camera, zbuf, 6.0)
        np.testing.assert_array_equal(coarse, subsample(full, 4, (2, 2)))
        x, y, w, h = spec.roi
        assert (coarse != subsample(static[y : y + h, x : x + w], 4, (2, 2))).mean() > 0.5  # the frame was sampled


def test_cli_distill_prints_and_writes(distilled, tmp_path, capsys):
    import shutil

    from facerig.cli.main import main

    ds, head_dir, _ = distilled
    copy = tmp_path / "head"
    shutil.copytree(head_dir, copy)
    shutil.rmtree(copy / "live")
    assert main(["distill", str(ds), "--head", str(copy), "--stride", "2", "--steps", "20", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "mouth: 96 of 384 texels" in out and (copy / "live" / "mouth" / "model.safetensors").is_file()
    assert main(["distill", str(ds), "--head", str(copy), "--region", "nose", "--quiet"]) == 1
    assert "--region nose" in capsys.readouterr().err
    assert main(["distill", str(ds), "--head", str(copy), "--stride", "40", "--quiet"]) == 1
    assert "larger than" in capsys.readouterr().err


def test_the_coarse_depth_buffer_sees_what_the_exact_one_sees():
    """The live path's painted z-buffer (stride 3, each triangle at its farthest corner's depth) against
    prepare's exact one, on the demo head turned so that the nose hides part of the far side: the region
    patches it gives are the exact buffer's on all but a sliver of texels (under 1%; 0.7% at 30 degrees)."""
    from facerig.capture.camera import PinholeCamera
    from facerig.capture.live import DEPTH_TOLERANCE_MM, RegionUnwrap, coarse_depth_buffer
    from facerig.capture.texture import UVMap, depth_buffer, face_normals
    from facerig.geom.raster import rasterize
    from facerig.head import demo_head_path, load_head
    from facerig.wire.pose import head_rotation

    head = load_head(demo_head_path())
    tw, th = head.spec.texture.width, head.spec.texture.height
    tex_px = np.stack([head.uvs[:, 0] * tw, (1.0 - head.uvs[:, 1]) * th], 1).astype(np.float64)
    uvmap = UVMap(tw, *rasterize(tex_px[head.triangles], tw, th))
    static = head.texture.astype(np.float64) / 255.0
    camera = PinholeCamera.from_fov(480, 480, 30.0)
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (480, 480, 3), dtype=np.uint8)
    for yaw in (0.0, 30.0):
        v = head.vertices.astype(np.float64) @ head_rotation(yaw, 5.0, 0.0).T
        v = v * np.array([1.0, -1.0, -1.0])  # OpenCV camera: y down, z forward
        v[:, 2] += 450.0
        normals = face_normals(v, head.triangles)
        exact = depth_buffer(v, head.triangles, camera)
        coarse = coarse_depth_buffer(v, head.triangles, camera, 3, expand=False)
        # In front of the nearest exact depth in its block only on the fill's edge pixels (a nearer
        # triangle's outline, about 1% of them); elsewhere at or behind it.
        blocks = exact.reshape(160, 3, 160, 3).min((1, 3))
        both = np.isfinite(blocks) & np.isfinite(coarse)
        assert both.sum() > 5000 and (coarse[both] < blocks[both] - 1e-6).mean() < 0.02
        for spec in head.regions:
            unwrap = RegionUnwrap(uvmap, spec.roi, head.triangles, static)
            want = unwrap.patch(frame, v, normals, camera, exact, DEPTH_TOLERANCE_MM)
            got = unwrap.patch(frame, v, normals, camera, coarse, 3 * DEPTH_TOLERANCE_MM, zbuf_stride=3)
            differ = (np.abs(want - got).max(-1) > 0).mean()
            assert differ < 0.01, (yaw, spec.name, differ)


def test_the_cli_default_steps_are_the_modules():
    from facerig.cli.distill import STEPS
    from facerig.models.distill import DEFAULT_STEPS

    assert STEPS == DEFAULT_STEPS
