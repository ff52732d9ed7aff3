"""Log output that never blocks the thread that logs (issue 15: real-time code never blocks on a consumer).

A ``facerig serve`` whose stderr is a pipe nobody reads (a launcher that only reads it on failure, a
full terminal buffer, a stalled log shipper) used to block its render loop the first time it logged once
the pipe's 64 KB were full: about 650 s of status lines.  Here every thread hands its records to a
bounded queue without waiting; one writer thread does the blocking ``write``.  A record that finds the
queue full is dropped and counted, and once the writer can write again it says how many were lost.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
from typing import IO

QUEUE_RECORDS = 256  # a start-up's worth of lines; past that a stuck stderr costs lines, not frames
_STOP = object()


class _Handler(logging.Handler):
    """Formats on the caller's thread (so the record needs nothing later), enqueues without waiting."""

    def __init__(self, q: queue.Queue[object]) -> None:
        super().__init__()
        self.queue = q
        self.dropped = 0
        self._drop_lock = threading.Lock()

    def emit(self, record: logging.LogRecord) -> None:
        try:
            line = self.format(record)
        except Exception:  # noqa: BLE001 - a bad format string must not reach the caller
            self.handleError(record)
            return
        try:
            self.queue.put_nowait(line)
        except queue.Full:
            with self._drop_lock:
                self.dropped += 1

    def take_dropped(self) -> int:
        with self._drop_lock:
            n, self.dropped = self.dropped, 0
        return n


class LogOutput:
    """The root logger's output while a command runs: ``start`` installs it, ``stop`` drains and removes it."""

    def __init__(self, stream: IO[str] | None = None, level: int = logging.INFO, fmt: str = "%(message)s",
                 records: int = QUEUE_RECORDS) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self._queue: queue.Queue[object] = queue.Queue(maxsize=records)
        self.handler = _Handler(self._queue)
        self.handler.setFormatter(logging.Formatter(fmt))
        self.level = level
        self._writer = threading.Thread(target=self._write_loop, name="facerig-log", daemon=True)

    @property
    def dropped(self) -> int:
        """Lines dropped since the writer last reported drops (it reports them before its next line)."""
        return self.handler.dropped

    @property
    def pending(self) -> int:
        """Lines queued, not yet written."""
        return self._queue.qsize()

    def start(self) -> LogOutput:
        root = logging.getLogger()
        root.setLevel(self.level)
        root.addHandler(self.handler)
        self._writer.start()
        return self

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text + "\n")
            self.stream.flush()
        except (OSError, ValueError):  # stderr closed or gone: nothing left to tell
            pass

    def _write_loop(self) -> None:
        while True:
            item = self._queue.get()
            lost = self.handler.take_dropped()
            if lost:
                self._write(f"facerig: {lost} log line(s) dropped: the log output (stderr) was not being read")
            if item is _STOP:
                return
            self._write(str(item))

    def stop(self, timeout: float = 2.0) -> None:
        """Remove the handler, write what is queued (for at most ``timeout`` s: stderr may never drain)."""
        logging.getLogger().removeHandler(self.handler)
        if not self._writer.is_alive():
            return
        try:
            self._queue.put(_STOP, timeout=timeout)
        except queue.Full:
            return
        self._writer.join(timeout)
