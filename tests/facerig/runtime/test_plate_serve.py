"""--plate through the runtime: facerig serve's frames and facerig render's PNGs over a plate, the head's own
plate (head.toml ``plate``), and a plate that cannot be had as one line before anything slow loads."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from facerig.cli.main import main
from facerig.config import dump_toml, read_toml
from facerig.errors import ConfigError
from facerig.head import load_head
from facerig.registry import Registry
from facerig.render.plate import fit_plate
from facerig.runtime.config import EndpointsConfig, RenderOptions, ServeConfig
from facerig.runtime.offline import OfflineOptions, render
from facerig.runtime.server import Server

pytestmark = pytest.mark.gl

OFF = EndpointsConfig(osc="none", zmq_in="none", zmq_pull="none", zmq_out="none", web="none", vmc="none",
                      midi="none")


def write_plate(path, width=120, height=80):
    yy, xx = np.mgrid[0:height, 0:width]
    img = np.stack([xx * 255 // width, yy * 255 // height, np.full_like(xx, 60)], -1).astype(np.uint8)
    Image.fromarray(img).save(path)
    return img


def corners(img: np.ndarray) -> np.ndarray:
    return np.concatenate([img[:4, :4], img[:4, -4:], img[-4:, :4], img[-4:, -4:]]).reshape(-1, 3)


def test_serve_renders_over_the_plate(synthetic_head, tmp_path):
    plate = write_plate(tmp_path / "plate.png")
    cfg = ServeConfig(endpoints=OFF, show="none", width=96, height=64, plate=str(tmp_path / "plate.png"))
    server = Server(cfg, load_head(synthetic_head), Registry())
    server.start()
    try:
        frame = server.render_once()
        server._update_status()
        status = server.status()
    finally:
        server.close()
    fitted = fit_plate(plate, 96, 64)
    assert np.array_equal(corners(frame.pixels), corners(fitted))  # the corners are the plate's, exactly
    assert status["plate"]["file"] == str(tmp_path / "plate.png")
    assert status["plate"]["size"] == [120, 80] and status["plate"]["feathered"]
    assert status["plate"]["shading"] == "auto"
    assert server.renderer is None  # closed
    json.dumps(status)  # the status stays JSON


def test_without_a_plate_the_background_is_the_configured_colour(synthetic_head):
    cfg = ServeConfig(endpoints=OFF, show="none", width=64, height=64, render=RenderOptions(background=(1.0, 0, 0)))
    server = Server(cfg, load_head(synthetic_head), Registry())
    server.start()
    try:
        frame = server.render_once()
        assert server.renderer.shading == "lambert"  # auto: lit without a plate
    finally:
        server.close()
    assert (corners(frame.pixels) == [255, 0, 0]).all()


def test_a_missing_plate_is_one_line_before_the_models_load(synthetic_head, tmp_path, monkeypatch):
    import facerig.runtime.server as server_module

    def never(*a, **k):
        raise AssertionError("the region models were loaded before the plate was checked")

    monkeypatch.setattr(server_module, "load_region_models", never)
    cfg = ServeConfig(endpoints=OFF, show="none", plate=str(tmp_path / "missing.png"))
    with pytest.raises(ConfigError, match=r"--plate .*missing\.png: no such file"):
        Server(cfg, load_head(synthetic_head), Registry())


def test_plate_head_needs_a_head_with_a_plate(synthetic_head):
    with pytest.raises(ConfigError, match="has no plate"):
        Server(ServeConfig(endpoints=OFF, show="none", plate="head"), load_head(synthetic_head), Registry())


def test_the_heads_own_plate(synthetic_head, tmp_path):
    head_dir = tmp_path / "head"
    shutil.copytree(synthetic_head, head_dir)
    plate = write_plate(head_dir / "backdrop.png", 64, 64)
    table = read_toml(head_dir / "head.toml")
    table["plate"] = "backdrop.png"
    (head_dir / "head.toml").write_text(dump_toml(table))
    head = load_head(head_dir)
    assert head.plate_path == head_dir / "backdrop.png"
    server = Server(ServeConfig(endpoints=OFF, show="none", width=64, height=64, plate="head"), head, Registry())
    server.start()
    try:
        frame = server.render_once()
        assert server.renderer.shading == "relative"  # auto: the texture's own light over its plate
    finally:
        server.close()
    assert np.array_equal(corners(frame.pixels), corners(plate))
    (head_dir / "backdrop.png").unlink()
    with pytest.raises(ConfigError, match=r"plate: file .*backdrop\.png does not exist"):
        load_head(head_dir)


def test_cli_serve_with_an_unreadable_plate(synthetic_head, tmp_path, capsys):
    bad = tmp_path / "plate.png"
    bad.write_text("not a PNG")
    args = ["serve", "--head", str(synthetic_head), "--frames", "1", "--show", "none", "--plate", str(bad)]
    for flag in ("--osc", "--zmq-in", "--zmq-pull", "--zmq-out", "--web", "--vmc", "--midi"):
        args += [flag, "none"]
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("facerig serve: error: --plate ") and "not a readable image" in err[-1]


def test_render_png_frames_over_a_plate(synthetic_head, tmp_path):
    plate = write_plate(tmp_path / "plate.png", 64, 48)
    track = tmp_path / "t.jsonl"
    track.write_text("".join(json.dumps({"eyes": [i * 0.5, 0.0], "mouth": [0.0, i * 0.5]}) + "\n" for i in range(3)))
    result = render(track, str(tmp_path / "frames") + "/", synthetic_head,
                    OfflineOptions(size=(64, 48), decode="exact", plate=str(tmp_path / "plate.png")))
    assert result.frames == 3
    for path in result.files:
        img = np.asarray(Image.open(path).convert("RGB"))
        assert np.array_equal(corners(img), corners(plate))


def test_cli_render_refuses_a_missing_plate(synthetic_head, tmp_path, capsys):
    track = tmp_path / "t.jsonl"
    track.write_text(json.dumps({"eyes": [0, 0]}) + "\n")
    code = main(["render", "--head", str(synthetic_head), "--track", str(track), "--out", str(tmp_path / "o") + "/",
                 "--plate", str(tmp_path / "nope.png"), "--no-progress"])
    assert code == 1
    assert "--plate" in capsys.readouterr().err and not (tmp_path / "o").exists()
