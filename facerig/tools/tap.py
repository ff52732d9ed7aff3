"""``facerig tap``: subscribe to the frame, jpeg or mesh stream, save PNG, JPEG or OBJ, print rate and latency.

``missed`` counts the gaps in the header's ``seq``: the frames this subscriber did not get (a PUB
socket drops silently at a slow subscriber's high-water mark; only the subscriber can see it).
Latency is the control-to-frame time: for each frame whose ``control_seq`` differs from the previous
frame's, the receive time minus ``control_t`` (the control message's own ``t``, else when facerig
received it).  Both ends use this machine's clock, so it is meaningful on one host.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facerig.errors import FacerigError
from facerig.wire import stream

log = logging.getLogger(__name__)

TOPICS = ("frame", "jpeg", "mesh")


@dataclass
class TapResult:
    frames: int = 0
    missed: int = 0  # gaps in seq
    bad: int = 0  # messages that did not follow the stream format
    elapsed_s: float = 0.0
    latencies_ms: list[float] = field(default_factory=list)
    saved: list[Path] = field(default_factory=list)
    payload_bytes: int = 0  # jpeg: the encoded images' sizes, summed

    @property
    def fps(self) -> float:
        return (self.frames - 1) / self.elapsed_s if self.frames > 1 and self.elapsed_s > 0 else 0.0

    def summary(self) -> str:
        lat = (f"latency p50 {np.percentile(self.latencies_ms, 50):.1f} ms, "
               f"p99 {np.percentile(self.latencies_ms, 99):.1f} ms ({len(self.latencies_ms)} control changes)"
               if self.latencies_ms else "latency - (no control change seen)")
        size = f", {self.payload_bytes / self.frames / 1024:.1f} KB per frame" if self.payload_bytes else ""
        return f"{self.frames} frames, {self.fps:.1f} fps{size}, {lat}, missed {self.missed}, bad {self.bad}"


def tap(
    endpoint: str = "tcp://127.0.0.1:5556",
    topic: str = "frame",
    frames: int | None = None,
    out: Path | None = None,
    timeout: float = 10.0,
    report: Callable[[str], None] | None = None,
    stop: Callable[[], bool] = lambda: False,
    curve: tuple[Path, Path] | None = None,
) -> TapResult:
    """Receive ``frames`` messages of ``topic`` (forever when None); raise FacerigError on a silent stream.
    ``curve``: (the server's public key file, this client's secret key file) for a stream that speaks CURVE."""
    import zmq
    from PIL import Image

    if topic not in TOPICS:
        raise FacerigError(f"--topic must be one of {', '.join(TOPICS)}, not {topic!r}")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, 64)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SUBSCRIBE, topic.encode())
    if curve is not None:
        from facerig.wire.curve import connect_curve

        try:
            connect_curve(sock, *curve)
        except FacerigError:
            sock.close(0)
            raise
    if topic == "mesh" and out is not None:
        sock.setsockopt(zmq.SUBSCRIBE, stream.TOPOLOGY)
    try:
        sock.connect(endpoint)
    except zmq.ZMQError as exc:
        sock.close(0)
        raise FacerigError(f"cannot connect to {endpoint}: {exc}") from None
    res = TapResult()
    topology: stream.Message | None = None
    pending: list[stream.Message] = []  # at most one mesh, waiting for the topology
    last_seq = last_control = None
    start = last_report = time.monotonic()
    first_at = None
    count_at_report = 0
    try:
        while frames is None or res.frames < frames:
            if stop():
                break
            if not sock.poll(100):
                if first_at is None and time.monotonic() - start > timeout:
                    raise FacerigError(f"no {topic} from {endpoint} within {timeout:g} s (is facerig serve running?)")
                continue
            parts = sock.recv_multipart(copy=True)
            received = time.time()
            try:
                msg = stream.decode(parts)
            except stream.WireError as exc:
                res.bad += 1
                log.warning("bad message: %s", exc)
                continue
            if msg.topic == stream.TOPOLOGY:
                topology = msg
                if not pending:
                    continue
                msg = pending.pop()  # the mesh that waited for it is handled now, like any other
            elif msg.topic == stream.MESH and out is not None and topology is None:
                # A mesh cannot be saved without its topology (the server sends it as soon as it sees this
                # subscription, and every few seconds): keep the newest and wait, up to the timeout.
                pending[:] = [msg]
                if time.monotonic() - start > timeout:
                    raise FacerigError(f"no topology from {endpoint} within {timeout:g} s: meshes cannot be saved")
                continue
            h = msg.header
            now = time.monotonic()
            first_at = first_at or now
            if last_seq is not None and h["seq"] > last_seq + 1:
                res.missed += h["seq"] - last_seq - 1
            last_seq = h["seq"]
            if last_control is not None and h["control_seq"] != last_control:
                res.latencies_ms.append(max(0.0, received - h["control_t"]) * 1e3)
            last_control = h["control_seq"]
            res.frames += 1
            res.payload_bytes += len(msg.jpeg or b"")
            res.elapsed_s = now - first_at
            if out is not None:
                res.saved.append(_save(msg, out, topology, Image))
            if report is not None and now - last_report >= 1.0:
                rate = (res.frames - count_at_report) / (now - last_report)
                lat = f"{res.latencies_ms[-1]:.1f} ms" if res.latencies_ms else "-"
                report(f"tap: {rate:.1f} fps, last latency {lat}, missed {res.missed}")
                last_report, count_at_report = now, res.frames
    finally:
        sock.close(0)
    return res


def _save(msg: stream.Message, out: Path | None, topology: stream.Message | None, Image) -> Path:
    seq = msg.header["seq"]
    if msg.jpeg is not None:
        path = out / f"frame_{seq:06d}.jpg"
        path.write_bytes(msg.jpeg)  # as sent: no re-encode
    elif msg.topic == stream.FRAME:
        path = out / f"frame_{seq:06d}.png"
        Image.fromarray(np.ascontiguousarray(msg.pixels[..., :3])).save(path)
    else:
        path = out / f"mesh_{seq:06d}.obj"
        from facerig.geom.objfile import write_obj

        write_obj(path, msg.vertices, topology.triangles, topology.uvs)
    return path
