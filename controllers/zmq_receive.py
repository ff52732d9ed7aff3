"""ZeroMQ control in, read in a receive process (:mod:`facerig.control.receive`; the option ``receive``).

The process binds the SUB or PULL socket itself (a ZeroMQ socket cannot cross processes), decodes and
validates every message with :mod:`facerig.wire.control` and merges its values; a message that sets the
smoothing is forwarded whole for the server to apply.  Bad messages are counted by reason there.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from facerig.control.receive import Gatherer, Reader, ReceiveOptions, serve
from facerig.wire import control as wire
from facerig.wire.curve import CurveOptions, serve_curve

DRAIN_MAX = 512  # messages read per wake-up before the server's channel is looked at again


@dataclass(frozen=True)
class ReceiveSettings:
    """What the receive process needs, as plain values (they cross a spawn)."""

    name: str  # the controller's name and flag, for the bind error's line
    flag: str
    socket_type: str  # "SUB" | "PULL"
    region_dims: Mapping[str, int]
    max_message: int = wire.MAX_MESSAGE
    receiving: ReceiveOptions = ReceiveOptions()  # batch_ms, nice
    curve: CurveOptions = CurveOptions()  # off unless [zmq] curve_secret_key is set


def decode(parts: list[bytes], region_dims: Mapping[str, int], max_message: int) -> wire.ControlMessage:
    """One ZeroMQ message (its frames) -> its control message; ControlDecodeError otherwise."""
    if len(parts) != 1:
        raise wire.ControlDecodeError("multipart", f"{len(parts)} frames; send one object per single-part message")
    return wire.decode_control(parts[0], region_dims, max_message)


def take(g: Gatherer, parts: list[bytes], region_dims: Mapping[str, int], max_message: int, now: float) -> None:
    """One ZeroMQ message into ``g``.  One that sets the smoothing is forwarded (the server counts it)."""
    try:
        msg = decode(parts, region_dims, max_message)
    except wire.ControlDecodeError as e:
        g.count("received")
        g.count_bad(e.reason, e.detail)
        return
    if msg.smoothing is not None:
        if not g.forward(parts[0]):
            g.count("received")
        return
    g.count("received")
    if msg.axes:
        g.merge(msg.axes, now, msg.seq, msg.t)


def bind(zctx: Any, settings: ReceiveSettings, endpoint: str) -> tuple[Any, str, Any]:
    """The bound socket, the endpoint it reports and its CURVE authenticator (None: no client list);
    FacerigError with the one line a user should see."""
    import zmq

    from facerig.errors import FacerigError

    sock = zctx.socket(getattr(zmq, settings.socket_type))
    try:
        auth = serve_curve(zctx, sock, settings.curve)
    except FacerigError:
        sock.close(linger=0)
        raise
    try:
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, settings.max_message)  # libzmq drops bigger senders before we see them
        if settings.socket_type == "SUB":
            sock.setsockopt(zmq.SUBSCRIBE, b"")
        sock.bind(endpoint)
    except zmq.ZMQError as e:
        sock.close(linger=0)
        if auth is not None:
            auth.stop()
        raise FacerigError(f"{settings.name}: cannot bind {endpoint!r}: {e.strerror}; choose another endpoint "
                           f"with {settings.flag} ENDPOINT (or {settings.flag} none)") from None
    last = sock.getsockopt(zmq.LAST_ENDPOINT)
    return sock, last.decode() if isinstance(last, bytes) else str(last), auth


class ZMQReader(Reader):
    def __init__(self, settings: ReceiveSettings, endpoint: str) -> None:
        import zmq

        self.settings = settings
        self._zmq = zmq
        self.zctx = zmq.Context()
        try:
            self.sock, self.bound, self.auth = bind(self.zctx, settings, endpoint)
        except Exception:
            self.zctx.term()
            raise

    def hello(self) -> dict[str, Any]:
        return {"bound": self.bound}

    def wait(self, conn: Any, timeout: float | None, sock: bool) -> tuple[bool, bool]:
        zmq = self._zmq
        if sock:
            poller = zmq.Poller()
            poller.register(self.sock, zmq.POLLIN)
            poller.register(conn.fileno(), zmq.POLLIN)
            ready = dict(poller.poll(None if timeout is None else timeout * 1e3))
            return conn.fileno() in ready, self.sock in ready
        return bool(conn.poll(timeout)), False

    def drain(self, gatherer: Gatherer) -> None:
        zmq, s = self._zmq, self.settings
        for _ in range(DRAIN_MAX):
            try:
                parts = self.sock.recv_multipart(zmq.NOBLOCK, copy=True)
            except zmq.Again:
                return
            except zmq.ZMQError:
                return
            take(gatherer, parts, s.region_dims, s.max_message, time.time())

    def close(self) -> None:
        self.sock.close(linger=0)
        if self.auth is not None:
            self.auth.stop()
        self.zctx.term()


def run(conn: Any, settings: ReceiveSettings, endpoint: str) -> None:
    """The receive process (spawned by a ZeroMQ control controller with ``receive = "process"``)."""
    serve(conn, lambda: ZMQReader(settings, endpoint), settings.receiving.batch_s, settings.receiving.nice)
