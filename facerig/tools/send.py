"""``facerig send``: one OSC message to a running server, and its reply if one comes (SPEC §1).

Arguments are typed by their form, as a shell user writes them: ``-3`` is an int, ``0.5`` and ``1e3``
are floats, anything else (``nan`` and ``inf`` included) is a string.  Over TCP the message is SLIP
framed (OSC 1.1), which the server detects from the first byte.
"""

from __future__ import annotations

import re
import socket
import time

from facerig.control.source import parse_host_port
from facerig.errors import FacerigError
from facerig.wire import osc as wire

__all__ = ["parse_arg", "send"]

_INT = re.compile(r"[+-]?\d+")
_FLOAT = re.compile(r"[+-]?(\d+\.\d*|\.\d+|\d+)([eE][+-]?\d+)?")


def parse_arg(text: str) -> int | float | str:
    """Type one command-line argument by its form: int, then float, else string."""
    if _INT.fullmatch(text):
        value = int(text)
        if not -(2**63) <= value < 2**63:
            raise ValueError(f"integer argument {text} does not fit in 64 bits")
        return value
    if _FLOAT.fullmatch(text):
        return float(text)
    return text


def send(address: str, args: list[str], to: str = "127.0.0.1:9000", tcp: bool = False,
         timeout: float = 0.5) -> tuple[str, list] | None:
    """Send one OSC message; return the first reply as (address, args), or None within ``timeout``.

    ValueError for a bad ``to`` or an address that does not start with '/'; FacerigError when nothing
    accepts the message (TCP refused, or UDP port unreachable).
    """
    if not address.startswith("/"):
        raise ValueError(f"OSC address must start with '/', got {address!r}")
    host, port = parse_host_port(to, "--to")
    if port == 0:
        raise ValueError(f"--to: port 0 is not a destination, got {to!r}")
    packet = wire.encode_message(address, [parse_arg(a) for a in args])
    kind = socket.SOCK_STREAM if tcp else socket.SOCK_DGRAM
    try:
        family, _, _, _, sockaddr = socket.getaddrinfo(host, port, type=kind)[0]
    except socket.gaierror as e:
        raise ValueError(f"--to: cannot resolve {host!r}: {e.strerror}") from None
    try:
        reply = _send_tcp(packet, family, sockaddr, timeout) if tcp else _send_udp(packet, family, sockaddr, timeout)
    except ConnectionRefusedError:
        raise FacerigError(f"nothing listening on {host}:{port} ({'TCP' if tcp else 'UDP'})") from None
    except OSError as e:
        raise FacerigError(f"cannot send to {host}:{port}: {e.strerror or e}") from None
    if reply is None:
        return None
    try:
        messages = wire.decode_packet(reply)
    except wire.OSCDecodeError:
        return None
    return (messages[0].address, list(messages[0].args)) if messages else None


def _refuse_self_connect(sock: socket.socket) -> None:
    """ConnectionRefusedError when the kernel gave the socket the very port it connects to: with nothing
    listening on a port of the ephemeral range, a UDP socket (or a TCP one, by simultaneous open) may be
    handed that port and talk to itself.  The message would come back as its own "reply" (a
    ``/facerig/status`` with no arguments, to a client polling a server that is still starting)."""
    if sock.getsockname()[:2] == sock.getpeername()[:2]:
        raise ConnectionRefusedError("connected to itself: nothing listens on that port")


def _send_udp(packet: bytes, family: int, sockaddr: tuple, timeout: float) -> bytes | None:
    with socket.socket(family, socket.SOCK_DGRAM) as sock:
        sock.connect(sockaddr)  # connected: only the server's datagrams arrive, and ICMP refusals surface
        _refuse_self_connect(sock)
        sock.send(packet)
        sock.settimeout(timeout)
        try:
            return sock.recv(wire.MAX_PACKET)
        except TimeoutError:
            return None


def _send_tcp(packet: bytes, family: int, sockaddr: tuple, timeout: float) -> bytes | None:
    deadline = time.monotonic() + timeout
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        sock.connect(sockaddr)
        _refuse_self_connect(sock)
        sock.sendall(wire.frame_slip(packet))
        decoder = wire.StreamDecoder(wire.SLIP)
        while (left := deadline - time.monotonic()) > 0:
            sock.settimeout(left)
            try:
                data = sock.recv(65536)
            except TimeoutError:
                return None
            if not data:
                return None
            packets = decoder.feed(data)
            if packets:
                return packets[0]
        return None
