"""Base class of outputs.  It owns the bounded queue, the worker thread and the drop counters.

The render loop calls :meth:`Sink.put`, which never blocks: when the queue is full the oldest frame is
dropped and counted, so a slow consumer costs that consumer frames and nobody else time.  Plugins fill in
``_open`` (called in the caller's thread so bind errors surface at start), ``_send`` and ``_close``.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from facerig.errors import FacerigError
from facerig.infra.backoff import Backoff

log = logging.getLogger(__name__)


class SinkUnavailable(FacerigError):
    """Raised by ``_open`` of an optional output whose runtime is absent (no NDI library, no v4l2loopback
    device): the server logs the message as one line, leaves that output off and serves on."""


@dataclass(frozen=True, eq=False)
class Topology:
    """What does not change from frame to frame: triangles (T, 3) int32 and UVs (V, 2) float32."""

    triangles: np.ndarray
    uvs: np.ndarray


@dataclass(frozen=True, eq=False)
class Frame:
    """One finished frame: pixels and mesh, and the control values it was made from."""

    seq: int
    t: float  # Unix time when the frame was finished
    pixels: np.ndarray  # (H, W, 3) uint8, top row first
    vertices: np.ndarray  # (V, 3) float32, head mesh units
    latents: Mapping[str, tuple[float, ...]]
    control_seq: int
    control_t: float
    head: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the head pose it was rendered with: yaw, pitch, roll (deg)

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])


class Sink(ABC):
    """An output with its own thread and a bounded queue in front of it (drop oldest, counted)."""

    name: ClassVar[str]
    flag: ClassVar[str] = ""

    def __init__(
        self,
        endpoint: str,
        topology: Topology,
        queue_size: int = 2,
        options: Mapping[str, Any] | None = None,
    ) -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be at least 1")
        self.endpoint = endpoint
        self.topology = topology
        self.options = dict(options or {})
        self._queue: collections.deque[Frame] = collections.deque()
        self._queue_size = queue_size
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self.dropped = 0  # frames dropped from the queue because the sink fell behind
        self.sent = 0
        self.send_dropped = 0  # frames the transport itself refused (e.g. a subscriber at its HWM)
        self.send_errors = 0  # of those, the frames whose send raised
        self.thread_restarts = 0  # times the sink's thread died and was started again
        # How long each of the last sends took (ms), through the transport's own send call: the cost of
        # publishing, which runs here, beside the render loop (``facerig bench`` reports it as publish_ms).
        self.send_ms: collections.deque[float] = collections.deque(maxlen=1000)

    @abstractmethod
    def _open(self) -> None:
        """Bind / open.  Raise FacerigError with a clear message on failure."""

    @abstractmethod
    def _send(self, frame: Frame) -> bool:
        """Deliver one frame; return False when the transport dropped it."""

    def _close(self) -> None:
        """Release what ``_open`` took."""

    def _idle(self) -> None:
        """Called about every 0.5 s when no frame came (periodic announcements)."""

    def start(self) -> None:
        self._open()
        self._thread = threading.Thread(target=self._guard, name=f"facerig-sink-{self.name}", daemon=True)
        self._thread.start()

    def _guard(self) -> None:
        """Run the worker; one that dies (of what the per-frame catch does not take: a plugin's
        ``sys.exit``, an error in ``_idle``'s own bookkeeping) is started again after a :class:`Backoff`
        and counted as ``thread_restarts``, so the sink comes back instead of silently sending nothing."""
        backoff = Backoff()
        while True:
            backoff.started()
            try:
                self._worker()
                return  # stopped
            except BaseException:  # noqa: BLE001 - logged and restarted; the show goes on
                self.thread_restarts += 1
                delay = backoff.next()
                log.exception("sink %s: its thread died; starting it again in %.1f s", self.name, delay)
            with self._cond:
                if self._cond.wait_for(lambda: self._stopping, delay):
                    return

    def put(self, frame: Frame) -> None:
        """Queue a frame without blocking; when full, the oldest queued frame is dropped and counted."""
        with self._cond:
            if len(self._queue) >= self._queue_size:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(frame)
            self._cond.notify()

    def _worker(self) -> None:
        while True:
            with self._cond:
                if not self._queue and not self._stopping:
                    self._cond.wait(0.5)
                if self._stopping and not self._queue:
                    return
                frame = self._queue.popleft() if self._queue else None
            try:
                if frame is None:
                    self._idle()
                    continue
                t0 = time.perf_counter()
                ok = self._send(frame)
                self.send_ms.append((time.perf_counter() - t0) * 1e3)
                if ok:
                    self.sent += 1
                else:
                    self.send_dropped += 1
            except Exception as exc:  # noqa: BLE001 - a failing consumer is counted, the loop goes on
                self.send_dropped += 1
                self.send_errors += 1
                if self.send_errors <= 3 or self.send_errors % 1000 == 0:  # not a traceback 30 times a second
                    log.exception("sink %s failed to send a frame (%d so far): %s", self.name, self.send_errors, exc)

    def stop(self, timeout: float = 1.0) -> None:
        with self._cond:
            self._stopping = True
            self._queue.clear()
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
        self._close()

    def stats(self) -> dict[str, int]:
        return {"sent": self.sent, "dropped": self.dropped + self.send_dropped,
                "queue_dropped": self.dropped, "send_dropped": self.send_dropped, "send_errors": self.send_errors,
                "thread_restarts": self.thread_restarts}
