"""The avatar bus end to end (issue 12 items 3-5, issue 13 item 4): a real ``facerig serve`` of the demo
head with VMC in, Live Link Face in, VMC out and Live Link out on loopback ports.

- A VMC packet sequence as reference senders emit it (root and bones, every blend value, Apply, OK, T;
  bundled and unbundled; wrong types; half a frame) and Live Link Face packets (good, wrong length,
  wrong version, header-only) move the face: the latents in the ZeroMQ frame header follow the head's
  ARKit mapping, bad input is counted in /facerig/status, and the face holds where it should.
- A VMC receiver and a Live Link Face decoder written in the tests from the protocols' descriptions
  (tests/avatar_bus.py) read what facerig sends and recover the coefficients it was sent.
- ``/facerig/head/ypr`` and the VMC head bone turn the head (the header's ``head``).

Every wait is a hang guard (tests/waiting.py), never a speed claim.
"""

from __future__ import annotations

import socket

import numpy as np
import pytest
import zmq
from avatar_bus import VMCReceiver, read_live_link, unity_euler

from facerig.head import demo_head_path
from facerig.tools.send import send
from facerig.wire import arkit, livelink, osc, stream
from facerig.wire.arkit_map import default_mapping
from helpers import free_port
from serving import server_status, start_server, stop_server
from waiting import HANG_GUARD_S, wait_for

pytestmark = pytest.mark.gl

# The bus is about the protocols, so it serves a copy of the demo head without its fitted mapping file
# (python -m facerig.demo.mapping): the default mapping applies, whose inverse is exact for what it maps.
MAPPING = default_mapping({"eyes": 2, "mouth": 2})


class Bus:
    """The server's ports and a frame subscriber that reads the newest frame header."""

    def __init__(self, head) -> None:
        self.vmc, self.livelink = free_port(), free_port()
        self.vmc_rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vmc_rx.bind(("127.0.0.1", 0))
        self.ll_rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ll_rx.bind(("127.0.0.1", 0))
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.proc, self.osc, self.pub = start_server(
            head, "--vmc", f"127.0.0.1:{self.vmc}", "--livelink", f"127.0.0.1:{self.livelink}",
            "--vmc-out", f"127.0.0.1:{self.vmc_rx.getsockname()[1]}",
            "--livelink-out", f"127.0.0.1:{self.ll_rx.getsockname()[1]}",
            "--midi", "none", "--show", "none", "--size", "128x128")
        self.sub = zmq.Context.instance().socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, stream.FRAME)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.connect(self.pub)
        self.header: dict | None = None

    def newest(self) -> dict | None:
        while self.sub.poll(20):
            self.header = stream.decode(self.sub.recv_multipart()).header
        return self.header

    def shows(self, latents: dict[str, np.ndarray], head=None, atol: float = 2e-3) -> bool:
        h = self.newest()
        if h is None:
            return False
        ok = all(np.allclose(h["latents"][r], z, atol=atol) for r, z in latents.items())
        return ok and (head is None or np.allclose(h["head"], head, atol=0.05))

    def send_vmc(self, *packets: bytes) -> None:
        for p in packets:
            self.tx.sendto(p, ("127.0.0.1", self.vmc))

    def status(self) -> dict:
        return server_status(self.osc)

    def close(self) -> tuple[int, str]:
        self.sub.close(0)
        for s in (self.vmc_rx, self.ll_rx, self.tx):
            s.close()
        return stop_server(self.proc)


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    import shutil

    from facerig.wire.arkit_map import FILE_NAME

    head = tmp_path_factory.mktemp("head") / "demo"
    shutil.copytree(demo_head_path(), head, ignore=shutil.ignore_patterns(FILE_NAME))
    b = Bus(head)
    try:
        assert wait_for(lambda: b.newest() is not None), "no frame arrived"
        assert b.status()["arkit_mapping"] == "default"
        yield b
    finally:
        code, err = b.close()
        assert code == 0, err
        assert "Traceback" not in err


def m(address, *args):
    return osc.encode_message(address, list(args))


def coefficients(**values) -> np.ndarray:
    c = np.zeros(arkit.COUNT)
    for name, v in values.items():
        c[arkit.index(name)] = v
    return c


def test_half_a_vmc_frame_waits_for_apply_then_the_face_moves(bus):
    start = bus.newest()["latents"]
    bus.send_vmc(m("/VMC/Ext/Blend/Val", "jawOpen", 1.0), m("/VMC/Ext/Blend/Val", "EyeBlinkLeft", 1.0),
                 m("/VMC/Ext/Blend/Val", "eyeBlink_R", 1.0))  # unbundled, three spellings, no Apply yet
    assert wait_for(lambda: bus.status()["sources"]["vmc"].get("pending") == 3)
    rendered = bus.status()["frames"]
    assert wait_for(lambda: bus.newest()["seq"] > rendered)  # a frame rendered since they arrived
    assert bus.newest()["latents"] == start  # half a frame moves nothing
    bus.send_vmc(m("/VMC/Ext/Blend/Apply"))
    want = MAPPING.to_latents(coefficients(jawOpen=1.0, eyeBlinkLeft=1.0, eyeBlinkRight=1.0))
    assert wait_for(lambda: bus.shows(want)), bus.header


def test_a_reference_senders_bundled_frame_with_bad_messages_moves_face_and_head(bus):
    values = np.random.default_rng(7).uniform(0, 0.6, arkit.COUNT).astype(np.float32)
    frame = [m("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
             m("/VMC/Ext/Bone/Pos", "Hips", 0.0, 0.9, 0.0, 0.0, 0.0, 0.0, 1.0),
             m("/VMC/Ext/Bone/Pos", "Head", 0.0, 0.1, 0.0, *unity_euler(-10.0, -25.0, 5.0)),
             *[m("/VMC/Ext/Blend/Val", name, float(v)) for name, v in zip(arkit.NAMES, values, strict=True)],
             m("/VMC/Ext/Blend/Val", "mouthPucker", 1),  # an int: a wrong type, dropped
             m("/VMC/Ext/Blend/Val", 5.0, 1.0),  # a number for a name: dropped
             m("/VMC/Ext/Blend/Apply"), m("/VMC/Ext/OK", 1), m("/VMC/Ext/T", 3.5),
             m("/VMC/Ext/Unknown/Thing", "x")]
    bus.send_vmc(osc.encode_bundle(frame))
    assert wait_for(lambda: bus.shows(MAPPING.to_latents(values), head=(25.0, 10.0, 5.0))), bus.header
    vmc = bus.status()["sources"]["vmc"]
    assert vmc["bad_by_reason"] == {"wrong_type": 2}
    assert (vmc["sender_ok"], vmc["sender_time"], vmc["root"], vmc["ignored"]) == (1, 3.5, 1, 1)


def test_live_link_packets_move_the_face_and_bad_ones_are_counted(bus):
    v = np.zeros(61, np.float32)
    v[:52] = coefficients(jawOpen=0.6, mouthSmileLeft=0.5, mouthSmileRight=0.5, eyeBlinkLeft=0.3, eyeBlinkRight=0.3)
    v[52:55] = np.radians([-20.0, 12.0, -8.0])
    good = livelink.encode(v, subject="iPhone")
    for data in (good[:-3], b"\x05\0\0\0" + good[4:], livelink.encode(None, subject="iPhone"), good):
        bus.tx.sendto(data, ("127.0.0.1", bus.livelink))
    assert wait_for(lambda: bus.shows(MAPPING.to_latents(v[:52]), head=(-20.0, 12.0, -8.0))), bus.header
    ll = bus.status()["sources"]["livelink"]
    assert ll["bad_by_reason"] == {"wrong_length": 1, "wrong_version": 1}
    assert (ll["no_face"], ll["frames"], ll["subject"]) == (1, 1, "iPhone")
    bus.tx.sendto(livelink.encode(None, subject="iPhone"), ("127.0.0.1", bus.livelink))  # no face: it holds
    assert wait_for(lambda: bus.status()["sources"]["livelink"]["no_face"] == 2)
    assert bus.shows(MAPPING.to_latents(v[:52]), head=(-20.0, 12.0, -8.0))


def test_vmc_and_live_link_out_send_back_the_coefficients_facerig_was_sent(bus):
    """Coefficients in (Live Link) -> latents -> coefficients out (VMC and Live Link): the default map's
    inverse gives back what came in, for the coefficients it maps both ways."""
    sent = coefficients(jawOpen=0.7, mouthSmileLeft=0.4, mouthSmileRight=0.4, eyeBlinkLeft=0.5, eyeBlinkRight=0.5)
    v = np.zeros(61, np.float32)
    v[:52], v[52:55] = sent, np.radians([15.0, -5.0, 3.0])
    bus.tx.sendto(livelink.encode(v, subject="iPhone"), ("127.0.0.1", bus.livelink))
    assert wait_for(lambda: bus.shows(MAPPING.to_latents(sent), head=(15.0, -5.0, 3.0), atol=1e-5)), bus.header
    names = ("jawOpen", "mouthSmileLeft", "mouthSmileRight", "eyeBlinkLeft", "eyeBlinkRight")

    receiver = VMCReceiver()
    want = np.array(unity_euler(5.0, -15.0, 3.0))  # facerig's (15, -5, 3) as a Unity rotation

    def vmc_recovered() -> bool:  # read until a frame rendered after the face settled
        bus.vmc_rx.settimeout(HANG_GUARD_S)
        receiver.feed(bus.vmc_rx.recv(65536))
        head = np.array(receiver.bones["Head"][3:])
        return (all(abs(receiver.applied.get(n, -1) - sent[arkit.index(n)]) < 1e-3 for n in names)
                and (np.allclose(head, want, atol=1e-4) or np.allclose(head, -want, atol=1e-4)))

    assert wait_for(vmc_recovered), receiver.applied
    assert set(receiver.applied) == set(arkit.NAMES)  # every coefficient, lowerCamel
    assert receiver.ok == 1 and receiver.t is not None and receiver.root

    packet: dict = {}

    def live_link_recovered() -> bool:
        bus.ll_rx.settimeout(HANG_GUARD_S)
        packet.update(read_live_link(bus.ll_rx.recv(65536)))
        head = np.degrees(packet["values"][52:55])
        return (all(abs(packet["values"][arkit.index(n)] - sent[arkit.index(n)]) < 1e-3 for n in names)
                and np.allclose(head, (15.0, -5.0, 3.0), atol=1e-3))

    assert wait_for(live_link_recovered), packet
    assert packet["version"] == 6 and packet["subject"] == "facerig" and len(packet["values"]) == 61
    assert packet["device"].startswith("$") and len(packet["device"]) == 37


def test_osc_head_ypr_turns_the_head_within_its_bounds(bus):
    send("/facerig/head/ypr", ["80", "-10", "0"], to=f"127.0.0.1:{bus.osc}")
    assert wait_for(lambda: bus.shows({}, head=(45.0, -10.0, 0.0)))  # yaw bounded to +-45
    send("/facerig/head/ypr", ["0", "0"], to=f"127.0.0.1:{bus.osc}")  # two arguments: counted, dropped
    assert wait_for(lambda: bus.status()["sources"]["osc"]["bad_by_reason"].get("wrong_arg_count") == 1)
    send("/facerig/head/ypr", ["0", "0", "0"], to=f"127.0.0.1:{bus.osc}")
    assert wait_for(lambda: bus.shows({}, head=(0.0, 0.0, 0.0)))
    assert wait_for(lambda: bus.status()["head"] == [0.0, 0.0, 0.0])
