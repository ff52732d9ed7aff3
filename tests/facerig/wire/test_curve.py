"""ZeroMQ CURVE on facerig's endpoints: keys made by ``facerig keys``; only clients with the server's key
(and, with a client list, only listed clients) get through, on the control sockets and the frame stream."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zmq
from zmq.utils.monitor import recv_monitor_message

from facerig.cli.main import main
from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.errors import FacerigError
from facerig.runtime.config import ZmqOptions
from facerig.wire.curve import connect_curve, load_keys
from facerig_controllers.zmq_control import ZMQPullController
from waiting import HANG_GUARD_S, wait_for

pytestmark = pytest.mark.skipif(not zmq.has("curve"), reason="this libzmq has no CURVE")

OK, FAILED = "ok", "failed"


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    folder = tmp_path_factory.mktemp("keys")
    assert main(["keys", str(folder), "--client", "desk"]) == 0
    other = tmp_path_factory.mktemp("other")
    assert main(["keys", str(other), "--client", "stranger"]) == 0
    return folder, other


def test_keys_are_made_once_and_names_are_checked(keys, tmp_path, capsys):
    folder, _ = keys
    assert sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()) == [
        "clients/desk.key", "desk.key_secret", "server.key", "server.key_secret"]
    assert (folder / "server.key_secret").stat().st_mode & 0o077 == 0  # the secret is the owner's alone
    assert load_keys(folder / "server.key_secret", secret=True)[1]
    capsys.readouterr()
    assert main(["keys", str(folder)]) != 0
    assert "server's keys already exist" in capsys.readouterr().err
    assert main(["keys", str(tmp_path), "--client", "../x"]) != 0
    assert "--client '../x'" in capsys.readouterr().err and not list(tmp_path.iterdir())


def test_a_file_that_is_not_a_key_is_one_clear_error(keys, tmp_path):
    folder, _ = keys
    bad = tmp_path / "nope.key_secret"
    bad.write_text("not a certificate\n")
    with pytest.raises(FacerigError, match="nope.key_secret: not a ZeroMQ certificate"):
        load_keys(bad, secret=True)
    with pytest.raises(FacerigError, match="holds no secret key"):
        load_keys(folder / "server.key", secret=True)
    with pytest.raises(ValueError, match="curve_clients: needs curve_secret_key"):
        ZmqOptions(curve_clients=str(folder / "clients")).validate()


def _handshake(sock, mon) -> str:
    """Wait for the client socket's first handshake result on its monitor (attached before it connected,
    so that no event is missed): OK or FAILED."""
    deadline = time.monotonic() + HANG_GUARD_S  # a reconnect loop must not keep the wait alive forever
    try:
        while time.monotonic() < deadline and mon.poll(int(HANG_GUARD_S * 1000)):
            event = recv_monitor_message(mon)["event"]
            if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                return OK
            if event in (zmq.EVENT_HANDSHAKE_FAILED_AUTH, zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL,
                         zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL):
                return FAILED
        return "nothing"
    finally:
        sock.disable_monitor()
        mon.close()


@pytest.mark.parametrize("receive", ["process", "thread"])
def test_control_speaks_curve_and_lets_in_only_listed_clients(keys, receive):
    folder, other = keys
    state = ControlState({"eyes": [[-4, 4], [-4, 4]]}, SmoothingConfig(time_constant=0))
    ctrl = ZMQPullController("tcp://127.0.0.1:0", ControllerContext(state), {
        "receive": receive, "curve_secret_key": str(folder / "server.key_secret"),
        "curve_clients": str(folder / "clients")})
    ctrl.start()
    ctx = zmq.Context()
    try:
        results = {}
        for who, value in (("plain", 3.0), ("stranger", 2.0), ("desk", 1.0)):
            push = ctx.socket(zmq.PUSH)
            push.setsockopt(zmq.LINGER, 0)
            # A refused client's pipe is gone once its handshake fails: a plain send would then block for ever.
            push.setsockopt(zmq.SNDTIMEO, 1000)
            if who == "desk":
                connect_curve(push, folder / "server.key", folder / "desk.key_secret")
            elif who == "stranger":  # has the server's public key, but is not on the list
                connect_curve(push, folder / "server.key", other / "stranger.key_secret")
            mon = push.get_monitor_socket()
            handshake = threading.Thread(target=lambda w=who, s=push, m=mon: results.__setitem__(w, _handshake(s, m)))
            push.connect(ctrl.address)
            handshake.start()
            try:
                push.send(json.dumps({"eyes": [value, 0.0]}).encode())
            except zmq.Again:
                assert who != "desk", "the listed client could not send"
            handshake.join(HANG_GUARD_S + 5)
            if who == "desk":
                assert wait_for(lambda: state.snapshot().targets["eyes"] == (1.0, 0.0))
            push.close()
        assert results == {"plain": FAILED, "stranger": FAILED, "desk": OK}
        assert ctrl.stats()["received"] == 1  # the others never got past the handshake
    finally:
        ctrl.stop()
        ctx.destroy(linger=0)  # closes any socket a failed assertion left open (term alone would wait on it)


def test_the_frame_stream_speaks_curve(keys, tmp_path):
    from facerig.sinks.base import Frame, Topology
    from facerig.sinks.zmq_pub import ZMQPubSink
    from facerig.tools.tap import tap

    folder, _ = keys
    tris = np.array([[0, 1, 2]], np.int32)
    uvs = np.array([[0, 0], [1, 0], [1, 1]], np.float32)
    sink = ZMQPubSink("tcp://127.0.0.1:0", Topology(tris, uvs),
                      options={"curve_secret_key": str(folder / "server.key_secret")})
    sink.start()
    stop = threading.Event()


    def run():
        seq = 0
        while not stop.is_set():
            verts = np.zeros((3, 3), np.float32)
            sink.put(Frame(seq, time.time(), np.zeros((4, 4, 3), np.uint8), verts, {}, seq, time.time()))
            seq += 1
            stop.wait(0.01)

    feeder = threading.Thread(target=run, daemon=True)
    feeder.start()
    ctx = zmq.Context()
    plain = ctx.socket(zmq.SUB)
    plain.setsockopt(zmq.LINGER, 0)
    plain.setsockopt(zmq.SUBSCRIBE, b"")
    try:
        res = tap(sink.bound_endpoint, "frame", frames=3, timeout=HANG_GUARD_S,
                  curve=(folder / "server.key", folder / "desk.key_secret"))
        assert res.frames == 3
        result = {}
        mon = plain.get_monitor_socket()
        t = threading.Thread(target=lambda: result.__setitem__("plain", _handshake(plain, mon)))
        plain.connect(sink.bound_endpoint)
        t.start()
        t.join(HANG_GUARD_S + 5)
        assert result == {"plain": FAILED}
    finally:
        stop.set()
        feeder.join()
        plain.close()
        ctx.destroy(linger=0)
        sink.stop()


def test_the_capture_source_reads_a_curve_stream_only_with_the_keys(keys):
    """``[capture] curve_server_key`` / ``curve_client_key``: facerig's capture reading another facerig's
    CURVE frame stream (``--capture tcp://...``); without the keys it gets no frame."""
    from facerig.capture.sources import open_source
    from facerig.sinks.base import Frame, Topology
    from facerig.sinks.zmq_pub import ZMQPubSink

    folder, _ = keys
    sink = ZMQPubSink("tcp://127.0.0.1:0", Topology(np.array([[0, 1, 2]], np.int32), np.zeros((3, 2), np.float32)),
                      options={"curve_secret_key": str(folder / "server.key_secret")})
    sink.start()
    stop = threading.Event()

    def feed() -> None:
        seq = 0
        while not stop.is_set():
            sink.put(Frame(seq, time.time(), np.full((8, 8, 3), 200, np.uint8), np.zeros((3, 3), np.float32), {}, seq,
                           time.time()))
            seq += 1
            stop.wait(0.01)

    sources = {"keys": open_source(sink.bound_endpoint, curve=(str(folder / "server.key"),
                                                                str(folder / "desk.key_secret"))),
               "none": open_source(sink.bound_endpoint)}
    threads = [threading.Thread(target=feed, daemon=True)] + [
        threading.Thread(target=s.run, args=(stop,), daemon=True) for s in sources.values()]
    for t in threads:
        t.start()
    try:
        assert wait_for(lambda: sources["keys"].stats()["frames"] >= 3)
        item = sources["keys"].newest()
        assert item is not None and item.rgb.shape == (8, 8, 3) and int(item.rgb[0, 0, 0]) == 200
        time.sleep(0.5)  # what the plain source would have had by now: nothing
        assert sources["none"].stats()["frames"] == 0
    finally:
        stop.set()
        for t in threads:
            t.join(HANG_GUARD_S)
        sink.stop()


def test_capture_curve_keys_come_in_pairs_of_real_files(keys, tmp_path):
    from facerig.runtime.config import CaptureOptions

    folder, _ = keys
    with pytest.raises(ValueError, match="give both"):
        CaptureOptions(curve_server_key=str(folder / "server.key")).validate()
    with pytest.raises(ValueError, match="curve_client_key: .* is not a file"):
        CaptureOptions(curve_server_key=str(folder / "server.key"), curve_client_key=str(tmp_path / "no")).validate()
    CaptureOptions(curve_server_key=str(folder / "server.key"),
                   curve_client_key=str(folder / "desk.key_secret")).validate()


def test_calibrate_takes_curve_keys_in_pairs_and_names_a_file_that_is_not_one(keys, tmp_path, capsys):
    pytest.importorskip("mediapipe", reason="facerig calibrate needs the capture extra")
    folder, _ = keys
    src = "tcp://127.0.0.1:1"
    assert main(["calibrate", src, "--curve-server-key", str(folder / "server.key")]) == 1
    assert "--curve-server-key and --curve-client-key go together" in capsys.readouterr().err
    bad = tmp_path / "x.key_secret"
    bad.write_text("nope\n")
    assert main(["calibrate", src, "--curve-server-key", str(folder / "server.key"), "--curve-client-key",
                 str(bad)]) == 1
    assert "x.key_secret: not a ZeroMQ certificate" in capsys.readouterr().err
