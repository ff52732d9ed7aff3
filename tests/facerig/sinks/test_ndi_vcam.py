"""NDI out (--ndi) and the virtual camera (--vcam): the frame conversion, the one line at start where the
runtime is absent (the server serves on without it), failures mid-run counted while the server keeps
rendering (through stand-in modules), and the real libraries where they are installed: a real facerig
serve's NDI source read back by python -m facerig.tools.ndi_receive in another process (cyndilib; NDI's
unicast discovery on loopback), and a real v4l2loopback device where the machine has one."""

from __future__ import annotations

import glob
import json
import os
import subprocess
import sys
import types
import uuid

import numpy as np
import pytest
from PIL import Image

from facerig.errors import FacerigError
from facerig.head import load_head
from facerig.registry import Registry
from facerig.runtime.config import EndpointsConfig, ServeConfig
from facerig.runtime.server import Server
from facerig.sinks import ndi as ndi_sink
from facerig.sinks import vcam as vcam_sink
from facerig.sinks.base import Frame, SinkUnavailable, Topology
from serving import server_status, start_server, stop_server
from waiting import HANG_GUARD_S, wait_for

OFF = dict(osc="none", zmq_in="none", zmq_pull="none", zmq_out="none", web="none", vmc="none", midi="none")
TOPOLOGY = Topology(np.zeros((1, 3), np.int32), np.zeros((3, 2), np.float32))


def frame(w: int = 8, h: int = 6, seq: int = 0) -> Frame:
    pixels = np.random.default_rng(seq).integers(0, 256, (h, w, 3), dtype=np.uint8)
    return Frame(seq=seq, t=0.0, pixels=pixels, vertices=np.zeros((3, 3), np.float32), latents={},
                 control_seq=0, control_t=0.0)


def have(module: str) -> bool:
    try:
        __import__(module)
    except (ImportError, OSError):
        return False
    return True


# -- conversion and arguments ------------------------------------------------------------------------------
def test_rgb_to_rgbx_keeps_the_pixels_and_an_opaque_fourth_byte():
    f = frame(5, 3)
    out = ndi_sink.to_rgbx(f.pixels)
    assert out.shape == (3, 5, 4) and out.dtype == np.uint8
    assert np.array_equal(out[..., :3], f.pixels) and (out[..., 3] == 255).all()
    again = ndi_sink.to_rgbx(frame(5, 3, seq=1).pixels, out)
    assert again is out  # the buffer is reused: no allocation per frame
    assert np.array_equal(out[..., :3], frame(5, 3, seq=1).pixels) and (out[..., 3] == 255).all()
    assert ndi_sink.to_rgbx(frame(6, 3).pixels, out) is not out  # another size: a new buffer


def test_camera_frames_are_rgb_at_an_even_size():
    assert vcam_sink.even_size(513, 511) == (512, 510) and vcam_sink.even_size(64, 48) == (64, 48)
    f = frame(7, 5)
    out = vcam_sink.camera_frame(f.pixels, vcam_sink.even_size(7, 5))
    assert out.shape == (4, 6, 3) and out.flags["C_CONTIGUOUS"]
    assert np.array_equal(out, f.pixels[:4, :6])
    with pytest.raises(ValueError):
        vcam_sink.camera_frame(f.pixels, (8, 6))


@pytest.mark.parametrize("name", ["", "a(b)", "tab\there", "x" * 300])
def test_bad_ndi_names(name):
    with pytest.raises(FacerigError, match="--ndi"):
        ndi_sink.check_ndi_name(name)


def test_serve_flags_for_ndi_and_vcam():
    from facerig.cli.main import build_parser
    from facerig.cli.serve import serve_config

    parse = build_parser().parse_args
    cfg = serve_config(parse(["serve", "--ndi", "stage left", "--vcam"]))
    assert cfg.endpoints.ndi == "stage left" and cfg.endpoints.vcam == "auto"
    assert serve_config(parse(["serve", "--vcam", "/dev/video7"])).endpoints.vcam == "/dev/video7"
    assert serve_config(parse(["serve"])).endpoints.vcam == "none"
    with pytest.raises(FacerigError, match="--ndi"):
        serve_config(parse(["serve", "--ndi", "bad(name)"]))


# -- the runtime absent ------------------------------------------------------------------------------------
def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_ndi_without_cyndilib_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "cyndilib", None)  # import cyndilib -> ImportError
    sink = ndi_sink.NDISink("facerig", TOPOLOGY, options={"width": 8, "height": 6})
    with pytest.raises(SinkUnavailable) as exc:
        sink.start()
    text = _one_line(exc)
    assert "cyndilib" in text and "facerig[ndi]" in text and "stays off" in text


def test_vcam_without_pyvirtualcam_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyvirtualcam", None)
    sink = vcam_sink.VirtualCameraSink("auto", TOPOLOGY, options={"width": 8, "height": 6})
    with pytest.raises(SinkUnavailable) as exc:
        sink.start()
    text = _one_line(exc)
    assert "pyvirtualcam" in text and "facerig[vcam]" in text and "stays off" in text


@pytest.mark.skipif(not have("pyvirtualcam"), reason="pyvirtualcam is not installed (pip install 'facerig[vcam]')")
def test_vcam_without_a_loopback_device_is_one_line():
    """The real pyvirtualcam, asked for a device that is not there (on any machine)."""
    sink = vcam_sink.VirtualCameraSink("/dev/video-facerig-none", TOPOLOGY, options={"width": 8, "height": 6})
    with pytest.raises(SinkUnavailable) as exc:
        sink.start()
    text = _one_line(exc)
    assert "no virtual camera" in text and "modprobe v4l2loopback" in text


@pytest.mark.gl
def test_the_server_serves_on_without_either_runtime(synthetic_head, monkeypatch):
    monkeypatch.setitem(sys.modules, "cyndilib", None)
    monkeypatch.setitem(sys.modules, "pyvirtualcam", None)
    cfg = ServeConfig(endpoints=EndpointsConfig(**OFF, ndi="facerig", vcam="auto"), show="none", width=32, height=32)
    server = Server(cfg, load_head(synthetic_head), Registry())
    server.start()
    try:
        for _ in range(3):
            server.render_once()
        server._update_status()
        status = server.status()
    finally:
        server.close()
    assert set(status["outputs_off"]) == {"ndi", "vcam"}
    assert "cyndilib" in status["outputs_off"]["ndi"] and "pyvirtualcam" in status["outputs_off"]["vcam"]
    assert status["frames"] == 3 and "ndi" not in status["sinks"]


# -- failures mid-run, through stand-in libraries -------------------------------------------------------------
def fake_cyndilib(fail_after: int) -> types.ModuleType:
    """cyndilib's sending surface: write_video fails (raises, then returns False) after ``fail_after`` frames."""
    mod = types.ModuleType("cyndilib")
    mod.sent = []

    class VideoSendFrame:
        def set_resolution(self, w, h):
            self.size = (w, h)

        def set_frame_rate(self, rate):
            self.rate = rate

        def set_fourcc(self, fourcc):
            self.fourcc = fourcc

    class Sender:
        def __init__(self, name, clock_video=True):
            self.name, self.clock_video, self.source = name, clock_video, types.SimpleNamespace(name=f"HOST ({name})")
            self.calls = 0

        def set_video_frame(self, vf):
            self.vf = vf

        def open(self):
            pass

        def write_video(self, data):
            self.calls += 1
            if self.calls > fail_after:
                if self.calls % 2:
                    raise RuntimeError("NDI send failed")
                return False
            mod.sent.append(np.array(data))
            return True

        def get_num_connections(self, timeout):
            return 1

        def close(self):
            mod.closed = True

    mod.Sender, mod.VideoSendFrame = Sender, VideoSendFrame
    mod.FourCC = types.SimpleNamespace(RGBX="RGBX")
    return mod


def test_ndi_failures_mid_run_are_counted(monkeypatch):
    lib = fake_cyndilib(fail_after=2)
    monkeypatch.setitem(sys.modules, "cyndilib", lib)
    sink = ndi_sink.NDISink("facerig", TOPOLOGY, queue_size=16, options={"width": 8, "height": 6, "fps": 25})
    sink.start()
    try:
        assert sink._sender.clock_video is False and sink._sender.vf.fourcc == "RGBX"
        assert sink._sender.vf.size == (8, 6)
        for i in range(6):
            sink.put(frame(seq=i))
        assert wait_for(lambda: sink.sent + sink.send_dropped == 6)
        sink.put(frame(w=10, seq=9))  # a stray size is not sent
        assert wait_for(lambda: sink.wrong_size == 1)
    finally:
        sink.stop()
    assert sink.sent == 2 and sink.failed == 4 and sink.send_dropped == 5
    assert np.array_equal(lib.sent[0].reshape(6, 8, 4)[..., :3], frame(seq=0).pixels)  # RGBX, as converted
    assert sink.stats()["connections"] == 1 and lib.closed


def fake_pyvirtualcam(fail_on: set[int], opens_fail: int = 0) -> types.ModuleType:
    """pyvirtualcam's surface: send raises on the frame numbers in ``fail_on``; the first ``opens_fail``
    reopenings after a failure fail too."""
    mod = types.ModuleType("pyvirtualcam")
    mod.frames, mod.opened = [], 0
    state = {"n": 0, "reopen_failures": opens_fail}

    class Camera:
        def __init__(self, width, height, fps, fmt=None, device=None):
            if mod.opened and state["reopen_failures"] > 0:
                state["reopen_failures"] -= 1
                raise RuntimeError("Device /dev/video0 does not exist.")
            mod.opened += 1
            self.size, self.fps, self.fmt, self.device = (width, height), fps, fmt, device or "/dev/video0"

        def send(self, f):
            state["n"] += 1
            if state["n"] in fail_on:
                raise OSError("write: No such device")
            assert f.shape == (self.size[1], self.size[0], 3) and f.flags["C_CONTIGUOUS"]
            mod.frames.append(f.copy())

        def close(self):
            pass

    mod.Camera = Camera
    mod.PixelFormat = types.SimpleNamespace(RGB="RGB")
    return mod


def test_vcam_failures_mid_run_are_counted_and_the_camera_reopened(monkeypatch):
    lib = fake_pyvirtualcam(fail_on={3}, opens_fail=1)
    monkeypatch.setitem(sys.modules, "pyvirtualcam", lib)
    monkeypatch.setattr(vcam_sink, "REOPEN_EVERY_S", 0.0)
    sink = vcam_sink.VirtualCameraSink("auto", TOPOLOGY, queue_size=16, options={"width": 9, "height": 6, "fps": 30})
    sink.start()
    try:
        assert sink.size == (8, 6) and sink._camera.device == "/dev/video0"
        for i in range(8):
            sink.put(frame(w=9, seq=i))
            assert wait_for(lambda i=i: sink.sent + sink.send_dropped == i + 1)
    finally:
        sink.stop()
    # frame 3 failed (counted, the camera closed); the first reopening failed (that frame dropped); then on.
    assert sink.failed == 1 and sink.closed_frames == 1 and sink.reopened == 1
    assert sink.sent == 6 and len(lib.frames) == 6
    assert np.array_equal(lib.frames[0], frame(w=9, seq=0).pixels[:, :8])


# -- the real libraries -----------------------------------------------------------------------------------
@pytest.mark.gl
@pytest.mark.skipif(not have("cyndilib"), reason="cyndilib is not installed (pip install 'facerig[ndi]')")
def test_a_real_ndi_receiver_reads_a_served_source(synthetic_head, tmp_path):
    """facerig serve --ndi NAME, and a cyndilib receiver in another process finds it (NDI's unicast
    discovery on 127.0.0.1: no avahi needed) and decodes frames of the serve size showing the face."""
    name = f"facerig-test-{uuid.uuid4().hex[:8]}"
    proc, osc, _ = start_server(synthetic_head, "--ndi", name, "--size", "64x48", "--midi", "none", "--show", "none")
    try:
        assert wait_for(lambda: proc.poll() is not None or "ndi" in server_status_or_empty(osc).get("sinks", {}))
        assert proc.poll() is None, stop_server(proc)[1]
        png = tmp_path / "ndi.png"
        out = subprocess.run([sys.executable, "-m", "facerig.tools.ndi_receive", name, "--frames", "3", "--ips",
                              "127.0.0.1", "--seconds", str(HANG_GUARD_S / 2), "--out", str(png)],
                             capture_output=True, text=True, timeout=HANG_GUARD_S)
        got = json.loads(out.stdout.strip().splitlines()[-1])
        status = server_status(osc)
    finally:
        code, err = stop_server(proc)
    assert code == 0, err
    assert got.get("frames") == 3, (got, out.stderr[-2000:])
    assert got["size"] == [64, 48] and got["source"].endswith(f"({name})")
    assert Image.open(png).size == (64, 48)
    r, g, b = got["mean_rgb"]
    assert min(r, g, b) > 20 and r > b  # the synthetic head's warm skin, not black or a test pattern
    ndi = status["sinks"]["ndi"]
    assert ndi["sent"] > 0 and ndi["failed"] == 0 and ndi["source"] == name


def server_status_or_empty(osc: int) -> dict:
    try:
        return server_status(osc)
    except (AssertionError, OSError, FacerigError):
        return {}


LOOPBACK = [d for d in sorted(glob.glob("/dev/video*")) if os.access(d, os.W_OK)]


@pytest.mark.skipif(not have("pyvirtualcam"), reason="pyvirtualcam is not installed (pip install 'facerig[vcam]')")
@pytest.mark.skipif(not LOOPBACK, reason="no v4l2loopback device (sudo modprobe v4l2loopback devices=1); the "
                                         "absent path is tested above")
def test_a_real_virtual_camera_takes_frames():
    sink = vcam_sink.VirtualCameraSink("auto", TOPOLOGY, options={"width": 64, "height": 48, "fps": 30})
    try:
        sink.start()
    except SinkUnavailable as exc:  # a /dev/video* that is a real camera, not a loopback
        pytest.skip(f"no usable v4l2loopback device: {exc}")
    try:
        for i in range(5):
            sink.put(frame(64, 48, seq=i))
        assert wait_for(lambda: sink.sent + sink.send_dropped >= 5 or sink.dropped > 0)
    finally:
        sink.stop()
    assert sink.sent >= 1 and sink.failed == 0
