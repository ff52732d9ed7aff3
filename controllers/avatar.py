"""What the avatar-bus inputs (VMC, Live Link Face) share: a UDP socket and the ARKit mapping.

Transport apart from decoding, as in the OSC controller: :class:`UDPInput` owns the socket and its
receive thread and hands each datagram to ``handle_packet(data)``, which tests can call with bytes
directly.  Coefficients become latents through the head's ARKit mapping (``options["arkit_mapping"]``,
which ``facerig serve`` passes from the head folder; without one, the hand-made default for the head's
regions), and the head pose goes in as the control state's ``head`` pseudo-region, so the mixer and the
smoothing treat both like any other source's values.
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from facerig import ControlEvent, Controller, ControllerContext
from facerig.control.receive import ReceiveOptions
from facerig.control.state import HEAD
from facerig.errors import FacerigError
from facerig.wire.arkit_map import ArkitMapping, default_mapping

log = logging.getLogger(__name__)

POLL_S = 0.2  # socket timeout: how soon the loop notices ``stopping`` when no wake-up reaches it
MAX_DATAGRAM = 65536


class UDPInput(Controller):
    """A UDP receiver feeding the control state with ARKit coefficients and a head pose."""

    default_endpoint: ClassVar[str] = ""
    source: ClassVar[str] = ""
    #: facerig serve hands this controller the head's ARKit mapping in ``options["arkit_mapping"]``.
    needs_arkit_mapping: ClassVar[bool] = True

    def __init__(self, endpoint: str | None, context: ControllerContext,
                 options: Mapping[str, Any] | None = None) -> None:
        super().__init__(endpoint or self.default_endpoint, context, options)
        mapping = self.options.get("arkit_mapping")
        self.mapping: ArkitMapping = mapping if mapping is not None else default_mapping(context.target.region_dims)
        self.rcvbuf = int(self.options.get("rcvbuf", 1 << 20))
        # "process" (default): datagrams are handled in a receive process (controllers.avatar_receive)
        self.receiving = ReceiveOptions.from_options(self.options)
        self._sock: socket.socket | None = None
        self._receiver: Any = None  # facerig.control.receive.ReceiveProcess
        self._child_state: dict[str, Any] = {}  # the receive process's newest state_stats()
        if not self.mapping.input_regions:
            log.warning("%s: the head's ARKit mapping drives no region (%s); only the head pose moves",
                        self.name, self.mapping.source or "empty")

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port), useful after binding port 0."""
        if self._sock is None:
            raise RuntimeError(f"{self.name} controller is not started")
        host, port = self._sock.getsockname()[:2]
        return host, port

    # -- for subclasses --------------------------------------------------------------------------------
    def handle_packet(self, data: bytes, now: float | None = None) -> None:
        raise NotImplementedError

    def state_stats(self) -> dict[str, Any]:
        """What the protocol knows beyond its counters (JSON values), for ``/facerig/status``."""
        return {}

    def stats(self) -> dict[str, Any]:
        # a receive process's fields once it has sent any (or while it runs), else this object's own
        child = self._receiver is not None or bool(self._child_state)
        return {**super().stats(), **(self._child_state if child else self.state_stats())}

    def emit_face(self, coefficients: np.ndarray | None, head: Sequence[float] | None,
                  received: float | None = None, t: float | None = None) -> None:
        """One event: the mapped latents (when ``coefficients``) and the head pose (when ``head``), atomic."""
        axes: list[tuple[str, int, float]] = []
        if coefficients is not None:
            for region, z in self.mapping.to_latents(coefficients).items():
                axes.extend((region, i, float(v)) for i, v in enumerate(z))
        if head is not None:
            axes.extend((HEAD, i, float(v)) for i, v in enumerate(head))
        if axes:
            kw = {} if received is None else {"received": received}
            self.emit(ControlEvent(self.source, tuple(axes), t=t, **kw))

    # -- lifecycle -----------------------------------------------------------------------------------------
    def _open(self) -> None:
        host, port, family, sockaddr = self._resolve_udp()
        sock = self._bind_udp(host, port, family, sockaddr, self.rcvbuf, POLL_S)
        self._sock = sock
        if self.receiving.process:
            from facerig.control.receive import ReceiveProcess

            from .avatar_receive import AvatarSettings, run

            settings = AvatarSettings(type(self).__module__, type(self).__name__, self.endpoint,
                                      {**self.options, "arkit_mapping": self.mapping}, dict(self.context.target.region_dims),
                                      self.receiving, self._kernel_drops is not None)
            self._receiver = ReceiveProcess(self.name, run, (sock, settings))
            try:
                self._receiver.start()
            except FacerigError:
                self._receiver = None
                self._close()
                raise
        log.info("%s: listening on %s:%d (UDP%s); ARKit mapping: %s", self.name, host, sock.getsockname()[1],
                 " in a receive process" if self._receiver else "", self.mapping.source)

    def apply_batch(self, batch: Any) -> None:
        """One batch of the receive process: its counts, its state fields, its merged values as events."""
        self.add_counts(batch.counts, batch.bad, batch.details)
        if batch.kernel_dropped is not None:
            self._kernel_drops = batch.kernel_dropped
        self._child_state.update(batch.info)
        for item in batch.items:
            if item[0] == "axes":
                self.emit(ControlEvent(self.source, item[1], received=item[2]))

    def _run(self) -> None:
        if self._receiver is not None:
            self._receiver.run(self.stopping, self.apply_batch, self.count, POLL_S)
            return
        sock = self._sock
        assert sock is not None
        while not self.stopping.is_set():
            try:
                data, _peer = self.recv_datagram(sock, MAX_DATAGRAM)  # reads the kernel's drop count too
            except TimeoutError:
                continue
            except OSError as e:
                if self.stopping.is_set() or sock.fileno() < 0:
                    return
                log.debug("%s: UDP receive error: %s", self.name, e)
                continue
            if self.stopping.is_set():
                return
            if data:  # an empty datagram is our own wake-up (or nothing at all)
                self.handle_packet(data)

    def _wake(self) -> None:
        sock = self._sock
        if sock is None:
            return
        host, port = sock.getsockname()[:2]
        loopback = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)
        try:
            with socket.socket(sock.family, socket.SOCK_DGRAM) as s:
                s.sendto(b"", (loopback, port))
        except OSError:
            pass

    def _close(self) -> None:
        if self._receiver is not None:
            self._receiver.stop()
            self._receiver = None
        if self._sock is not None:
            self._sock.close()
