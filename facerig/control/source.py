"""Base class of control sources.  It owns the thread, the lifecycle and the counters.

A controller knows two things only: the control-event type and the write interface of the control
state (:class:`ControlTarget`).  Plugins fill in ``_open`` (bind sockets; raise on failure so the user
sees it at start), ``_run`` (the receive loop, which must return soon after ``stopping`` is set) and
``_close``.  Bad input is counted with :meth:`count_bad`, never raised.
"""

from __future__ import annotations

import logging
import socket
import struct
import sys
import threading
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

from facerig.control.state import ControlEvent
from facerig.errors import FacerigError
from facerig.infra.backoff import Backoff

log = logging.getLogger(__name__)


class ControlTarget(Protocol):
    """The part of the control state a controller may use."""

    @property
    def region_dims(self) -> dict[str, int]: ...

    def apply(self, event: ControlEvent, at: float | None = None) -> None: ...

    def set_smoothing(self, time_constant: float) -> None: ...

    def set_priority(self, source: str) -> None: ...


class ShowError(ValueError):
    """A show command that cannot be carried out (unknown preset, clip or cue; a bad name; a take that
    cannot be written).  ``reason`` is the counter a controller drops it under; the show goes on."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class ShowTarget(Protocol):
    """What controllers may ask of the show folder (presets, clips, cues, takes; SPEC §5, issue 11).

    Every call returns at once (no file or clock waits on the caller's thread) and raises
    :class:`ShowError` for input it cannot act on.  ``velocity`` (0..1, from a MIDI pad) may scale a
    transition where the show's mapping asks for it.
    """

    def preset_recall(self, name: str, seconds: float | None = None, velocity: float | None = None) -> None: ...

    def preset_save(self, name: str) -> None: ...

    def clip_play(self, name: str, loop: bool | None = None, velocity: float | None = None) -> None: ...  # None: the clip's own

    def clip_stop(self) -> None: ...

    def clip_speed(self, speed: float) -> None: ...

    def record_start(self, name: str | None = None) -> str: ...

    def record_stop(self) -> None: ...

    def cue_go(self, number: str | None = None) -> None: ...  # None: the next cue

    def cue_stop(self, number: str | None = None) -> None: ...

    def cue_resume(self, number: str | None = None) -> None: ...

    def cue_load(self, number: str) -> None: ...

    def all_off(self) -> None: ...

    def reset(self) -> None: ...

    def timecode(self, seconds: float) -> None: ...  # MIDI Time Code: the show's timeline clock

    def names(self) -> dict[str, list[str]]: ...  # {"presets": [...], "clips": [...], "cues": [...]}


class ViewSource(Protocol):
    """What a control page shows besides the status (the web controller): the rendered frames and each
    region's manifold.  Every call returns without waiting on the render loop, except ``wait_frame``,
    which waits on the caller's own thread."""

    def regions(self) -> dict[str, dict[str, Any]]: ...  # name -> {"dims", "bounds": [[lo, hi], ...]}

    def wait_frame(self, after_seq: int, timeout: float) -> Any | None: ...  # a Frame newer than after_seq

    def manifold(self, region: str, axes: tuple[int, int], cells: int, view: tuple[float, float]) -> Any | None:
        """(cells, cells, h, w, 3) uint8 patches at the latents ``linspace(*view, cells)`` of ``axes`` (index
        [i, j]: axis 0 at i, axis 1 at j; other axes at 0); None while the region's grid is still being built."""


@dataclass(frozen=True)
class ControllerContext:
    target: ControlTarget
    status: Callable[[], dict[str, Any]] = field(default=lambda: {})
    show: ShowTarget | None = None  # None: no show folder; show commands are counted as unavailable
    view: ViewSource | None = None  # frames and manifolds for a page (None: a runtime without one)
    learn: Any = None  # facerig.control.midimap.LearnHub: MIDI learn asked for by another controller (a page)
    calibration: Any = None  # facerig.control.calibration.CalibrationHub: /facerig/calibrate for the capture source


#: Linux's socket option (include/uapi/asm-generic/socket.h: 40) when Python's socket module does not name it.
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
_CMSG_SPACE = socket.CMSG_SPACE(4) if hasattr(socket, "CMSG_SPACE") else 0


class Controller(ABC):
    """A source of control events running in its own named thread(s)."""

    name: ClassVar[str]
    #: The flag of ``facerig serve`` that sets this controller's endpoint, for messages.
    flag: ClassVar[str] = ""

    def __init__(self, endpoint: str, context: ControllerContext, options: Mapping[str, Any] | None = None):
        self.endpoint = endpoint
        self.context = context
        self.options = dict(options or {})
        self.stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._bad: Counter[str] = Counter()
        self._details: dict[str, str] = {}  # the first detail per bad reason (a receive process sends them on)
        self._kernel_drops: int | None = None  # SO_RXQ_OVFL's count, once a UDP socket reports it

    # -- hooks ------------------------------------------------------------------------------------
    @abstractmethod
    def _open(self) -> None:
        """Bind sockets / open ports.  Raise FacerigError with a clear message on failure."""

    @abstractmethod
    def _run(self) -> None:
        """The receive loop; return soon after ``self.stopping`` is set."""

    def _close(self) -> None:
        """Release what ``_open`` took."""

    def _extra_threads(self) -> list[Callable[[], None]]:
        """More loops to run in their own threads (e.g. a TCP accept loop beside a UDP loop)."""
        return []

    # -- lifecycle ----------------------------------------------------------------------------------
    def start(self) -> None:
        self._open()
        for i, target in enumerate([self._run, *self._extra_threads()]):
            t = threading.Thread(target=self._guard, args=(target,), name=f"facerig-{self.name}-{i}", daemon=True)
            self._threads.append(t)
            t.start()

    def _guard(self, target: Callable[[], None]) -> None:
        """Run a loop; one that dies of an exception is started again after a :class:`Backoff` and counted
        as ``thread_restarts``, so a bug that one input triggers costs a moment of that source, not the
        rest of the show."""
        backoff = Backoff()
        while not self.stopping.is_set():
            backoff.started()
            try:
                target()
                return  # a loop that returns is done (it saw stopping, or its source ended)
            except Exception:  # noqa: BLE001 - logged and restarted; the server keeps running
                if self.stopping.is_set():
                    return
                self.count("thread_restarts")
                delay = backoff.next()
                log.exception("controller %s: a loop died; starting it again in %.1f s", self.name, delay)
            if self.stopping.wait(delay):
                return

    def stop(self, timeout: float = 1.0) -> None:
        self.stopping.set()
        self._wake()
        for t in self._threads:
            t.join(timeout)
        self._close()

    def _wake(self) -> None:
        """Unblock ``_run`` (close a socket, send to a self-pipe).  Default: nothing to do."""

    # -- counters -----------------------------------------------------------------------------------
    def count(self, what: str, n: int = 1) -> None:
        with self._lock:
            self._counts[what] += n

    def count_bad(self, reason: str, detail: str = "", n: int = 1) -> None:
        with self._lock:
            first = self._bad[reason] == 0
            self._bad[reason] += n
            if first:
                self._details[reason] = detail
        if first:
            log.warning("%s: dropped bad input (%s)%s; further ones are only counted", self.name, reason,
                        f": {detail}" if detail else "")

    def add_counts(self, counts: Mapping[str, int], bad: Mapping[str, int], details: Mapping[str, str]) -> None:
        """Counts made elsewhere (a receive process's batch) added to this controller's; ``details`` holds
        the first detail per bad reason, for the log."""
        for what, n in counts.items():
            self.count(what, n)
        for reason, n in bad.items():
            self.count_bad(reason, details.get(reason, ""), n)

    def take_counts(self) -> tuple[dict[str, int], dict[str, int], dict[str, str]]:
        """The counts, bad counts and first details since the last call, and start again from zero (what a
        receive process hands the server's controller, which adds them with :meth:`add_counts`)."""
        with self._lock:
            out = dict(self._counts), dict(self._bad), dict(self._details)
            self._counts.clear()
            self._bad.clear()
        return out

    def stats(self) -> dict[str, Any]:
        with self._lock:
            out = {"bad": sum(self._bad.values()), "bad_by_reason": dict(self._bad), **self._counts}
        if self._kernel_drops is not None:
            out["kernel_dropped"] = self._kernel_drops
        return out

    def emit(self, event: ControlEvent, at: float | None = None) -> None:
        """Hand an event to the control state."""
        self.context.target.apply(event, at)
        self.count("applied")

    # -- for UDP receivers (osc, vmc, livelink): one way to bind and to say why binding failed ----------
    def _fail(self, what: str, host: str, port: int, err: str) -> FacerigError:
        """A start-up failure naming the address and the flag that moves it."""
        return FacerigError(f"{self.name}: cannot {what} {host}:{port}: {err}; choose another address with "
                            f"{self.flag} HOST:PORT (or {self.flag} none)")

    def _resolve_udp(self) -> tuple[str, int, int, tuple[Any, ...]]:
        """The endpoint (``HOST:PORT``) resolved for a passive UDP socket: host, port, family, sockaddr."""
        try:
            host, port = parse_host_port(self.endpoint, self.flag)
        except ValueError as e:
            raise FacerigError(str(e)) from None
        try:
            info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM, flags=socket.AI_PASSIVE)[0]
        except socket.gaierror as e:
            raise self._fail("resolve", host, port, str(e.strerror)) from None
        return host, port, info[0], info[4]

    def _bind_udp(self, host: str, port: int, family: int, sockaddr: tuple[Any, ...], rcvbuf: int,
                  timeout: float) -> socket.socket:
        """A UDP socket bound to ``sockaddr`` with ``rcvbuf`` and a receive ``timeout``; FacerigError if busy."""
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            sock.bind(sockaddr)
        except OSError as e:
            sock.close()
            raise self._fail("bind UDP", host, port, e.strerror or str(e)) from None
        if SO_RXQ_OVFL is not None:  # Linux: each datagram carries the socket's count of kernel drops
            try:
                sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
                self._kernel_drops = 0
            except OSError:
                pass
        sock.settimeout(timeout)
        return sock

    def recv_datagram(self, sock: socket.socket, size: int) -> tuple[bytes, Any]:
        """``recvfrom`` that also reads the kernel's count of datagrams it dropped for a full receive buffer
        (``SO_RXQ_OVFL``, where Linux offers it): ``kernel_dropped`` in the stats."""
        if self._kernel_drops is None:
            return sock.recvfrom(size)
        data, ancillary, _flags, peer = sock.recvmsg(size, _CMSG_SPACE)
        self._kernel_drops = read_overflow(ancillary, self._kernel_drops)
        return data, peer


def read_overflow(ancillary: list[tuple[int, int, bytes]], current: int | None) -> int | None:
    """The kernel's drop count from ``recvmsg``'s ancillary data (``SO_RXQ_OVFL``), else ``current``."""
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(payload) >= 4:
            return int(struct.unpack("=I", payload[:4])[0])
    return current


def parse_host_port(value: str, what: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); ValueError with a message naming ``what``."""
    host, sep, port = value.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{what}: expected HOST:PORT, got {value!r}")
    return host.strip("[]") or "127.0.0.1", int(port)
