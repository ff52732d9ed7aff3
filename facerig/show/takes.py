"""Takes: every rendered frame's latents, and the controls behind them, written as a parameter track.

``takes/NAME.jsonl`` is a header line ``{"format": "facerig-take", "version": 1, "start": unix_time,
...}`` and then one line per rendered frame: ``{"t": seconds from the start, REGION: [latents], ...,
"controls": [what was applied since the previous frame]}`` (``"tc"`` too, the MIDI Time Code in seconds,
when one is running).  :func:`facerig.wire.track.read_track` reads it like any track (it skips the
header and keeps ``controls`` aside), so a take plays as a clip and renders offline.

The render thread only puts a row into a bounded queue (:meth:`TakeWriter.put`, never blocking; a full
queue drops the row and counts it).  A writer thread serialises each row and hands the whole line to the
kernel with one ``write`` on an unbuffered file descriptor: nothing sits in a process buffer, so a killed
server loses at most the rows still queued (in practice the last frame) and never leaves half a line
(a short write, as on a full disk, is cut back to the last whole line).  A folder that cannot be
written (read-only, full, gone) is logged once and counted; the show goes on.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import queue
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from facerig.control.state import ControlEvent

log = logging.getLogger(__name__)

TAKE_FORMAT = "facerig-take"
TAKE_VERSION = 1
QUEUE_ROWS = 256  # ~8 s at 30 fps of a disk that stalls before rows are dropped
_STOP = object()


def open_exclusive(path: Path) -> int:
    """A new file only: a take never appends to, or overwrites, another."""
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)


class TakeWriter:
    """One take being recorded: a bounded queue and a writer thread (``facerig-take``).

    ``opener(path) -> fd`` creates the file (tests substitute one that fails like a full disk).
    Counters: ``queued`` (rows the render thread handed in), ``written`` (lines the kernel has),
    ``dropped`` (queue full), ``failed`` (rows that could not be written), ``errors`` (write errors).
    """

    def __init__(self, folder: Path, name: str, header: Mapping[str, Any], queue_rows: int = QUEUE_ROWS,
                 opener: Callable[[Path], int] = open_exclusive) -> None:
        self.folder = folder
        self.name = name
        self.header = dict(header)
        self._opener = opener
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_rows)
        self._lock = threading.Lock()
        self.queued = self.written = self.dropped = self.failed = self.errors = 0
        self.error: str | None = None
        self.closed = False
        self._thread = threading.Thread(target=self._run, name="facerig-take", daemon=True)

    @property
    def path(self) -> Path:
        return self.folder / f"{self.name}.jsonl"

    def start(self) -> None:
        self._thread.start()

    def put(self, row: dict[str, Any]) -> None:
        """Queue one frame's row; never waits (a full queue drops it, counted)."""
        try:
            self._queue.put_nowait(row)
        except queue.Full:
            with self._lock:
                self.dropped += 1
            return
        with self._lock:
            self.queued += 1

    def stop(self) -> None:
        """Ask the writer to finish the queued rows and close the file; returns at once."""
        while True:
            try:
                self._queue.put_nowait(_STOP)
                return
            except queue.Full:  # make room: the stop matters more than one more row
                try:
                    self._queue.get_nowait()
                    with self._lock:
                        self.dropped += 1
                        self.queued -= 1
                except queue.Empty:
                    pass

    def join(self, timeout: float | None = None) -> bool:
        if self._thread.is_alive():
            self._thread.join(timeout)
        return not self._thread.is_alive()

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"take": self.name, "file": str(self.path), "frames": self.queued, "written": self.written,
                    "dropped": self.dropped, "failed": self.failed, "error": self.error, "closed": self.closed}

    # -- the writer thread --------------------------------------------------------------------------------
    def _fail(self, what: str, exc: OSError) -> None:
        with self._lock:
            self.errors += 1
            first = self.error is None
            self.error = f"{what}: {exc.strerror or exc}"
        if first:
            log.error("take %s: cannot %s %s (%s); the show goes on, frames that cannot be written are counted",
                      self.name, what, self.path, exc.strerror or exc)

    def _create(self) -> int | None:
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            self._fail("create the folder for", e)
            return None
        base, n = self.name, 1
        while True:
            try:
                return self._opener(self.path)
            except FileExistsError:  # made by someone else since the show listed takes/: next suffix
                n += 1
                with self._lock:
                    self.name = f"{base}-{n}"
            except OSError as e:
                self._fail("create", e)
                return None

    def _write_line(self, fd: int, data: bytes, offset: int) -> bool:
        done = 0
        try:
            while done < len(data):
                done += os.write(fd, data[done:])
            return True
        except OSError as e:
            self._fail("write to", e)
            if done:
                try:  # never leave half a line behind: a reader would stop at it
                    os.ftruncate(fd, offset)
                    os.lseek(fd, offset, os.SEEK_SET)
                except OSError:
                    pass
            return False

    def _run(self) -> None:
        fd = self._create()
        offset = 0
        if fd is not None:
            head = {"format": TAKE_FORMAT, "version": TAKE_VERSION, **self.header, "name": self.name}
            data = (json.dumps(head) + "\n").encode()
            if self._write_line(fd, data, offset):
                offset += len(data)
                log.info("take %s: recording to %s", self.name, self.path)
            else:
                os.close(fd)
                fd = None
        try:
            while True:
                row = self._queue.get()
                if row is _STOP:
                    break
                if fd is None:
                    with self._lock:
                        self.failed += 1
                    continue
                try:
                    data = (json.dumps(row, allow_nan=False, default=_plain) + "\n").encode()
                except (TypeError, ValueError) as e:  # a value that is not JSON: skip the row, keep the take
                    log.debug("take %s: row not written (%s)", self.name, e)
                    with self._lock:
                        self.failed += 1
                    continue
                if self._write_line(fd, data, offset):
                    offset += len(data)
                    with self._lock:
                        self.written += 1
                else:
                    with self._lock:
                        self.failed += 1
        finally:
            if fd is not None:
                try:
                    os.fsync(fd)
                except OSError as e:
                    if e.errno not in (errno.EINVAL, errno.EROFS):
                        self._fail("sync", e)
                os.close(fd)
            with self._lock:
                self.closed = True
            s = self.stats()
            log.info("take %s: closed, %d frames written%s", self.name, s["written"],
                     "".join(f", {s[k]} {k}" for k in ("dropped", "failed") if s[k]))


def _plain(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON")


def describe_event(event: ControlEvent, at: float | None) -> dict[str, Any]:
    """A control event as a take records it: its source, the axes it set, and its own seq and t."""
    out: dict[str, Any] = {"source": event.source, "axes": [[r, a, v] for r, a, v in event.axes]}
    if event.seq is not None:
        out["seq"] = event.seq
    if event.t is not None:
        out["t"] = event.t
    if at is not None:
        out["at"] = at
    return out


class ControlTap:
    """The control state as controllers see it, noting what they apply for the take being recorded.

    Everything is passed on to the real target; ``note(what, at)`` is called after it applied, with the
    event or a small dict (it must be cheap: it runs on the controller's thread).
    """

    def __init__(self, target: Any, note: Callable[[ControlEvent | dict[str, Any], float | None], None]) -> None:
        self._target = target
        self._note = note

    @property
    def region_dims(self) -> dict[str, int]:
        return self._target.region_dims

    def apply(self, event: ControlEvent, at: float | None = None) -> None:
        self._target.apply(event, at)
        self._note(event, at)

    def set_smoothing(self, time_constant: float) -> None:
        self._target.set_smoothing(time_constant)
        self._note({"source": "control", "smoothing": time_constant}, None)

    def set_priority(self, source: str) -> None:
        self._target.set_priority(source)
        self._note({"source": "control", "priority": source}, None)

    def __getattr__(self, name: str) -> Any:  # anything else a controller may read (mixer status, ...)
        return getattr(self._target, name)
