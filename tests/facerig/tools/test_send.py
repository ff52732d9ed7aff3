"""``facerig send``: argument typing, errors, and round trips against a real OSC controller."""

import socket
import threading

import pytest

from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.errors import FacerigError
from facerig.tools.send import parse_arg, send
from facerig_controllers.osc import OSCController
from waiting import wait_for


@pytest.mark.parametrize("text,value", [
    ("-3", -3), ("+7", 7), ("0", 0), ("12345678901", 12345678901),
    ("0.5", 0.5), ("-.25", -0.25), ("1e3", 1000.0), ("2.", 2.0), ("-1.5E-2", -0.015),
    ("abc", "abc"), ("nan", "nan"), ("inf", "inf"), ("1_000", "1_000"), (" 3", " 3"), ("", ""), ("0x10", "0x10"),
])
def test_arguments_are_typed_by_their_form(text, value):
    out = parse_arg(text)
    assert out == value and type(out) is type(value)


def test_integers_past_64_bits_are_refused():
    with pytest.raises(ValueError, match="64 bits"):
        parse_arg("9" * 30)


@pytest.mark.parametrize("to", ["localhost", "127.0.0.1:", "127.0.0.1:x", "127.0.0.1:70000", "127.0.0.1:0",
                                "no.such.host.invalid:9000"])
def test_bad_destination_is_a_value_error(to):
    with pytest.raises(ValueError, match="--to"):
        send("/facerig/ping", [], to=to)


def test_address_must_start_with_slash():
    with pytest.raises(ValueError, match="must start with '/'"):
        send("facerig/ping", [])


@pytest.fixture(scope="module")
def server():
    state = ControlState({"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}, SmoothingConfig(time_constant=0))
    ctrl = OSCController("127.0.0.1:0", ControllerContext(state, lambda: {"ok": True}))
    ctrl.start()
    yield ctrl, state, f"{ctrl.address[0]}:{ctrl.address[1]}"
    ctrl.stop()


@pytest.mark.parametrize("tcp", [False, True])
def test_ping_gets_pong(server, tcp):
    _, _, to = server
    assert send("/facerig/ping", [], to=to, tcp=tcp) == ("/facerig/pong", [])


@pytest.mark.parametrize("tcp", [False, True])
def test_status_reply_is_returned(server, tcp):
    _, _, to = server
    assert send("/facerig/status", [], to=to, tcp=tcp) == ("/facerig/status", ['{"ok": true}'])


@pytest.mark.parametrize("tcp", [False, True])
def test_message_without_reply_returns_none_after_timeout(server, tcp, monkeypatch):
    """No reply: None, and every wait send() makes is bounded by its ``timeout`` (seen on its sockets:
    no blocking mode, no longer limit), so it cannot outwait the caller's deadline."""
    ctrl, state, to = server
    me, limits = threading.get_ident(), []
    settimeout = socket.socket.settimeout

    def spy(sock, value):
        if threading.get_ident() == me:  # the controller's threads set their own
            limits.append(value)
        return settimeout(sock, value)

    monkeypatch.setattr(socket.socket, "settimeout", spy)
    assert send("/facerig/mouth/xy", ["1", "-0.5"], to=to, tcp=tcp, timeout=0.1) is None
    assert limits and all(v is not None and 0 < v <= 0.1 for v in limits), limits
    assert wait_for(lambda: state.snapshot().targets["mouth"] == (1.0, -0.5))


def _closed_port(kind):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_nothing_listening_over_tcp():
    with pytest.raises(FacerigError, match="nothing listening.*TCP"):
        send("/facerig/ping", [], to=f"127.0.0.1:{_closed_port(socket.SOCK_STREAM)}", tcp=True)


def test_nothing_listening_over_udp():
    # Linux reports the ICMP port-unreachable to a connected UDP socket; elsewhere it is just no reply.
    try:
        assert send("/facerig/ping", [], to=f"127.0.0.1:{_closed_port(socket.SOCK_DGRAM)}", timeout=0.2) is None
    except FacerigError as e:
        assert "nothing listening" in str(e) and "UDP" in str(e)


@pytest.mark.parametrize("tcp", [False, True])
def test_a_socket_handed_the_port_it_connects_to_is_nothing_listening(monkeypatch, tcp):
    """With nothing on a port of the ephemeral range, the kernel may give the client that very port: it
    then talks to itself, and its own message came back as the "reply" (a /facerig/status without
    arguments, to a test polling a server that was still starting).  Forced here by binding the client to
    the port it connects to."""
    real = socket.socket

    class SelfBound(real):
        def connect(self, address):
            self.bind(address)
            super().connect(address)

    port = _closed_port(socket.SOCK_STREAM if tcp else socket.SOCK_DGRAM)
    monkeypatch.setattr(socket, "socket", SelfBound)
    with pytest.raises(FacerigError, match="nothing listening"):
        send("/facerig/status", [], to=f"127.0.0.1:{port}", tcp=tcp, timeout=0.5)
