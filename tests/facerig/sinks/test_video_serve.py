"""``facerig serve --video-out`` end to end (issue 13's done-when for live video): a real server in a
subprocess streams MPEG-TS over UDP to 127.0.0.1 while nobody listens (refusals counted, rendering goes
on); a receiver (PyAV) that joins mid-way decodes a picture within one second's worth of frames; ffprobe
(when Debian's ffmpeg is installed, else PyAV) reads the live stream; a file output decodes back frame for
frame; a host that does not resolve is one warning line and the server renders on.  Every wait is a hang
guard (tests/waiting.py), never a speed claim (SPEC §8): "within a second" is counted in frames."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import av
import pytest
import zmq

from facerig.wire import stream
from helpers import free_port
from serving import server_status, stop_server
from waiting import HANG_GUARD_S, wait_for

pytestmark = pytest.mark.gl

FPS = 30
W, H = 160, 120


def serve(head, *extra: str) -> tuple[subprocess.Popen, int, str]:
    osc, pub = free_port(), f"tcp://127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "facerig", "serve", "--head", str(head), "--osc", f"127.0.0.1:{osc}",
           "--zmq-out", pub, "--zmq-in", "none", "--zmq-pull", "none", "--midi", "none", "--show", "none", "--web", "none",
           "--vmc", "none",
           "--fps", str(FPS), "--size", f"{W}x{H}", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), osc, pub


def wait_for_frame(pub: str, seq: int) -> None:
    """Until the server has rendered frame ``seq`` (its ZeroMQ frames say so)."""
    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, stream.FRAME)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(pub)
    try:
        last = [-1]

        def seen() -> bool:
            # Stop draining once the frame is seen: at 30 fps a frame comes every 33 ms, so a loop that
            # waits for a 50 ms gap could drain for minutes (it did: 4-7 minutes per wait).
            while last[0] < seq and sock.poll(50):
                last[0] = stream.decode(sock.recv_multipart()).header["seq"]
            return last[0] >= seq

        assert wait_for(seen), f"the server did not reach frame {seq}"
    finally:
        sock.close(0)


@pytest.fixture(scope="module")
def live(synthetic_head):
    port = free_port()
    proc, osc, pub = serve(synthetic_head, "--video-out", f"udp://127.0.0.1:{port}")
    try:
        wait_for_frame(pub, 2 * FPS)  # two seconds in: the stream's first keyframes are long gone
        yield port, osc, pub, proc
    finally:
        rc, err = stop_server(proc)
        assert rc == 0 and "Traceback" not in err, err


def test_nobody_listening_is_counted_and_the_server_renders_on(live):
    port, osc, pub, proc = live
    st = server_status(osc)
    video = st["sinks"]["video"]
    assert video["refused"] > 0 and video["encoded"] > FPS and video["keyframes"] >= 2
    before = st["frames"]
    assert wait_for(lambda: server_status(osc)["frames"] > before + FPS // 2)  # still rendering
    assert proc.poll() is None


def test_a_receiver_joining_mid_stream_decodes_a_picture_within_a_second_of_frames(live):
    port, osc, pub, proc = live
    wait_for_frame(pub, server_status(osc)["frames"] + 7)  # somewhere in a GOP, not at a fresh start
    url = f"udp://127.0.0.1:{port}"
    with av.open(url, format="mpegts", timeout=HANG_GUARD_S, options={"timeout": str(int(HANG_GUARD_S * 1e6))}) as c:
        v = c.streams.video[0]
        assert v.codec_context.name == "h264"
        tb = v.time_base
        n, first, picture = 0, None, None
        for packet in c.demux(v):
            if not packet.size:
                continue
            n += 1
            first = first or packet
            frames = packet.decode()
            if frames:
                picture = frames[0]
                break
    assert picture is not None and (picture.width, picture.height) == (W, H)
    # Mid-stream (the stream had run for seconds before this receiver bound the port), and a picture at
    # most one second of frames after the first packet it read.
    assert float(first.pts * tb) > 1.0
    assert n <= FPS, f"first picture only {n} frames after joining"
    assert (picture.pts - first.pts) * tb <= 1.0


def test_ffprobe_or_pyav_reads_the_live_stream(live):
    port, osc, pub, proc = live
    url = f"udp://127.0.0.1:{port}"
    ffprobe = shutil.which("ffprobe")
    if ffprobe is not None:  # Debian's ffmpeg package
        res = subprocess.run([ffprobe, "-v", "error", "-rw_timeout", str(int(HANG_GUARD_S * 1e6)), "-show_streams",
                              "-of", "json", url], capture_output=True, text=True, timeout=HANG_GUARD_S * 2)
        assert res.returncode == 0, res.stderr
        streams = json.loads(res.stdout)["streams"]
        video = next(s for s in streams if s["codec_type"] == "video")
        assert (video["codec_name"], video["width"], video["height"]) == ("h264", W, H)
    else:  # PyAV bundles FFmpeg's libraries, not its programs: the same probe through them
        with av.open(url, format="mpegts", timeout=HANG_GUARD_S,
                     options={"timeout": str(int(HANG_GUARD_S * 1e6))}) as c:
            assert c.format.name == "mpegts"
            v = c.streams.video[0]
            assert (v.codec_context.name, v.codec_context.width, v.codec_context.height) == ("h264", W, H)
            assert v.codec_context.pix_fmt == "yuv420p"
    assert proc.poll() is None


def test_a_file_written_while_serving_decodes_back_frame_for_frame(synthetic_head, tmp_path):
    out = tmp_path / "live.mp4"
    proc, _, _ = serve(synthetic_head, "--frames", "45", "--video-out", str(out))
    rc, err = stop_server(proc, stop=False)
    assert rc == 0 and "Traceback" not in err, err
    with av.open(str(out)) as c:
        frames = list(c.decode(video=0))
    # Every frame the loop rendered reached the file (the first, rendered before the sinks start, is not
    # published), unless the sink's queue dropped one: the server says how many.
    dropped = sum(int(x) for x in _dropped(err))
    assert len(frames) + dropped == 45 and len(frames) >= 40
    assert (frames[0].width, frames[0].height) == (W, H)


def _dropped(err: str) -> list[str]:
    """The video sink's drop count from the server's last status line (``dropped ... video=N``)."""
    last = [line for line in err.splitlines() if "rendered" in line and "dropped" in line][-1]
    return [part.split("=")[1] for part in last.split() if part.startswith("video=")]


def test_a_host_that_does_not_resolve_is_one_line_and_the_server_renders_on(synthetic_head):
    proc, _, _ = serve(synthetic_head, "--frames", "20", "--video-out", "udp://no-such-host.invalid:1234")
    rc, err = stop_server(proc, stop=False)
    assert rc == 0 and "Traceback" not in err, err
    lines = [line for line in err.splitlines() if "resolve" in line]
    assert len(lines) == 1 and "cannot resolve 'no-such-host.invalid'" in lines[0], err  # one line, not one a frame
    assert "rendered 20 frames" in err
