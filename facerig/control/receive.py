"""Control input received in a process of its own, so a flood cannot take the render loop's interpreter.

At 20,000 OSC datagrams a second, decoding and routing each one on a thread of the render's process
(about 6,000 a second fit) both starves the render of the GIL and lets the socket's buffer overflow;
2,000 ZeroMQ control messages a second alone cost the render 14 % of its rate, by the GIL hand-overs
(issue 15, part 1).  So a controller can read its socket in a spawned *receive process* that decodes and
validates every message and hands the server only what it must act on, in *batches*:

- values for latent and head-pose axes are merged, newest per axis (the mixer keeps only the newest
  anyway); values replaced before the server took them are counted as ``coalesced``;
- messages only the server can act on (a status request, a show command, smoothing) are forwarded whole,
  in arrival order with the merged values around them, so a preset recall and the values sent after it
  apply in that order; beyond ``max_forward`` a batch they are dropped and counted (``forward_dropped``);
- bad input is counted by reason there, as the controller would count it.

The process sends one batch and the next only when the server has taken it (and at most every
``batch_s``), so the server's work is bounded however fast messages come.  A batch is a JSON header and the
forwarded messages' bytes, never a pickle.  This module knows no protocol: :class:`Gatherer` is the
merging and counting, :func:`serve` the process's loop around a protocol's reader, and
:class:`ReceiveProcess` the server's side (start, hand-over, stop, restart).
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import select
import signal
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from facerig.control.source import SO_RXQ_OVFL, read_overflow
from facerig.errors import FacerigError
from facerig.infra.backoff import Backoff

log = logging.getLogger(__name__)

STOP = b"stop"  # server -> process: end
ACK = b"k"  # server -> process: the batch is taken, send the next
HELLO, BATCH = b"H", b"B"  # process -> server: the first message (its start-up result), then batches
_HEADER = struct.Struct("!I")
HOLD_S = 0.01  # while the server has not taken a batch: how often to read on (pings, the kernel's buffer)
DRAIN_MAX = 512  # datagrams read per wake-up before the server's channel is looked at again
START_TIMEOUT_S = 60.0  # a spawn imports numpy and the protocol's modules: seconds on a loaded machine

Axes = tuple[tuple[str, int, float], ...]


@dataclass(frozen=True)
class ReceiveOptions:
    """A controller's options for its receive process: ``receive`` ("process" | "thread"), ``batch_ms`` (at
    most one hand-over this often; 5) and ``nice`` (the process's niceness; 15)."""

    process: bool = True
    batch_s: float = 0.005
    nice: int = 15

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> ReceiveOptions:
        """ValueError naming the option for a bad value."""
        receive = str(options.get("receive", "process"))
        batch_s = float(options.get("batch_ms", 5.0)) / 1e3
        nice = int(options.get("nice", 15))
        if receive not in ("process", "thread"):
            raise ValueError(f"receive: {receive!r}; must be 'process' or 'thread'")
        if not 0 <= batch_s <= 0.1:
            raise ValueError(f"batch_ms: {batch_s * 1e3:g}; must be 0 to 100")
        if not 0 <= nice <= 19:
            raise ValueError(f"nice: {nice}; must be 0 to 19")
        return cls(receive == "process", batch_s, nice)


@dataclass
class Batch:
    """One hand-over to the server: ordered items, counter deltas, the kernel's drop count.

    Items are ``("axes", axes, received, seq, t)`` (merged values; ``seq``/``t`` of the newest message
    that carried them) or ``("raw", data, meta)`` (a forwarded message and what the protocol needs to
    answer it, as JSON values)."""

    items: list[tuple[Any, ...]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    bad: dict[str, int] = field(default_factory=dict)
    details: dict[str, str] = field(default_factory=dict)  # the first detail per bad reason, for the log
    kernel_dropped: int | None = None
    info: dict[str, Any] = field(default_factory=dict)  # the protocol's newest state fields, for the status


def encode_batch(batch: Batch) -> bytes:
    """``B``, the header's length, the JSON header, then the forwarded messages' bytes in order."""
    items: list[list[Any]] = []
    blobs: list[bytes] = []
    for item in batch.items:
        if item[0] == "axes":
            _, axes, received, seq, t = item
            items.append(["a", [list(a) for a in axes], received, seq, t])
        else:
            _, data, meta = item
            items.append(["r", len(data), meta])
            blobs.append(data)
    header = json.dumps({"items": items, "counts": batch.counts, "bad": batch.bad, "details": batch.details,
                         "kd": batch.kernel_dropped, "info": batch.info}).encode()
    return BATCH + _HEADER.pack(len(header)) + header + b"".join(blobs)


def decode_batch(payload: bytes) -> Batch:
    """The inverse of :func:`encode_batch` (ValueError for bytes it did not make)."""
    try:
        return _decode_batch(payload)
    except (KeyError, TypeError, IndexError, struct.error) as e:
        raise ValueError(f"not a batch: {type(e).__name__}: {e}") from None


def _decode_batch(payload: bytes) -> Batch:
    if payload[:1] != BATCH or len(payload) < 1 + _HEADER.size:
        raise ValueError("not a batch")
    (n,) = _HEADER.unpack_from(payload, 1)
    start = 1 + _HEADER.size
    head = json.loads(payload[start:start + n])
    offset = start + n
    batch = Batch(counts=dict(head["counts"]), bad=dict(head["bad"]), details=dict(head["details"]),
                  kernel_dropped=head["kd"], info=dict(head.get("info") or {}))
    for item in head["items"]:
        if item[0] == "a":
            _, axes, received, seq, t = item
            batch.items.append(("axes", tuple((str(r), int(i), float(v)) for r, i, v in axes), float(received),
                                seq, t))
        else:
            size = int(item[1])
            batch.items.append(("raw", payload[offset:offset + size], item[2]))
            offset += size
    if offset != len(payload):
        raise ValueError("batch length does not match its header")
    return batch


class Gatherer:
    """Merging, forwarding and counting between two hand-overs; a protocol's reader feeds it."""

    def __init__(self, max_forward: int = 64, max_forward_bytes: int = 1 << 20) -> None:
        self.max_forward = max_forward
        self.max_forward_bytes = max_forward_bytes
        self._batch = Batch()
        self._axes: dict[tuple[str, int], float] = {}  # the open segment of merged values
        self._axes_meta: tuple[float, Any, Any] = (0.0, None, None)  # received, seq, t
        self._forwarded = 0
        self._forwarded_bytes = 0
        self._counts: Counter[str] = Counter()
        self._bad: Counter[str] = Counter()
        self.info: dict[str, Any] = {}  # state fields the reader reports (newest wins), sent with each batch

    @property
    def pending(self) -> bool:
        return bool(self._axes or self._batch.items or self._counts or self._bad)

    def merge(self, axes: Axes, received: float, seq: int | None = None, t: float | None = None) -> None:
        """Values for some axes: each replaces the axis's pending value (counted as ``coalesced``)."""
        for region, axis, value in axes:
            if (region, axis) in self._axes:
                self._counts["coalesced"] += 1
            self._axes[(region, axis)] = value
        self._axes_meta = (received, seq, t)

    def forward(self, data: bytes, meta: Any = None) -> bool:
        """Hand ``data`` to the server whole, after the values merged so far; False (counted as
        ``forward_dropped``) when this batch already holds its limit."""
        if self._forwarded >= self.max_forward or self._forwarded_bytes + len(data) > self.max_forward_bytes:
            self._counts["forward_dropped"] += 1
            return False
        self._close_segment()
        self._batch.items.append(("raw", bytes(data), meta))
        self._forwarded += 1
        self._forwarded_bytes += len(data)
        return True

    def count(self, what: str, n: int = 1) -> None:
        self._counts[what] += n

    def count_bad(self, reason: str, detail: str = "", n: int = 1) -> None:
        self._bad[reason] += n
        self._batch.details.setdefault(reason, detail)

    def _close_segment(self) -> None:
        if self._axes:
            received, seq, t = self._axes_meta
            self._batch.items.append(("axes", tuple((r, i, v) for (r, i), v in self._axes.items()), received, seq, t))
            self._axes = {}

    def batch(self, kernel_dropped: int | None = None) -> Batch:
        """What has gathered since the last call (and start a new one)."""
        self._close_segment()
        out = self._batch
        out.counts, out.bad, out.kernel_dropped = dict(self._counts), dict(self._bad), kernel_dropped
        out.info = dict(self.info)
        self._batch = Batch()
        self._counts.clear()
        self._bad.clear()
        self._forwarded = self._forwarded_bytes = 0
        return out


class Reader:
    """A protocol's side of :func:`serve`: wait for its socket or the server's channel, and read."""

    kernel_dropped: int | None = None

    def hello(self) -> dict[str, Any]:
        """What the server should know once the socket is open (e.g. the endpoint it bound)."""
        return {}

    def wait(self, conn: Any, timeout: float | None, sock: bool) -> tuple[bool, bool]:
        """Block up to ``timeout`` (None: for ever) for the server's channel and, if ``sock``, the socket;
        returns (the channel is readable, the socket is)."""
        raise NotImplementedError

    def drain(self, gatherer: Gatherer) -> None:
        """Read what the socket holds now (a bounded number) into ``gatherer``."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the socket."""


class DatagramReader(Reader):
    """A receive process's duplicate of a UDP socket, read without blocking; with ``kernel_drops`` the
    kernel's drop count (``SO_RXQ_OVFL``) comes with the datagrams (``recvmsg`` and ``self._cmsg``)."""

    def __init__(self, sock: socket.socket, kernel_drops: bool) -> None:
        self.sock = sock
        sock.setblocking(False)
        self._cmsg = socket.CMSG_SPACE(4) if kernel_drops and SO_RXQ_OVFL is not None else 0
        self.kernel_dropped = 0 if self._cmsg else None

    def wait(self, conn: Any, timeout: float | None, sock: bool) -> tuple[bool, bool]:
        readable, _, _ = select.select([self.sock, conn] if sock else [conn], [], [], timeout)
        return conn in readable, self.sock in readable

    def datagrams(self, size: int) -> Iterator[tuple[bytes, Any]]:
        """(data, peer) for what the socket holds now, at most :data:`DRAIN_MAX` a wake-up.  Each datagram
        carries the kernel's drop count as it stood when it was queued, so it is read from every one: the
        count is exact as of the last datagram read."""
        sock = self.sock
        for _ in range(DRAIN_MAX):
            try:
                if self._cmsg:
                    data, ancillary, _flags, peer = sock.recvmsg(size, self._cmsg)
                    self.kernel_dropped = read_overflow(ancillary, self.kernel_dropped)
                else:
                    data, peer = sock.recvfrom(size)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ICMP port unreachable from an earlier reply: the next read goes on
            yield data, peer

    def close(self) -> None:
        self.sock.close()  # our duplicate; the server's socket stays open


def serve(conn: Any, open_reader: Callable[[], Reader], batch_s: float, nice: int = 0) -> None:
    """The receive process's body: open the reader, say hello (or why it could not), then read and hand
    over batches until the server says stop or goes away (its end of ``conn`` closes, as when killed).
    ``nice`` lowers its priority: when the cores are short the render goes first, and what the process
    cannot read in time the kernel drops and counts."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the server, which stops us
    if nice > 0:
        try:
            os.nice(nice)
        except OSError:
            pass
    try:
        reader = open_reader()
    except Exception as e:  # noqa: BLE001 - the server shows it as one line
        conn.send_bytes(HELLO + json.dumps({"error": str(e) or type(e).__name__}).encode())
        return
    gatherer = Gatherer()
    credit, last_sent = True, 0.0
    try:
        conn.send_bytes(HELLO + json.dumps({"ok": True, **reader.hello()}).encode())
        while True:
            # Idle: wake for the first message.  Busy: wake once a batch interval (or, while the server
            # has not taken the last batch, every HOLD_S) and read everything that came meanwhile, so
            # that a flood costs one wake-up per interval, not one per message.
            if not gatherer.pending:
                from_server, from_socket = reader.wait(conn, None, True)
            else:
                due = (last_sent + batch_s) if credit else (time.monotonic() + HOLD_S)
                from_server, _ = reader.wait(conn, max(0.0, due - time.monotonic()), False)
                from_socket = time.monotonic() >= due or not credit
            if from_server:
                if conn.recv_bytes() == STOP:
                    return
                credit = True
            if from_socket:
                reader.drain(gatherer)
            if gatherer.pending and credit and time.monotonic() - last_sent >= batch_s:
                conn.send_bytes(encode_batch(gatherer.batch(reader.kernel_dropped)))
                credit, last_sent = False, time.monotonic()
    except (EOFError, OSError):
        return
    finally:
        reader.close()


class ReceiveProcess:
    """The server's side: spawn the process, take its batches, stop it, start it again when it died."""

    def __init__(self, name: str, target: Callable[..., None], args: tuple[Any, ...]) -> None:
        self.name = name
        self.target, self.args = target, args  # args may change between starts (a port bound as 0)
        self._mp = multiprocessing.get_context("spawn")  # never fork a server with GL and ZeroMQ threads
        self._proc: Any = None
        self._conn: Any = None
        self._backoff = Backoff()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def start(self) -> dict[str, Any]:
        """Spawn it and wait for its hello (returned); FacerigError with its reason when it cannot start."""
        ours, theirs = self._mp.Pipe(duplex=True)
        proc = self._mp.Process(target=self.target, args=(theirs, *self.args), name=f"facerig-{self.name}-receive",
                                daemon=True)
        proc.start()
        theirs.close()  # so that our end reads EOF when the process dies
        self._proc, self._conn = proc, ours
        try:
            if not ours.poll(START_TIMEOUT_S):
                raise FacerigError(f"{self.name}: the receive process did not start in {START_TIMEOUT_S:.0f} s")
            hello = ours.recv_bytes()
        except (EOFError, OSError):
            self.stop()
            raise FacerigError(f"{self.name}: the receive process ended at start") from None
        except FacerigError:
            self.stop()
            raise
        info = json.loads(hello[1:]) if hello[:1] == HELLO else {"error": "no hello"}
        if "error" in info:
            self.stop()
            raise FacerigError(str(info["error"]))
        self._backoff.started()
        return info

    def take(self, timeout: float) -> Batch | None:
        """The next batch, or None within ``timeout``; EOFError when the process has died."""
        conn = self._conn
        if conn is None:
            raise EOFError
        if not conn.poll(timeout):
            return None
        try:
            return decode_batch(conn.recv_bytes())
        except ValueError as e:
            raise EOFError(f"a batch it did not make: {e}") from None

    def ack(self) -> None:
        try:
            self._conn.send_bytes(ACK)
        except (OSError, AttributeError):
            pass  # it died; the next take says so

    def stop(self) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            try:
                conn.send_bytes(STOP)
            except OSError:
                pass
        if proc is not None:
            proc.join(2.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(2.0)
        if conn is not None:
            conn.close()

    def run(self, stopping: Any, apply: Callable[[Batch], None], count: Callable[[str], None],
            poll_s: float) -> None:
        """Take batches until ``stopping``; a process that died is started again after the controllers'
        :class:`~facerig.control.source.Backoff`, counted by ``count("process_restarts")``."""
        while not stopping.is_set():
            try:
                batch = self.take(poll_s)
            except EOFError:
                if stopping.is_set():
                    return
                count("process_restarts")
                delay = self._backoff.next()
                exitcode = self._proc.exitcode if self._proc is not None else None
                log.warning("%s: the receive process ended (exit %s); starting it again in %.1f s",
                            self.name, exitcode, delay)
                self.stop()
                while not stopping.wait(delay):
                    try:
                        self.start()
                        break
                    except FacerigError as e:
                        delay = self._backoff.next()
                        log.warning("%s: %s; trying again in %.1f s", self.name, e, delay)
                continue
            if batch is not None:
                apply(batch)
                self.ack()
