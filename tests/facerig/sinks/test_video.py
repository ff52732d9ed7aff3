"""Live video out (the ``video`` sink): files PyAV decodes back, keyframes at least once a second of frame
time each with the stream headers, timestamps from the frames' own times, and MPEG-TS over real UDP
sockets on 127.0.0.1: a refusing target is counted while the stream goes on, a receiver that binds later
joins it mid-way and shows a picture within a second's worth of frames, a host that does not resolve is
one warning line and counted.  The end-to-end checks through ``facerig serve`` are in test_video_serve.py."""

from __future__ import annotations

import logging
import time

import av
import numpy as np
import pytest

from facerig.errors import FacerigError
from facerig.sinks.base import Frame, Topology
from facerig.sinks.video import DEFAULT_PKT_SIZE, UDPTarget, VideoSink, parse_target
from helpers import free_port
from waiting import HANG_GUARD_S, wait_for

TOPOLOGY = Topology(np.zeros((1, 3), np.int32), np.zeros((3, 2), np.float32))
SPS = b"\x00\x00\x01\x67"  # an H.264 sequence parameter set NAL unit (type 7), as x264 writes it


def picture(i: int, w: int = 96, h: int = 64) -> np.ndarray:
    px = np.zeros((h, w, 3), np.uint8)
    px[..., 1] = 40 + (i * 7) % 150
    px[h // 4 : h // 2, (2 * i) % (w - 16) : (2 * i) % (w - 16) + 16] = (250, 250, 250)
    return px


def frame(i: int, t: float, w: int = 96, h: int = 64) -> Frame:
    return Frame(i, t, picture(i, w, h), np.zeros((3, 3), np.float32), {"eyes": (0.0, 0.0)}, i, t)


def start(endpoint: str, queue_size: int = 512, **options) -> VideoSink:
    sink = VideoSink(endpoint, TOPOLOGY, queue_size=queue_size, options={"fps": 30.0, **options})
    sink.start()
    return sink


def feed_all(sink: VideoSink, n: int, step_s: float, w: int = 96, h: int = 64, t0: float = 1000.0) -> None:
    """Queue n frames whose own times are step_s apart, and wait until the sink's thread has sent them."""
    for i in range(n):
        sink.put(frame(i, t0 + i * step_s, w, h))
    assert wait_for(lambda: sink.stats()["encoded"] + sink.stats()["dropped"] >= n)
    assert sink.stats()["dropped"] == 0


@pytest.mark.parametrize("suffix, codec_format", [(".ts", "mpegts"), (".mp4", "mov,mp4"), (".mkv", "matroska")])
def test_a_file_is_decoded_back_frame_for_frame(tmp_path, suffix, codec_format):
    path = tmp_path / f"live{suffix}"
    sink = start(str(path))
    feed_all(sink, 40, 1 / 30)
    sink.stop(timeout=HANG_GUARD_S)
    with av.open(str(path)) as c:
        assert codec_format.split(",")[0] in c.format.name
        stream = c.streams.video[0]
        assert stream.codec_context.name == "h264"
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(stream)]
    assert len(decoded) == 40 and decoded[0].shape == (64, 96, 3)
    for i in (0, 17, 39):  # the picture survived: the moving block is where it was drawn
        assert np.abs(decoded[i].astype(int) - picture(i)).mean() < 6


def packets(path) -> list[av.Packet]:
    with av.open(str(path)) as c:
        return [p for p in c.demux(video=0) if p.size]


@pytest.mark.parametrize("step_s, most", [(0.1, 10), (1 / 100, 30)])
def test_a_keyframe_comes_at_least_once_a_second_of_frame_time_and_carries_the_headers(
        tmp_path, step_s, most):
    """At 10 fps under a nominal 30 a second is 10 frames (the sink forces a keyframe by frame time); at
    100 fps x264's keyint of 30 frames comes first.  Every keyframe carries the SPS (repeat-headers), so
    a decoder that joins at any keyframe can start there."""
    path = tmp_path / "keys.ts"
    sink = start(str(path))
    feed_all(sink, 75, step_s)
    stats = sink.stats()
    sink.stop(timeout=HANG_GUARD_S)
    pk = packets(path)
    assert len(pk) == 75
    keys = [i for i, p in enumerate(pk) if p.is_keyframe]
    assert keys[0] == 0 and max(np.diff(keys)) <= most and stats["keyframes"] == len(keys)
    assert all(SPS in bytes(pk[i]) for i in keys)


def test_timestamps_are_the_frames_own_times_so_a_gap_stays_a_gap(tmp_path):
    path = tmp_path / "gap.mkv"
    sink = start(str(path))
    times = [1000.0 + i / 30 for i in range(10)] + [1002.0 + i / 30 for i in range(10)]  # 1.7 s with no frame
    for i, t in enumerate(times):
        sink.put(frame(i, t))
    assert wait_for(lambda: sink.stats()["encoded"] == 20)
    sink.stop(timeout=HANG_GUARD_S)
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        pts = sorted(float(p.pts * s.time_base) for p in c.demux(s) if p.size)
    np.testing.assert_allclose(np.array(pts) - pts[0], np.array(times) - times[0], atol=0.02)


def test_an_odd_size_is_encoded_at_the_even_size_below(tmp_path):
    path = tmp_path / "odd.mp4"
    sink = start(str(path))
    feed_all(sink, 3, 1 / 30, w=101, h=75)
    sink.stop(timeout=HANG_GUARD_S)
    with av.open(str(path)) as c:
        f = next(c.decode(video=0))
    assert (f.width, f.height) == (100, 74)


@pytest.mark.parametrize("value, message", [
    ("out.avi", "must end in .ts, .mp4 or .mkv"),
    ("rtmp://127.0.0.1/live", "only udp://HOST:PORT"),
    ("udp://127.0.0.1", "expected udp://HOST:PORT"),
    ("udp://127.0.0.1:99999", "expected udp://HOST:PORT"),
    ("udp://127.0.0.1:1234?fifo_size=9", "unknown option 'fifo_size'"),
    ("udp://127.0.0.1:1234?pkt_size=1400", "multiple of 188"),
    ("udp://127.0.0.1:1234?ttl=x", "ttl must be an integer"),
])
def test_bad_targets_are_one_clear_error(value, message):
    with pytest.raises(FacerigError, match=message):
        parse_target(value)


def test_udp_targets_parse_with_their_options():
    assert parse_target("udp://127.0.0.1:1234") == UDPTarget("127.0.0.1", 1234, DEFAULT_PKT_SIZE, None, True)
    assert parse_target("udp://[::1]:5000?pkt_size=188&ttl=4&connect=0") == UDPTarget("::1", 5000, 188, 4, False)


def test_a_file_in_a_missing_folder_is_refused_at_start(tmp_path):
    with pytest.raises(FacerigError, match="does not exist"):
        start(str(tmp_path / "nope" / "live.ts"))


# -- MPEG-TS over UDP, real sockets on 127.0.0.1 ------------------------------------------------------------
class Feeder:
    """Frames at 30 fps of frame time, queued as fast as the sink takes them (the test waits on events)."""

    def __init__(self, sink: VideoSink) -> None:
        self.sink, self.i = sink, 0

    def step(self) -> None:
        if self.sink.stats()["encoded"] + self.sink.stats()["dropped"] >= self.i:  # the last one is through
            self.sink.put(frame(self.i, 1000.0 + self.i / 30))
            self.i += 1


def first_picture(url: str, feeder: Feeder) -> tuple[int, av.Packet, av.VideoFrame]:
    """Join the stream at ``url`` with PyAV: (packets read up to and including the first picture's, the
    first packet read, the picture).  Frames keep coming meanwhile from a thread of the test."""
    import threading

    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            feeder.step()
            time.sleep(0.002)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        with av.open(url, format="mpegts", timeout=HANG_GUARD_S, options={"timeout": str(int(HANG_GUARD_S * 1e6))}) as c:
            n, first = 0, None
            for packet in c.demux(video=0):
                if not packet.size:
                    continue
                n += 1
                first = first or packet
                pictures = packet.decode()
                if pictures:
                    return n, first, pictures[0]
    finally:
        stop.set()
        t.join()
    raise AssertionError("the stream ended without a picture")


def test_a_refusing_target_is_counted_and_a_receiver_that_binds_later_joins_mid_stream():
    port = free_port()
    sink = start(f"udp://127.0.0.1:{port}", queue_size=2)
    feeder = Feeder(sink)
    try:
        assert wait_for(lambda: sink.stats()["refused"] >= 3, action=feeder.step)  # nobody listens yet
        before = sink.stats()
        assert before["encoded"] >= 3 and before["refused_frames"] >= 3 and before["dropped"] >= 3
        n, first, pic = first_picture(f"udp://127.0.0.1:{port}", feeder)
        # Mid-stream: the stream ran (refused) for a while, and went on; the joiner's first packet is not the
        # stream's first, and a picture came within one second's worth of frames (keyint = fps = 30).
        assert first.pts > 0 and n <= 30 and (pic.width, pic.height) == (96, 64)
        assert sink.stats()["datagrams"] > before["datagrams"]
    finally:
        sink.stop(timeout=HANG_GUARD_S)


def test_a_host_that_does_not_resolve_is_one_warning_line_and_counted(caplog):
    with caplog.at_level(logging.WARNING, logger="facerig.sinks.video"):
        sink = start("udp://no-such-host.invalid:1234", queue_size=2)
    try:
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 1 and "cannot resolve 'no-such-host.invalid'" in lines[0]
        feeder = Feeder(sink)
        assert wait_for(lambda: sink.stats()["unresolved_frames"] >= 5, action=feeder.step)
        st = sink.stats()
        assert st["encoded"] == 0 and st["resolved"] is False and st["dropped"] >= 5  # nothing encoded for nobody
    finally:
        sink.stop(timeout=HANG_GUARD_S)


@pytest.mark.parametrize("key, value, message", [
    ("video_preset", "warp", "sinks.video_preset: must be one of ultrafast"),
    ("video_crf", 60, "sinks.video_crf: must be between 0 and 51"),
    ("video_keyint_s", 0.0, "sinks.video_keyint_s: must be in"),
    ("jpeg_quality", 0, "sinks.jpeg_quality: must be between 1 and 95"),
])
def test_bad_encoder_settings_in_the_serve_config_name_the_key(key, value, message):
    from facerig.config import ConfigError, from_table
    from facerig.runtime.config import ServeConfig

    with pytest.raises(ConfigError, match=f"serve.toml: {message}"):
        from_table(ServeConfig, {"sinks": {key: value}}, "serve.toml")
    cfg = from_table(ServeConfig, {"endpoints": {"video_out": "udp://127.0.0.1:1234"}}, "serve.toml")
    assert cfg.endpoints.video_out == "udp://127.0.0.1:1234"
