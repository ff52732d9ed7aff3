"""The ZeroMQ frame and mesh stream on real loopback sockets: a late subscriber gets the topology at once
(the XPUB socket sees its subscription), `facerig tap --topic mesh --frames 1` saves an OBJ, and the
status counts subscriptions."""

from __future__ import annotations

import threading
import time

import numpy as np
import zmq

from facerig.sinks.base import Frame, Topology
from facerig.sinks.zmq_pub import ZMQPubSink
from facerig.tools.tap import tap
from facerig.wire import stream
from waiting import HANG_GUARD_S, wait_for

TRIS = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
UVS = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)


def frame(seq: int) -> Frame:
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32) + seq
    return Frame(seq, time.time(), np.zeros((4, 4, 3), np.uint8), verts, {"mouth": (0.0, 1.0)}, seq, time.time())


def start_sink(**options) -> ZMQPubSink:
    sink = ZMQPubSink("tcp://127.0.0.1:0", Topology(TRIS, UVS), options={"topology_every_s": 3600.0, **options})
    sink.start()
    return sink


def feed(sink: ZMQPubSink, stop: threading.Event) -> threading.Thread:
    def run() -> None:
        seq = 0
        while not stop.is_set():
            sink.put(frame(seq))
            seq += 1
            stop.wait(0.01)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_a_late_subscriber_gets_the_topology_before_its_first_mesh():
    sink = start_sink()  # the start-up topology went out to nobody; the periodic one is an hour away
    stop = threading.Event()
    feeder = feed(sink, stop)
    sub = zmq.Context.instance().socket(zmq.SUB)
    try:
        sub.setsockopt(zmq.SUBSCRIBE, stream.MESH)
        sub.setsockopt(zmq.SUBSCRIBE, stream.TOPOLOGY)
        sub.connect(sink.bound_endpoint)
        assert sub.poll(int(HANG_GUARD_S * 1000)), "nothing arrived"
        first = stream.decode(sub.recv_multipart())
        assert first.topic == stream.TOPOLOGY  # before any mesh, without waiting for the periodic one
        assert np.array_equal(first.triangles, TRIS) and np.array_equal(first.uvs, UVS)
        assert wait_for(lambda: sink.stats()["subscriptions"] == {"mesh": 1, "topology": 1})
    finally:
        sub.close(0)
        stop.set()
        feeder.join()
        sink.stop()


def test_a_mesh_only_subscriber_that_subscribes_mesh_first_still_gets_topology_first():
    """Subscriptions go out in the subscriber's own order; the server gives a mesh subscriber the topology
    topic itself, so the order cannot let a mesh in first."""
    sink = start_sink()
    stop = threading.Event()
    feeder = feed(sink, stop)
    subs = []
    try:
        for _ in range(5):
            sub = zmq.Context.instance().socket(zmq.SUB)
            subs.append(sub)
            sub.setsockopt(zmq.SUBSCRIBE, stream.MESH)
            sub.setsockopt(zmq.SUBSCRIBE, stream.TOPOLOGY)
            sub.connect(sink.bound_endpoint)
        for sub in subs:
            assert sub.poll(int(HANG_GUARD_S * 1000)), "nothing arrived"
            assert stream.decode(sub.recv_multipart()).topic == stream.TOPOLOGY
            topic = stream.TOPOLOGY  # each later subscriber's arrival re-sends the topology to everyone
            while topic == stream.TOPOLOGY and sub.poll(int(HANG_GUARD_S * 1000)):
                topic = stream.decode(sub.recv_multipart()).topic
            assert topic == stream.MESH
    finally:
        for sub in subs:
            sub.close(0)
        stop.set()
        feeder.join()
        sink.stop()


def test_unsubscribing_is_counted():
    sink = start_sink()
    stop = threading.Event()
    feeder = feed(sink, stop)
    sub = zmq.Context.instance().socket(zmq.SUB)
    try:
        sub.setsockopt(zmq.SUBSCRIBE, stream.FRAME)
        sub.connect(sink.bound_endpoint)
        assert wait_for(lambda: sink.stats()["subscriptions"] == {"frame": 1})
        sub.close(0)
        assert wait_for(lambda: sink.stats()["subscriptions"] == {})
        # and the status does not imply that no subscriber lost a frame: a PUB socket cannot see that
        assert sink.stats()["subscriber_drops"] == "not visible to a PUB socket"
    finally:
        stop.set()
        feeder.join()
        sink.stop()


def test_tap_saves_one_mesh_as_obj(tmp_path):
    sink = start_sink()
    stop = threading.Event()
    feeder = feed(sink, stop)
    try:
        res = tap(sink.bound_endpoint, "mesh", frames=1, out=tmp_path, timeout=HANG_GUARD_S)
    finally:
        stop.set()
        feeder.join()
        sink.stop()
    assert res.frames == 1 and len(res.saved) == 1 and res.saved[0].suffix == ".obj"
    text = res.saved[0].read_text()
    assert text.count("\nv ") + text.startswith("v ") == 4 and text.count("\nf ") == 2 and "vt " in text


# -- the jpeg topic: encoded only while a subscription matches it -----------------------------------------
def subscriber(sink: ZMQPubSink, *topics: bytes):
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for topic in topics:
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(sink.bound_endpoint)
    return sub


def test_no_jpeg_is_encoded_without_a_jpeg_subscriber_and_frame_subscribers_get_no_jpeg():
    sink = start_sink()
    stop = threading.Event()
    feeder = feed(sink, stop)
    sub = subscriber(sink, stream.FRAME, stream.MESH)
    try:
        assert wait_for(lambda: sink.stats()["subscriptions"].get("frame") == 1)
        skipped0 = sink.stats()["jpeg"]["skipped"]
        topics = set()
        while len(topics) < 2 or sink.stats()["jpeg"]["skipped"] < skipped0 + 10:
            assert sub.poll(int(HANG_GUARD_S * 1000)), "nothing arrived"
            topics.add(stream.decode(sub.recv_multipart()).topic)
        jpeg = sink.stats()["jpeg"]
        assert jpeg["encoded"] == 0 and jpeg["encode_ms_p50"] is None  # frames went out, none was encoded
        assert topics <= {stream.FRAME, stream.MESH, stream.TOPOLOGY}  # "frame" does not match "jpeg"
    finally:
        sub.close(0)
        stop.set()
        feeder.join()
        sink.stop()


def test_a_jpeg_subscriber_gets_jpeg_frames_with_the_frame_header_and_encoding_stops_when_it_leaves():
    sink = start_sink(jpeg_quality=90)
    stop = threading.Event()
    feeder = feed(sink, stop)
    sub = subscriber(sink, stream.JPEG)
    try:
        assert sub.poll(int(HANG_GUARD_S * 1000)), "no jpeg arrived"
        msg = stream.decode(sub.recv_multipart(), decode_jpeg=True)
        h = msg.header
        assert msg.topic == stream.JPEG and h["format"] == "jpeg"
        assert set(h) == {"v", "seq", "t", "width", "height", "format", "latents", "control_seq", "control_t", "head"}
        assert (h["width"], h["height"]) == (4, 4) and h["latents"] == {"mouth": [0.0, 1.0]}
        assert h["control_seq"] == h["seq"] and msg.pixels.shape == (4, 4, 3) and msg.pixels.max() < 8
        st = sink.stats()
        assert st["subscriptions"] == {"jpeg": 1} and st["jpeg"]["encoded"] >= 1
        assert st["jpeg"]["encode_ms_p50"] is not None
        sub.close(0)
        assert wait_for(lambda: sink.stats()["subscriptions"] == {})
        encoded, skipped = sink.stats()["jpeg"]["encoded"], sink.stats()["jpeg"]["skipped"]
        assert wait_for(lambda: sink.stats()["jpeg"]["skipped"] >= skipped + 10)
        assert sink.stats()["jpeg"]["encoded"] <= encoded + 1  # at most the frame in flight when it left
    finally:
        sub.close(0)
        stop.set()
        feeder.join()
        sink.stop()


def test_a_subscription_to_everything_matches_the_jpeg_topic_too():
    """ZeroMQ matches prefixes: a subscriber to "" receives jpeg messages, so they are encoded for it."""
    sink = start_sink()
    stop = threading.Event()
    feeder = feed(sink, stop)
    sub = subscriber(sink, b"")
    try:
        topics = set()
        while stream.JPEG not in topics:
            assert sub.poll(int(HANG_GUARD_S * 1000)), "nothing arrived"
            topics.add(stream.decode(sub.recv_multipart()).topic)
        assert sink.jpeg_wanted() and sink.stats()["jpeg"]["encoded"] >= 1
    finally:
        sub.close(0)
        stop.set()
        feeder.join()
        sink.stop()


def test_tap_saves_jpeg_frames_as_sent(tmp_path):
    sink = start_sink()
    stop = threading.Event()
    feeder = feed(sink, stop)
    try:
        res = tap(sink.bound_endpoint, "jpeg", frames=3, out=tmp_path, timeout=HANG_GUARD_S)
    finally:
        stop.set()
        feeder.join()
        sink.stop()
    assert res.frames == 3 and [p.suffix for p in res.saved] == [".jpg"] * 3
    assert res.payload_bytes == sum(p.stat().st_size for p in res.saved) and "KB per frame" in res.summary()
    assert all(p.read_bytes()[:2] == b"\xff\xd8" for p in res.saved)
