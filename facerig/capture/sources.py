"""Frame sources of the live capture path: a camera, a video file, a ZeroMQ frame stream.

Each source runs :meth:`FrameSource.run` in a reader thread of the capture process and keeps only the
newest frame (:meth:`FrameSource.newest`); a frame replaced before the pipeline took it is counted as
``dropped``, so the pipeline always works on the newest frame and never on a backlog.

- A camera (``/dev/videoN`` or an index ``N``): V4L2 through PyAV, else OpenCV.  A camera that is
  missing, or fails mid-show (unplugged), is reopened with exponential backoff (``reopens``,
  ``source_errors``); the frame stamp is the time the frame was read.
- A video file: decoded with PyAV at its own rate (each frame is handed over at its presentation time,
  which is its stamp, as a camera would deliver it); with ``loop`` it starts again at its end, else the
  source ends (``ended``).  A file that cannot be read is retried with backoff like a camera.
- A ZeroMQ frame stream ``tcp://...`` in facerig's own format (SPEC §5b; another ``facerig serve``'s PUB):
  facerig connects to it and subscribes to ``frame``; the stamp is the header's ``t`` (the sender's
  finish time) when it is within a few seconds of this clock, else the receive time.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

BACKOFF_S = (0.25, 0.5, 1.0, 2.0, 4.0)  # reopen delays; the last repeats
STAMP_SKEW_S = 5.0  # a ZeroMQ header's t further than this from our clock is not trusted


@dataclass(frozen=True, eq=False)
class FrameItem:
    seq: int
    t: float  # capture stamp, Unix seconds
    rgb: np.ndarray  # (H, W, 3) uint8
    decode_ms: float


def _fit(rgb: np.ndarray, max_size: int) -> np.ndarray:
    """Scale a frame down so that its longer side is at most ``max_size``."""
    h, w = rgb.shape[:2]
    if max(h, w) <= max_size:
        return rgb
    import cv2

    s = max_size / max(h, w)
    return cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


class FrameSource:
    """The newest-frame slot and the counters; subclasses implement :meth:`_loop`."""

    kind = "source"

    def __init__(self, target: str, max_size: int = 640) -> None:
        self.target = target
        self.max_size = max_size
        self._cond = threading.Condition()
        self._item: FrameItem | None = None
        self._taken = True
        self._seq = 0
        self.counts = {"frames": 0, "dropped": 0, "reopens": 0, "source_errors": 0}
        self.state = "opening"
        self.ended = False

    def offer(self, rgb: np.ndarray, t: float, decode_ms: float) -> None:
        with self._cond:
            if not self._taken:
                self.counts["dropped"] += 1
            self._item = FrameItem(self._seq, t, np.ascontiguousarray(rgb[..., :3]), decode_ms)
            self._seq += 1
            self._taken = False
            self.counts["frames"] += 1
            self._cond.notify_all()

    def newest(self, after: int = -1, timeout: float = 0.1) -> FrameItem | None:
        """The newest frame with a seq above ``after``, waiting up to ``timeout``; None when there is none."""
        with self._cond:
            if self._item is None or self._item.seq <= after:
                self._cond.wait(timeout)
            item = self._item
            if item is None or item.seq <= after:
                return None
            self._taken = True
            return item

    def stats(self) -> dict[str, Any]:
        with self._cond:
            return {**self.counts, "state": self.state, "kind": self.kind}

    def error(self, what: str, exc: BaseException | str) -> None:
        self.counts["source_errors"] += 1
        if self.counts["source_errors"] <= 3 or self.counts["source_errors"] % 100 == 0:
            log.warning("capture %s %s: %s (%d so far); retrying", self.kind, self.target, what,
                        self.counts["source_errors"])
        else:
            log.debug("capture %s %s: %s: %s", self.kind, self.target, what, exc)

    def run(self, stop: Any) -> None:
        """Read until ``stop`` (a threading or multiprocessing Event) is set, reopening with backoff."""
        failures = 0
        while not stop.is_set():
            opened_at = time.monotonic()
            try:
                self._loop(stop)
                if self.ended:
                    self.state = "ended"
                    return
            except Exception as exc:  # noqa: BLE001 - a source that fails is reopened, never fatal
                self.state = "waiting"
                self.error(f"{type(exc).__name__}: {exc}", exc)
            if stop.is_set():
                return
            failures = 0 if time.monotonic() - opened_at > 10.0 else failures + 1
            self.counts["reopens"] += 1
            stop.wait(BACKOFF_S[min(max(failures - 1, 0), len(BACKOFF_S) - 1)])

    def _loop(self, stop: Any) -> None:
        raise NotImplementedError


class VideoFileSource(FrameSource):
    """A video file at its own rate (PyAV), optionally looped."""

    kind = "file"

    def __init__(self, target: str, loop: bool = False, max_size: int = 640) -> None:
        super().__init__(target, max_size)
        self.loop = loop

    def _loop(self, stop: Any) -> None:
        from facerig.capture.video import require_av

        av = require_av()
        path = Path(self.target)
        if not path.is_file():
            raise FileNotFoundError(f"no such video file {path}")
        while not stop.is_set():
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                start = time.time()
                self.state = "playing"
                first_pts = None
                n = 0
                it = container.decode(stream)
                while not stop.is_set():
                    t0 = time.perf_counter()
                    try:
                        frame = next(it)
                    except StopIteration:
                        break
                    rgb = _fit(frame.to_ndarray(format="rgb24"), self.max_size)
                    ms = (time.perf_counter() - t0) * 1e3
                    if frame.pts is not None and frame.time_base is not None:
                        pts = float(frame.pts * frame.time_base)
                        first_pts = pts if first_pts is None else first_pts
                        due = start + pts - first_pts
                    else:
                        rate = float(stream.average_rate or 25)
                        due = start + n / rate
                    n += 1
                    wait = due - time.time()
                    if wait > 0 and stop.wait(wait):
                        return
                    self.offer(rgb, due, ms)  # stamped with its presentation time, as a camera stamps its frames
            if not self.loop:
                self.ended = True
                return


class CameraSource(FrameSource):
    """A V4L2 camera through PyAV, else OpenCV; the stamp is the read time."""

    kind = "camera"

    def __init__(self, target: str, max_size: int = 640) -> None:
        super().__init__(target, max_size)
        self.device = f"/dev/video{target}" if target.isdigit() else target

    def _loop(self, stop: Any) -> None:
        try:
            self._loop_av(stop)
        except ImportError:
            self._loop_cv2(stop)

    def _loop_av(self, stop: Any) -> None:
        import av

        if not Path(self.device).exists():
            raise FileNotFoundError(f"no camera at {self.device}")
        with av.open(self.device, format="v4l2", options={"framerate": "30"}) as container:
            stream = container.streams.video[0]
            self.state = "streaming"
            t0 = time.perf_counter()
            for frame in container.decode(stream):
                if stop.is_set():
                    return
                now = time.time()
                rgb = _fit(frame.to_ndarray(format="rgb24"), self.max_size)
                self.offer(rgb, now, (time.perf_counter() - t0) * 1e3)
                t0 = time.perf_counter()
        raise OSError("the camera stream ended")

    def _loop_cv2(self, stop: Any) -> None:
        import cv2

        cap = cv2.VideoCapture(int(self.target) if self.target.isdigit() else self.device)
        try:
            if not cap.isOpened():
                raise OSError(f"OpenCV cannot open {self.device}")
            self.state = "streaming"
            while not stop.is_set():
                t0 = time.perf_counter()
                ok, bgr = cap.read()
                if not ok:
                    raise OSError("the camera gave no frame")
                now = time.time()
                rgb = _fit(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.max_size)
                self.offer(rgb, now, (time.perf_counter() - t0) * 1e3)
        finally:
            cap.release()


class ZMQFrameSource(FrameSource):
    """Another facerig's frame stream (SPEC §5b): SUB, connected, ``frame`` topic, newest frame wins."""

    kind = "zmq"

    def __init__(self, target: str, max_size: int = 640, curve: tuple[str, str] | None = None) -> None:
        super().__init__(target, max_size)
        self.curve = curve  # (the stream's server.key, this client's NAME.key_secret): CURVE on

    def _loop(self, stop: Any) -> None:
        import zmq

        from facerig.wire import stream as wire

        ctx = zmq.Context.instance()
        sock = ctx.socket(zmq.SUB)
        try:
            sock.setsockopt(zmq.RCVHWM, 2)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.SUBSCRIBE, wire.FRAME)
            if self.curve is not None:
                from facerig.wire.curve import connect_curve

                connect_curve(sock, *self.curve)
            sock.connect(self.target)
            self.state = "connected"
            while not stop.is_set():
                if not sock.poll(100):
                    continue
                parts = None
                while True:  # drain: only the newest message is decoded, the older ones are dropped
                    try:
                        newer = sock.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    if parts is not None:
                        self.counts["dropped"] += 1
                    parts = newer
                if parts is None:
                    continue
                t0 = time.perf_counter()
                now = time.time()
                try:
                    msg = wire.decode(parts, decode_jpeg=True)
                except wire.WireError as exc:
                    self.counts["bad_frames"] = self.counts.get("bad_frames", 0) + 1
                    log.debug("capture zmq: bad frame: %s", exc)
                    continue
                if msg.pixels is None:
                    continue
                rgb = _fit(np.asarray(msg.pixels)[..., :3], self.max_size)
                t = msg.header.get("t")
                stamp = float(t) if isinstance(t, int | float) and abs(float(t) - now) < STAMP_SKEW_S else now
                self.offer(rgb, stamp, (time.perf_counter() - t0) * 1e3)
        finally:
            sock.close(0)


def open_source(target: str, loop: bool = False, max_size: int = 640,
                curve: tuple[str, str] | None = None) -> FrameSource:
    """The source ``target`` names: ``tcp://``/``ipc://`` a ZeroMQ stream, ``/dev/...`` or a number a
    camera, anything else a video file.  ``curve`` (server key file, client secret key file) makes a ZeroMQ
    stream's connection a CURVE client's."""
    if target.startswith(("tcp://", "ipc://", "inproc://")):
        return ZMQFrameSource(target, max_size, curve)
    if target.isdigit() or target.startswith("/dev/"):
        return CameraSource(target, max_size)
    return VideoFileSource(target, loop=loop, max_size=max_size)


def describe(target: str) -> str:
    """What kind of source ``target`` is, for messages."""
    return open_source(target).kind
