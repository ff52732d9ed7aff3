"""ZeroMQ control in (SPEC §4, §5): a SUB and a PULL socket that take the same messages.

One JSON object or msgpack map per single-part message; the format and its validation live in
:mod:`facerig.wire.control`.  A message is applied whole or dropped whole (counted by reason).  pyzmq is
imported inside methods so plugin discovery can import this module without it.

Options: ``max_message`` (bytes), ``receive`` ("process", the default: the socket is bound and read in a
receive process of its own, :mod:`controllers.zmq_receive`, which hands the server merged values; "thread":
on a thread of the server), ``curve_secret_key`` and ``curve_clients`` (CURVE, :mod:`facerig.wire.curve`; the serve
config's ``[zmq]``), ``batch_ms`` (5: how often at most the process hands over) and ``nice`` (15: the
process's niceness, so that the render goes first when the cores are short).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any, ClassVar

from facerig import ControlEvent, Controller, ControllerContext, FacerigError
from facerig.control.receive import ReceiveOptions
from facerig.wire import control as wire
from facerig.wire.curve import CurveOptions

from .zmq_receive import ReceiveSettings, bind, decode

log = logging.getLogger(__name__)

POLL_MS = 100  # how soon the loop notices ``stopping``
DRAIN_MAX = 256  # messages taken per wake-up before ``stopping`` is checked again


class _ZMQControlController(Controller):
    """Shared receive loop; subclasses name the socket type and set it up."""

    socket_type: ClassVar[str]
    default_endpoint: ClassVar[str]

    def __init__(self, endpoint: str | None, context: ControllerContext,
                 options: Mapping[str, Any] | None = None) -> None:
        super().__init__(endpoint or self.default_endpoint, context, options)
        self.max_message = int(self.options.get("max_message", wire.MAX_MESSAGE))
        self.receiving = ReceiveOptions.from_options(self.options)  # receive, batch_ms, nice
        self._zctx: Any = None
        self._sock: Any = None
        self._bound = ""
        self._receiver: Any = None  # facerig.control.receive.ReceiveProcess (receive = "process")
        self._auth: Any = None  # the CURVE client list's authenticator (thread mode)

    @property
    def address(self) -> str:
        """The bound endpoint (with the real port when bound to ``:*`` or ``:0``)."""
        if not self._bound:
            raise RuntimeError(f"{self.name} controller is not started")
        return self._bound

    def _settings(self) -> ReceiveSettings:
        return ReceiveSettings(self.name, self.flag, self.socket_type, dict(self.context.target.region_dims),
                               self.max_message, self.receiving, CurveOptions.from_options(self.options))

    def _open(self) -> None:
        import zmq

        _check_tcp_port(self.endpoint, self.name, self.flag)
        settings = self._settings()
        if self.receiving.process:
            from facerig.control.receive import ReceiveProcess

            from .zmq_receive import run

            self._receiver = ReceiveProcess(self.name, run, (settings, self.endpoint))
            self._bound = self._receiver.start()["bound"]
            self._receiver.args = (settings, self._bound)  # a restart binds the same port
        else:
            self._zctx = zmq.Context()
            try:
                self._sock, self._bound, self._auth = bind(self._zctx, settings, self.endpoint)
            except FacerigError:
                self._zctx.term()
                self._zctx = None
                raise
        log.info("%s: bound %s%s", self.name, self._bound, " (a receive process)" if self._receiver else "")

    def apply_batch(self, batch: Any) -> None:
        """One batch of the receive process (:class:`facerig.control.receive.Batch`)."""
        self.add_counts(batch.counts, batch.bad, batch.details)
        for item in batch.items:
            if item[0] == "axes":
                _, axes, received, seq, t = item
                self.emit(ControlEvent(self.name, axes, seq=seq, t=t, received=received))
            else:
                self.handle_message([item[1]])

    def _run(self) -> None:
        import zmq

        if self._receiver is not None:
            self._receiver.run(self.stopping, self.apply_batch, self.count, POLL_MS / 1e3)
            return
        sock = self._sock
        while not self.stopping.is_set():
            if not sock.poll(POLL_MS, zmq.POLLIN):
                continue
            for _ in range(DRAIN_MAX):
                try:
                    parts = sock.recv_multipart(zmq.NOBLOCK, copy=True)
                except zmq.Again:
                    break
                except zmq.ZMQError as e:
                    if self.stopping.is_set():
                        return
                    log.warning("%s: receive failed: %s", self.name, e)
                    break
                self.handle_message(parts)

    def handle_message(self, parts: list[bytes]) -> None:
        """Validate one ZeroMQ message (its frames) and apply it; bad ones are counted, not raised."""
        self.count("received")
        try:
            msg = decode(parts, self.context.target.region_dims, self.max_message)
        except wire.ControlDecodeError as e:
            self.count_bad(e.reason, e.detail)
            return
        if msg.smoothing is not None:
            self.context.target.set_smoothing(msg.smoothing)
        if msg.axes:
            self.emit(ControlEvent(self.name, msg.axes, seq=msg.seq, t=msg.t))

    def _close(self) -> None:
        if self._receiver is not None:
            self._receiver.stop()
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._zctx is not None:
            self._zctx.term()
            self._zctx = None


def _check_tcp_port(endpoint: str, name: str, flag: str) -> None:
    """libzmq silently wraps tcp ports above 65535; refuse them as the user meant something else."""
    if not endpoint.startswith("tcp://"):
        return
    port = endpoint.rpartition(":")[2]
    if port != "*" and not (port.isdigit() and int(port) <= 65535):
        raise FacerigError(f"{name}: cannot bind {endpoint!r}: the port must be 0..65535 or *; "
                           f"choose another endpoint with {flag} ENDPOINT (or {flag} none)")


class ZMQSubController(_ZMQControlController):
    """Binds a SUB socket subscribed to everything: many publishers can connect to it."""

    name: ClassVar[str] = "zmq_sub"
    flag: ClassVar[str] = "--zmq-in"
    default_endpoint: ClassVar[str] = "tcp://127.0.0.1:5557"
    socket_type: ClassVar[str] = "SUB"  # subscribed to everything (zmq_receive.bind)


class ZMQPullController(_ZMQControlController):
    """Binds a PULL socket: pushers connect and every message arrives (no slow-joiner loss)."""

    name: ClassVar[str] = "zmq_pull"
    flag: ClassVar[str] = "--zmq-pull"
    default_endpoint: ClassVar[str] = "tcp://127.0.0.1:5558"
    socket_type: ClassVar[str] = "PULL"
