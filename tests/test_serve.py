"""End to end over real sockets: `facerig serve` in a subprocess, OSC over UDP on 127.0.0.1, a real EGL
context, and a real ZeroMQ subscriber (`facerig tap`'s code).  Checks the issue's "done when" items:
moving a region's latent changes the pixels inside that region and leaves the rest of the face alone;
--frames N exits 0; SIGTERM during a latent-grid build cancels the build and exits 0 without a traceback.
Every wait here is a hang guard (tests/waiting.py), never a speed claim (SPEC §8)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from facerig.geom.projection import look_at, perspective
from facerig.head import demo_head_path, load_head
from facerig.tools.send import send
from facerig.tools.tap import tap
from serving import start_server, stop_server
from waiting import HANG_GUARD_S

pytestmark = pytest.mark.gl


def frame_after(pub: str, osc: int, address: str, *args: str, frames: int = 12) -> np.ndarray:
    """Send one OSC message and return a frame rendered once smoothing has landed."""
    send(address, list(args), to=f"127.0.0.1:{osc}")
    import zmq

    from facerig.wire import stream

    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, b"frame")
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(pub)
    try:
        pixels = None
        hang_guard_deadline = time.monotonic() + HANG_GUARD_S
        got = 0
        while got < frames and time.monotonic() < hang_guard_deadline:
            if sock.poll(200):
                msg = stream.decode(sock.recv_multipart())
                pixels, got = msg.pixels.copy(), got + 1
        assert pixels is not None, "no frames arrived"
        return pixels
    finally:
        sock.close(0)


def region_screen_mask(head, name: str, size: tuple[int, int], dilate: int = 4, ring: bool = True) -> np.ndarray:
    """The bounding box on screen of the region's vertices (and their one-ring neighbours if ``ring``)."""
    idx = set(head.region_vertices[name].tolist())
    ring = set(idx) if ring else idx
    for tri in head.triangles if ring is not idx else ():
        if idx.intersection(tri.tolist()):
            ring.update(tri.tolist())
    cam = head.spec.camera
    w, h = size
    view = look_at(np.array(cam.position), np.array(cam.target), np.array(cam.up))
    proj = perspective(cam.fov_y_deg, w / h, cam.near, cam.far)
    pts = np.c_[head.vertices[sorted(ring)], np.ones(len(ring))] @ (proj @ view).T
    ndc = pts[:, :2] / pts[:, 3:4]
    px = (ndc[:, 0] + 1) / 2 * w
    py = (1 - ndc[:, 1]) / 2 * h
    mask = np.zeros((h, w), bool)
    x0, x1 = int(max(px.min() - dilate, 0)), int(min(px.max() + dilate + 1, w))
    y0, y1 = int(max(py.min() - dilate, 0)), int(min(py.max() + dilate + 1, h))
    mask[y0:y1, x0:x1] = True
    return mask


@pytest.fixture(scope="module")
def demo_server():
    head = demo_head_path()
    proc, osc, pub = start_server(head)
    try:
        # First frame: the server must be up and streaming.
        res = tap(pub, "frame", frames=1, timeout=HANG_GUARD_S)
        assert res.frames == 1
        yield load_head(head), osc, pub, proc
    finally:
        code, err = stop_server(proc)
        assert code == 0, err
        assert "Traceback" not in err


@pytest.mark.parametrize("region", ["eyes", "mouth"])
def test_latent_changes_its_region_and_leaves_the_other_alone(demo_server, region):
    """Inside the region the picture changes a lot; the other region (its vertices are held at their own
    decode, its texture is its own) does not change.  Between them the mesh blending may move the skin:
    that is the point of it (a dropping jaw moves the chin)."""
    head, osc, pub, proc = demo_server
    other = "mouth" if region == "eyes" else "eyes"
    frame_after(pub, osc, f"/facerig/{other}/xy", "0", "0")
    a = frame_after(pub, osc, f"/facerig/{region}/xy", "-3", "-3").astype(np.int16)
    b = frame_after(pub, osc, f"/facerig/{region}/xy", "3", "3").astype(np.int16)
    frame_after(pub, osc, f"/facerig/{region}/xy", "0", "0")
    diff = np.abs(a - b).max(-1)
    size = (a.shape[1], a.shape[0])
    mask = region_screen_mask(head, region, size)
    still = region_screen_mask(head, other, size, dilate=-3, ring=False)
    assert not (mask & still).any()
    face = (np.abs(a - a[0, 0]).sum(-1) > 0) | (np.abs(b - b[0, 0]).sum(-1) > 0)  # not background
    inside = diff[mask & face]
    outside = diff[still & face]
    assert inside.mean() > 8, f"{region}: the region barely changed (mean {inside.mean():.2f})"
    assert (inside > 30).sum() > 200, f"{region}: too few pixels changed visibly"
    assert outside.size > 1000
    assert (outside > 3).mean() < 0.01, f"{region}: {(outside > 3).sum()} pixels of the {other} changed"


def test_bad_osc_is_counted_and_the_server_keeps_serving(demo_server):
    head, osc, pub, proc = demo_server
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for payload in (b"garbage", b"/facerig/eyes/xy\x00\x00\x00\x00,ff\x00", b"\x00" * 3):
            s.sendto(payload, ("127.0.0.1", osc))
    send("/facerig/eyes/xy", ["nan", "1"], to=f"127.0.0.1:{osc}")  # a string where a float goes
    send("/facerig/nose/xy", ["1", "1"], to=f"127.0.0.1:{osc}")
    reply = send("/facerig/ping", [], to=f"127.0.0.1:{osc}", timeout=HANG_GUARD_S)
    assert reply is not None and reply[0] == "/facerig/pong"
    reply = send("/facerig/status", [], to=f"127.0.0.1:{osc}", timeout=HANG_GUARD_S)
    status = json.loads(reply[1][0])
    assert status["sources"]["osc"]["bad"] >= 5
    assert status["frames"] > 0
    assert proc.poll() is None


def test_frames_n_exits_zero(tmp_path):
    proc, _, _ = start_server(demo_head_path(), "--frames", "20")
    out, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert "rendered 20 frames" in err


def test_sigterm_during_a_grid_build_cancels_it_and_exits_cleanly(tmp_path):
    """SIGTERM while the first latent grid is still being built: exit 0, no traceback, and the build is
    cancelled (logged, nothing half-built cached) rather than finished first.  That close() does not wait
    for a build is checked without a clock in test_pipeline; here the waits are hang guards only."""
    cache = tmp_path / "cache"  # empty: the demo head's grids are built now
    config = tmp_path / "serve.toml"
    config.write_text("[decode]\ngrid_cells = 65  # 4,225 decodes per region: minutes, far past this test\n")
    proc, osc, pub = start_server(demo_head_path(), "--config", str(config),
                                  env={**os.environ, "FACERIG_CACHE": str(cache)})
    try:
        assert tap(pub, "frame", frames=2, timeout=HANG_GUARD_S).frames == 2
        reply = send("/facerig/status", [], to=f"127.0.0.1:{osc}", timeout=HANG_GUARD_S)
        assert reply is not None and reply[0] == "/facerig/status"
        decode = json.loads(reply[1][0])["decode"]
        assert "exact" in decode.values(), decode  # a region is still decoded exactly: its grid is building
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=HANG_GUARD_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"hang guard: facerig serve was still running {HANG_GUARD_S:.0f} s after SIGTERM")
    finally:
        code, err = stop_server(proc)
    assert code == 0, err
    assert "Traceback" not in err
    assert "latent grid build cancelled" in err, err
    assert not list(cache.glob("grids/*.safetensors"))  # nothing half-built was cached


def bad_option_config(tmp_path):
    """A serve config whose extra controller has an option that does not convert (issue 15)."""
    path = tmp_path / "bad_option.toml"
    path.write_text('[decode]\ncache = "none"\n\n'  # no grid build to cancel (its own log line)
                    '[[controllers]]\nplugin = "osc"\nendpoint = "127.0.0.1:0"\noptions = { max_packet = "big" }\n')
    return path


def test_bad_flags_are_one_line_errors(tmp_path):
    env = dict(os.environ)
    for args, needle in [
        (["serve", "--vmc", "127.0.0.1:39541", "--vmc-out", "localhost:39541"], "facerig's own VMC input"),
        (["serve", "--livelink-out", "nowhere"], "expected HOST:PORT"),
        (["serve", "--size", "big"], "expected WIDTHxHEIGHT"),
        (["serve", "--head", str(tmp_path)], "head.toml: no such file"),
        (["serve", "--frames", "-1"], "positive integer"),
        (["serve", "--config", str(tmp_path / "nope.toml")], "nope.toml: no such file"),
        (["serve", "--config", str(bad_option_config(tmp_path)), "--osc", "none", "--zmq-out", "none", "--zmq-in",
          "none", "--zmq-pull", "none", "--web", "none", "--vmc", "none", "--midi", "none", "--show", "none",
          "--frames", "1"], "[[controllers]] entry 1 (osc on 127.0.0.1:0): bad option"),
        (["send", "eyes", "1"], "/"),
        (["tap", "tcp://127.0.0.1:1", "--frames", "1", "--timeout", "0.3"], "no frame from"),
    ]:
        res = subprocess.run([sys.executable, "-m", "facerig", *args], capture_output=True, text=True,
                             env=env, timeout=60)
        assert res.returncode != 0, args
        lines = [line for line in res.stderr.splitlines() if line.strip()]
        assert len(lines) == 1, (args, res.stderr)
        assert needle in lines[0], (args, lines)
        assert "Traceback" not in res.stderr


def test_a_port_in_use_is_one_clear_line(demo_server):
    head, osc, pub, proc = demo_server
    res = subprocess.run(
        [sys.executable, "-m", "facerig", "serve", "--osc", f"127.0.0.1:{osc}", "--zmq-out", "none",
         "--zmq-in", "none", "--zmq-pull", "none", "--web", "none", "--frames", "1"],
        capture_output=True, text=True, timeout=60,
    )
    assert res.returncode != 0
    errors = [line for line in res.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and f"127.0.0.1:{osc}" in errors[0] and "--osc" in errors[0], res.stderr
    assert "Traceback" not in res.stderr


def test_a_stderr_nobody_reads_does_not_stop_the_render(tmp_path):
    """A status line every frame fills a never-read stderr pipe (shrunk to a page) within seconds; the render goes
    on (the log output drops lines and counts them, facerig.infra.logoutput) instead of blocking on it."""
    from serving import server_status

    config = tmp_path / "serve.toml"
    config.write_text("status_interval_s = 0.02\n")
    proc, osc, pub = start_server(demo_head_path(), "--config", str(config), "--size", "128x128", "--fps", "60")
    try:
        import fcntl

        fcntl.fcntl(proc.stderr.fileno(), getattr(fcntl, "F_SETPIPE_SZ", 1031), 4096)  # one page: full at once
        assert tap(pub, "frame", frames=1, timeout=HANG_GUARD_S).frames == 1
        deadline = time.monotonic() + HANG_GUARD_S
        first = server_status(osc)["frames"]
        # a line a frame: the pipe (~50 lines) and the log queue (256) are full long before 600 frames
        while time.monotonic() < deadline and server_status(osc)["frames"] < first + 600:
            time.sleep(0.5)
        assert server_status(osc)["frames"] >= first + 600
        assert tap(pub, "frame", frames=10, timeout=HANG_GUARD_S).frames == 10
    finally:
        code, err = stop_server(proc)
    assert code == 0 and "Traceback" not in err
    assert "log line(s) dropped: the log output (stderr) was not being read" in err


def _one_error_line(extra: list[str], env: dict[str, str] | None = None, cwd=None) -> str:
    res = subprocess.run(
        [sys.executable, "-m", "facerig", "serve", "--osc", "127.0.0.1:0", "--zmq-out", "none", "--zmq-in", "none",
         "--zmq-pull", "none", "--web", "none", "--vmc", "none", "--midi", "none", "--show", "none", "--frames", "1",
         *extra], capture_output=True, text=True, timeout=HANG_GUARD_S, env=env, cwd=cwd)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    errors = [line for line in res.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, res.stderr
    return errors[0]


def test_no_gl_device_is_one_clear_line_that_says_what_to_install(tmp_path):
    """EGL through glvnd with no vendor library to load: as on a machine without Mesa's EGL."""
    line = _one_error_line([], env={**os.environ, "__EGL_VENDOR_LIBRARY_DIRS": str(tmp_path / "none")})
    assert "no headless OpenGL via EGL" in line and "apt-get install" in line


@pytest.mark.parametrize("flag", ["--osc", "--zmq-out", "--web"])
def test_an_address_this_machine_does_not_have_is_one_clear_line(flag):
    """10.255.255.1 is not one of this machine's addresses (a lost interface, a config from another host)."""
    where = "tcp://10.255.255.1:5555" if flag == "--zmq-out" else "10.255.255.1:9000"
    line = _one_error_line([flag, where])
    assert "Cannot assign requested address" in line and flag in line, line
