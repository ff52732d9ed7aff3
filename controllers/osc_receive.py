"""OSC over UDP in a receive process (:mod:`facerig.control.receive`; the OSC option ``receive``).

The OSC controller binds the UDP socket as before and hands a duplicate of it to the receive process,
which reads, decodes and routes every datagram and:

- answers ``/facerig/ping`` itself, so a ping is answered however busy the render is;
- merges latent and head-pose values (``/facerig/<region>/xy|x|y|z``, ``/facerig/head/ypr``; a bundle's
  values stay one event);
- forwards whole any packet with a message only the server can act on: ``/facerig/status``, smoothing,
  source, calibrate, show commands, and time-tagged bundles when ``bundle_timetags`` is on;
- counts bad input by reason, as the controller does.

:class:`OSCGatherer` is that logic without sockets (tests feed it bytes); :func:`run` is the process body.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from facerig.control.receive import DatagramReader, Gatherer, ReceiveOptions, serve
from facerig.wire import osc as wire

from .osc import PREFIX, Action, OSCRouter, Reply, RouteError, SetAxes, allowed, limit_reply, networks

#: Addresses the receive process never answers itself (the reply needs the server's state).
SERVER_ONLY = frozenset({f"/{PREFIX}/status"})


@dataclass(frozen=True)
class ReceiveSettings:
    """What the receive process needs, as plain values (they cross a spawn)."""

    region_dims: Mapping[str, int]
    max_packet: int = wire.MAX_PACKET
    allow: tuple[str, ...] = ()
    bundle_timetags: bool = False
    udp_reply_factor: int = 8
    receiving: ReceiveOptions = ReceiveOptions()  # batch_ms, nice
    kernel_drops: bool = False  # the socket has SO_RXQ_OVFL on: read the kernel's drop count


class OSCIntake:
    """One datagram at a time into a :class:`Gatherer`: what the process does, without sockets."""

    def __init__(self, settings: ReceiveSettings) -> None:
        self.settings = settings
        dims = dict(settings.region_dims)
        self.router = OSCRouter(lambda: dims, _no_status)
        self.allow = networks(settings.allow)

    def take(self, g: Gatherer, data: bytes, peer: tuple[Any, ...], now: float) -> list[bytes]:
        """One datagram into ``g``; returns the replies to send to ``peer`` (pongs).  A forwarded packet is
        counted by the server when it handles it, so it is not counted here."""
        if not allowed(self.allow, peer[0]):
            g.count("received")
            g.count_bad("not_allowed", f"a datagram from {peer[0]}, not in allow")
            return []
        try:
            messages = wire.decode_packet(data)
        except wire.OSCDecodeError as e:
            g.count("received")
            g.count_bad(e.reason, str(e))
            return []
        actions: list[Action | RouteError] = []
        for msg in messages:
            if msg.address in SERVER_ONLY or (self.settings.bundle_timetags and msg.timetag is not None):
                return self._forward(g, data, peer)
            try:
                action = self.router.route(msg.address, msg.args)
            except RouteError as e:
                actions.append(e)
                continue
            if not isinstance(action, SetAxes | Reply):
                return self._forward(g, data, peer)  # smoothing, source, calibrate, show: the server acts
            actions.append(action)
        g.count("received")
        g.count("messages", len(messages))
        axes: list[tuple[str, int, float]] = []
        replies: list[bytes] = []
        for action in actions:
            if isinstance(action, RouteError):
                g.count_bad(action.reason, action.detail)
            elif isinstance(action, SetAxes):
                axes.extend(action.axes)
            else:
                reply = limit_reply(wire.encode_message(action.address, action.args), len(data), peer[0],
                                    self.settings.udp_reply_factor)
                if reply is None:
                    g.count("reply_too_large")
                else:
                    g.count("replies")
                    replies.append(reply)
        if axes:
            g.merge(tuple(axes), now)
        return replies

    @staticmethod
    def _forward(g: Gatherer, data: bytes, peer: tuple[Any, ...]) -> list[bytes]:
        if not g.forward(data, [list(peer), len(data)]):
            g.count("received")
        return []


def _no_status() -> dict[str, Any]:
    raise RuntimeError("the receive process forwards /facerig/status to the server")


class UDPReader(DatagramReader):
    """The duplicated UDP socket, each datagram through :class:`OSCIntake`; pongs sent from here."""

    def __init__(self, sock: socket.socket, settings: ReceiveSettings) -> None:
        super().__init__(sock, settings.kernel_drops)
        self.settings = settings
        self.osc = OSCIntake(settings)

    def drain(self, gatherer: Gatherer) -> None:
        for data, peer in self.datagrams(self.settings.max_packet):
            for reply in self.osc.take(gatherer, data, peer, time.time()):
                try:
                    self.sock.sendto(reply, peer)
                except OSError:
                    gatherer.count("reply_failed")

def run(conn: Any, sock: socket.socket, settings: ReceiveSettings) -> None:
    """The receive process (spawned by the OSC controller with ``receive = "process"``)."""
    serve(conn, lambda: UDPReader(sock, settings), settings.receiving.batch_s, settings.receiving.nice)
