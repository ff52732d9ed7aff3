"""ZeroMQ PUB of frames and meshes (SPEC §5b).

SNDHWM is kept small (default 2) so a stalled subscriber holds at most a couple of frames in libzmq;
``send`` uses NOBLOCK, so a subscriber at its high-water mark loses frames instead of slowing the
loop.  The socket is an XPUB in manual mode, which sees every subscription and applies it itself: a
new subscriber to ``mesh`` is subscribed to ``topology`` too and sent the topology before a mesh can
reach it (a mesh is useless without it), and the status counts the subscriptions per topic.  Topology
also goes out at start and every ``topology_every_s`` seconds.  The ``jpeg`` topic (the frames as JPEG
at ``jpeg_quality``) is encoded only while a subscription matches it, so nobody pays for it unasked;
the status counts the frames encoded and the frames skipped for want of a subscriber, and the cost.
What a PUB socket cannot tell: which subscriber missed which frame (libzmq drops silently at a
subscriber's high-water mark); the frame header's ``seq`` shows gaps to the consumer.
"""

from __future__ import annotations

import collections
import time
from typing import Any

import numpy as np

from facerig import FacerigError, Frame, Sink
from facerig.wire import stream
from facerig.wire.curve import CurveOptions, serve_curve


class ZMQPubSink(Sink):
    name = "zmq"
    flag = "--zmq-out"

    def _open(self) -> None:
        import zmq

        self._zmq = zmq
        self._ctx = zmq.Context.instance()
        self._sock: Any = self._ctx.socket(zmq.XPUB)
        self._sock.setsockopt(zmq.XPUB_VERBOSER, 1)  # every (un)subscription, not only a topic's first
        self._sock.setsockopt(zmq.XPUB_MANUAL, 1)  # ... and applied by _read_subscriptions, not by libzmq
        self._sock.setsockopt(zmq.SNDHWM, int(self.options.get("sndhwm", 2)))
        self._sock.setsockopt(zmq.LINGER, 0)
        try:
            self._auth = serve_curve(self._ctx, self._sock, CurveOptions.from_options(self.options))
        except FacerigError:
            self._sock.close(0)
            raise
        try:
            self._sock.bind(self.endpoint)
        except zmq.ZMQError as exc:
            self._sock.close(0)
            if self._auth is not None:
                self._auth.stop()
            raise FacerigError(f"cannot bind the frame stream to {self.endpoint} ({exc}); "
                               f"choose another with {self.flag}") from None
        self.bound_endpoint = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self._topology_every = float(self.options.get("topology_every_s", 2.0))
        self._topology = stream.encode_topology(self.topology.triangles, self.topology.uvs)
        self._last_topology = 0.0
        self.subscriptions: dict[str, int] = {}
        self._jpeg_quality = int(self.options.get("jpeg_quality", 85))
        self.jpeg_encoded = 0  # frames JPEG-encoded and sent on the jpeg topic
        self.jpeg_skipped = 0  # frames not encoded because no subscription matched the jpeg topic
        self.jpeg_ms: collections.deque[float] = collections.deque(maxlen=1000)  # encode time per frame
        self._send_topology()

    def _send_topology(self) -> None:
        try:
            self._sock.send_multipart(self._topology, flags=self._zmq.NOBLOCK, copy=False)
        except self._zmq.Again:
            pass
        self._last_topology = time.monotonic()

    def _read_subscriptions(self) -> None:
        """Apply the (un)subscriptions XPUB queued.  Manual mode applies each to the subscriber that sent it
        (the last one read), so a new mesh subscriber is given the topology topic as well and the topology
        is sent at once: it is queued for that subscriber before any mesh can be."""
        zmq = self._zmq
        while True:
            try:
                msg = self._sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            if not msg or msg[0] not in (0, 1):
                continue
            subscribe, topic = msg[0] == 1, bytes(msg[1:])
            self._sock.setsockopt(zmq.SUBSCRIBE if subscribe else zmq.UNSUBSCRIBE, topic)
            name = topic.decode("utf-8", "replace")
            self.subscriptions[name] = max(0, self.subscriptions.get(name, 0) + (1 if subscribe else -1))
            if subscribe and (stream.TOPOLOGY.startswith(topic) or stream.MESH.startswith(topic)):
                if not stream.TOPOLOGY.startswith(topic):
                    self._sock.setsockopt(zmq.SUBSCRIBE, stream.TOPOLOGY)  # its local filter decides
                self._send_topology()

    def _idle(self) -> None:
        self._read_subscriptions()
        if time.monotonic() - self._last_topology >= self._topology_every:
            self._send_topology()

    def jpeg_wanted(self) -> bool:
        """Whether a subscription matches the jpeg topic (ZeroMQ matches prefixes: "" and "jp" do too)."""
        subs = dict(self.subscriptions)  # a copy: stats() and tests call this from other threads
        return any(n > 0 and stream.JPEG.decode().startswith(topic) for topic, n in subs.items())

    def stats(self) -> dict[str, Any]:
        subs = {k: v for k, v in dict(getattr(self, "subscriptions", {})).items() if v}  # copy: the worker writes
        ms = list(getattr(self, "jpeg_ms", ()))
        jpeg = {"encoded": getattr(self, "jpeg_encoded", 0), "skipped": getattr(self, "jpeg_skipped", 0),
                "encode_ms_p50": round(float(np.median(ms)), 2) if ms else None}
        # What the counts can and cannot say: "dropped" is this sink's own queue (and a send refused, which
        # a PUB socket never does); a subscriber at its high-water mark loses frames inside libzmq without
        # telling the sender, so the status says so instead of implying 0 (a consumer sees gaps in "seq").
        return {**super().stats(), "subscriptions": subs, "jpeg": jpeg, "subscriber_drops": "not visible to a PUB socket"}

    def _send(self, frame: Frame) -> bool:
        zmq = self._zmq
        self._idle()
        args = (frame.seq, frame.t, frame.latents, frame.control_seq, frame.control_t)
        ok = True
        messages = [stream.encode_frame(frame.pixels, *args, head=frame.head),
                    stream.encode_mesh(frame.vertices, *args, head=frame.head)]
        if self.jpeg_wanted():
            t0 = time.perf_counter()
            messages.append(stream.encode_jpeg(frame.pixels, *args, quality=self._jpeg_quality, head=frame.head))
            self.jpeg_ms.append((time.perf_counter() - t0) * 1e3)
            self.jpeg_encoded += 1
        else:
            self.jpeg_skipped += 1
        for parts in messages:
            try:
                self._sock.send_multipart(parts, flags=zmq.NOBLOCK, copy=False)
            except zmq.Again:
                ok = False
        return ok

    def _close(self) -> None:
        sock = getattr(self, "_sock", None)
        if sock is not None:
            sock.close(0)
        auth = getattr(self, "_auth", None)
        if auth is not None:
            auth.stop()
