"""ZeroMQ PUB of frames and meshes (SPEC §5b).

SNDHWM is kept small (default 2) so a stalled subscriber holds at most a couple of frames in libzmq;
``send`` uses NOBLOCK, so a subscriber at its high-water mark loses frames instead of slowing the
loop.  Topology goes out at start and every ``topology_every_s`` seconds for late subscribers.
"""

from __future__ import annotations

import time
from typing import Any

from facerig import FacerigError, Frame, Sink
from facerig.wire import stream


class ZMQPubSink(Sink):
    name = "zmq"
    flag = "--zmq-out"

    def _open(self) -> None:
        import zmq

        self._zmq = zmq
        self._ctx = zmq.Context.instance()
        self._sock: Any = self._ctx.socket(zmq.PUB)
        self._sock.setsockopt(zmq.SNDHWM, int(self.options.get("sndhwm", 2)))
        self._sock.setsockopt(zmq.LINGER, 0)
        try:
            self._sock.bind(self.endpoint)
        except zmq.ZMQError as exc:
            self._sock.close(0)
            raise FacerigError(f"cannot bind the frame stream to {self.endpoint} ({exc}); "
                               f"choose another with {self.flag}") from None
        self.bound_endpoint = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self._topology_every = float(self.options.get("topology_every_s", 2.0))
        self._topology = stream.encode_topology(self.topology.triangles, self.topology.uvs)
        self._last_topology = 0.0
        self._send_topology()

    def _send_topology(self) -> None:
        try:
            self._sock.send_multipart(self._topology, flags=self._zmq.NOBLOCK, copy=False)
        except self._zmq.Again:
            pass
        self._last_topology = time.monotonic()

    def _idle(self) -> None:
        if time.monotonic() - self._last_topology >= self._topology_every:
            self._send_topology()

    def _send(self, frame: Frame) -> bool:
        zmq = self._zmq
        self._idle()
        args = (frame.seq, frame.t, frame.latents, frame.control_seq, frame.control_t)
        ok = True
        for parts in (stream.encode_frame(frame.pixels, *args), stream.encode_mesh(frame.vertices, *args)):
            try:
                self._sock.send_multipart(parts, flags=zmq.NOBLOCK, copy=False)
            except zmq.Again:
                ok = False
        return ok

    def _close(self) -> None:
        sock = getattr(self, "_sock", None)
        if sock is not None:
            sock.close(0)
