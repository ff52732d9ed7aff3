"""VMC and Live Link out as sinks, in-process: what a receiver gets, and targets that refuse, do not resolve,
or are facerig's own VMC input (counted, or refused at start; never fatal while serving)."""

import socket

import numpy as np
import pytest
from avatar_bus import VMCReceiver, read_live_link

from facerig.errors import FacerigError
from facerig.sinks.avatar import LiveLinkOutSink, VMCOutSink, same_udp_endpoint
from facerig.sinks.base import Frame, Topology
from facerig.wire import arkit
from facerig.wire.arkit_map import default_mapping
from facerig.wire.pose import eye_rotations_from_look
from waiting import wait_for

TOPOLOGY = Topology(np.zeros((1, 3), np.int32), np.zeros((3, 2), np.float32))
MAPPING = default_mapping({"eyes": 2, "mouth": 2})


def frame(seq=0, latents=None, head=(0.0, 0.0, 0.0)):
    return Frame(seq, 100.0 + seq / 30, np.zeros((2, 2, 3), np.uint8), np.zeros((3, 3), np.float32),
                 latents or {"eyes": (0.0, -0.85), "mouth": (0.04, 0.79)}, seq, 0.0, head)


@pytest.fixture
def receiver():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(60)
    yield s
    s.close()


def test_vmc_out_sends_a_frame_a_receiver_reads_in_the_configured_spelling(receiver):
    port = receiver.getsockname()[1]
    sink = VMCOutSink(f"127.0.0.1:{port}", TOPOLOGY, options={"arkit_mapping": MAPPING, "arkit_spelling": "raw"})
    sink.start()
    try:
        sink.put(frame(head=(10.0, 0.0, 0.0)))
        rx = VMCReceiver()
        rx.feed(receiver.recv(65536))
        assert rx.frames == 1 and set(rx.applied) == set(arkit.names("raw"))
        want = MAPPING.to_coefficients(frame().latents)
        assert np.allclose([rx.applied[arkit.spell(i, "raw")] for i in range(52)], want, atol=1e-6)
        assert rx.applied["jawOpen"] == pytest.approx(0.7, abs=1e-6) and rx.applied["eyeBlink_L"] > 0.4
        assert wait_for(lambda: sink.stats()["datagrams"] == 1)
    finally:
        sink.stop()


def test_live_link_out_packets_carry_the_coefficients_and_the_head(receiver):
    port = receiver.getsockname()[1]
    sink = LiveLinkOutSink(f"localhost:{port}", TOPOLOGY, options={"fps": 30.0, "livelink_subject": "Face1"})
    sink.start()  # no mapping handed in: the default for the frame's regions
    try:
        sink.put(frame(seq=3, head=(-20.0, 5.0, 0.0)))
        p = read_live_link(receiver.recv(65536))
        assert p["version"] == 6 and p["subject"] == "Face1" and p["fps"] == (30, 1)
        assert np.allclose(p["values"][:52], MAPPING.to_coefficients(frame().latents), atol=1e-6)
        assert np.allclose(np.degrees(p["values"][52:55]), (-20.0, 5.0, 0.0), atol=1e-4)
        assert np.allclose(p["values"][55:61], 0.0)  # looking ahead: the eyes do not turn
        # Gaze towards the image's right (the subject's left): both eyes yaw +, as their eyeLook coefficients say.
        looking = frame(seq=4, latents={"eyes": (0.8, -0.85), "mouth": (0.04, 0.79)})
        sink.put(looking)
        p = read_live_link(receiver.recv(65536))
        c = MAPPING.to_coefficients(looking.latents)
        assert c[arkit.index("eyeLookOutLeft")] > 0.1 and c[arkit.index("eyeLookInRight")] > 0.1
        (ly, lp), (ry, rp) = eye_rotations_from_look(c)
        assert ly > 4.0 and ry > 4.0
        assert np.allclose(np.degrees(p["values"][55:61]), (ly, lp, 0.0, ry, rp, 0.0), atol=1e-4)
    finally:
        sink.stop()


def test_a_target_that_refuses_or_does_not_resolve_is_counted_and_sending_goes_on():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]  # nobody listens there once this closes
    refused = VMCOutSink(f"127.0.0.1:{closed}", TOPOLOGY)
    nowhere = LiveLinkOutSink("no-such-host.invalid:11111", TOPOLOGY)
    for sink in (refused, nowhere):
        sink.start()
    try:
        def pump(sink, key):
            sink.put(frame())
            return sink.stats()[key] >= 2

        assert wait_for(lambda: pump(refused, "refused"))  # ICMP port unreachable on the connected socket
        assert wait_for(lambda: pump(nowhere, "unresolved"))
        assert refused.stats()["dropped"] >= 2 and not nowhere.stats()["resolved"]
    finally:
        for sink in (refused, nowhere):
            sink.stop()


def test_vmc_out_to_facerigs_own_vmc_input_is_refused_at_start():
    assert same_udp_endpoint("localhost:39539", "127.0.0.1:39539")
    assert same_udp_endpoint("127.0.0.1:39539", "0.0.0.0:39539")  # a wildcard input hears loopback
    assert not same_udp_endpoint("127.0.0.1:39540", "127.0.0.1:39539")
    assert not same_udp_endpoint("192.0.2.1:39539", "0.0.0.0:39539")  # another machine's receiver
    sink = VMCOutSink("localhost:39539", TOPOLOGY, options={"vmc_in": "127.0.0.1:39539"})
    with pytest.raises(FacerigError, match="own VMC input"):
        sink.start()
    with pytest.raises(FacerigError, match="HOST:PORT"):
        VMCOutSink("39539", TOPOLOGY).start()
