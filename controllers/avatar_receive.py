"""VMC and Live Link Face over UDP in a receive process (:mod:`facerig.control.receive`; option ``receive``).

At 20,000 datagrams a second a VMC input read on a thread of the server took a third of the render's
rate and let the kernel drop more than half of them (issue 15, part 1).  As for OSC, the controller
binds the socket and hands a duplicate to a spawned process, which runs the *same controller class's*
``handle_packet`` on every datagram (decode, blend-shape bookkeeping, the ARKit mapping), with a stand-in
for the control state that merges the resulting latent and head-pose values, newest per axis.  The
server takes the merged values, the counters and the controller's state fields (a VMC sender's OK and
time, a Live Link subject and frame) in batches.  Nothing needs forwarding: these inputs only set values.
"""

from __future__ import annotations

import importlib
import logging
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from facerig.control.receive import DatagramReader, Gatherer, ReceiveOptions, serve
from facerig.control.source import ControllerContext


@dataclass(frozen=True)
class AvatarSettings:
    """What the process needs to build the controller: its class by name and its options (the ARKit
    mapping included), as values that cross a spawn."""

    module: str
    cls: str
    endpoint: str
    options: Mapping[str, Any]
    region_dims: Mapping[str, int]
    receiving: ReceiveOptions = ReceiveOptions()
    kernel_drops: bool = False


class _Merging:
    """Stands in for the control state in the process: each event's values are merged into the batch."""

    def __init__(self, region_dims: Mapping[str, int]) -> None:
        self.region_dims = dict(region_dims)
        self.gatherer: Gatherer | None = None

    def apply(self, event: Any, at: float | None = None) -> None:
        assert self.gatherer is not None
        self.gatherer.merge(event.axes, event.received if event.received is not None else time.time(),
                            event.seq, event.t)


class AvatarReader(DatagramReader):
    """The duplicated UDP socket, each datagram through the controller class's own handler."""

    def __init__(self, sock: socket.socket, settings: AvatarSettings) -> None:
        super().__init__(sock, settings.kernel_drops)
        cls = getattr(importlib.import_module(settings.module), settings.cls)
        self.target = _Merging(settings.region_dims)
        self.ctrl = cls(settings.endpoint, ControllerContext(self.target), {**settings.options, "receive": "thread"})

    def drain(self, gatherer: Gatherer) -> None:
        self.target.gatherer = gatherer
        try:
            for data, _peer in self.datagrams(65536):
                if data:  # an empty datagram is the server's wake-up
                    self.ctrl.handle_packet(data)
        finally:
            counts, bad, details = self.ctrl.take_counts()
            counts.pop("applied", None)  # the server counts what it applies
            for what, n in counts.items():
                gatherer.count(what, n)
            for reason, n in bad.items():
                gatherer.count_bad(reason, details.get(reason, ""), n)
            gatherer.info.update(self.ctrl.state_stats())

def run(conn: Any, sock: socket.socket, settings: AvatarSettings) -> None:
    """The receive process (spawned by a VMC or Live Link controller with ``receive = "process"``)."""
    logging.disable(logging.WARNING)  # the server logs what the batches count (the first detail per reason)
    serve(conn, lambda: AvatarReader(sock, settings), settings.receiving.batch_s, settings.receiving.nice)
