"""OSC control in (SPEC §4, §5): UDP, and TCP on the same port number.

Transport and routing are apart, as python-osc's server and dispatcher are: :class:`OSCRouter` turns
one message into an action from a table of address specs and knows nothing of sockets;
:class:`OSCController` owns the sockets and hands each packet to :meth:`OSCController.handle_packet`,
which tests can also call with bytes directly.

Show commands (``/facerig/preset/...``, ``/clip/...``, ``/record/...``, ``/cue/...``; SPEC §5) go to the
show folder (``context.show``, :class:`facerig.control.source.ShowTarget`) as they arrive, bundled or
not; one it refuses is counted under its reason, and with no show folder under ``no_show``.

A packet becomes at most one :class:`ControlEvent`, so a bundle applies atomically.  A bad message
inside a bundle is dropped and counted and the bundle's other latent messages still apply: a sender that
lists twenty axes keeps nineteen of them rather than losing all twenty to one typo.  With the option
``bundle_timetags`` a bundle applies at its time tag (the control state schedules it; the receive thread
never sleeps); nested bundles with different time tags then become one event per time tag.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from facerig import ControlEvent, Controller, ControllerContext, FacerigError
from facerig.control.mixer import check_source_name
from facerig.control.receive import ReceiveOptions
from facerig.control.source import ShowError
from facerig.control.state import HEAD
from facerig.wire import control as wire_control
from facerig.wire import osc as wire

log = logging.getLogger(__name__)

PREFIX = "facerig"
#: Address families of SPEC §5 handled by the show folder (region names may not be these words).
SHOW_FAMILIES = frozenset({"preset", "clip", "record", "cue"})
POLL_S = 0.2  # socket timeout: how soon loops notice ``stopping`` when no wake-up reaches them


# -- routing -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SetAxes:
    axes: tuple[tuple[str, int, float], ...]


@dataclass(frozen=True)
class SetSmoothing:
    time_constant: float


@dataclass(frozen=True)
class SetSource:
    source: str  # the source to put first in the mixer's priority, or "latest"


@dataclass(frozen=True)
class Calibrate:
    """``/facerig/calibrate [f seconds]``: the capture source records the performer's neutral and range."""

    seconds: float | None = None


@dataclass(frozen=True)
class Reply:
    address: str
    args: tuple[Any, ...] = ()


@dataclass(frozen=True)
class ShowCall:
    """A call of the show folder's ShowTarget: ``method(*args)``."""

    method: str
    args: tuple[Any, ...] = ()


Action = SetAxes | SetSmoothing | SetSource | Calibrate | Reply | ShowCall


class RouteError(ValueError):
    """A message that cannot be routed; ``reason`` is the counter name."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class RegionRoute:
    """``/facerig/<region>/<suffix>``: values for axes ``first_axis...``; ``max_args`` None = latent size."""

    first_axis: int
    min_args: int
    max_args: int | None


REGION_ROUTES: Mapping[str, RegionRoute] = {
    "xy": RegionRoute(0, 2, 2),
    "x": RegionRoute(0, 1, 1),
    "y": RegionRoute(1, 1, 1),
    "z": RegionRoute(0, 1, None),
}


class OSCRouter:
    """OSC address + arguments -> an :data:`Action`, or :class:`RouteError`.  No sockets here."""

    def __init__(self, region_dims: Callable[[], Mapping[str, int]],
                 status: Callable[[], Mapping[str, Any]]) -> None:
        self._region_dims = region_dims
        self._status = status
        # /facerig/<name>: arguments are checked by the handler; ping and status ignore any.
        self._globals: dict[str, Callable[[tuple[Any, ...]], Action]] = {
            "smoothing": self._smoothing,
            "source": self._source,
            "calibrate": self._calibrate,
            "ping": lambda args: Reply(f"/{PREFIX}/pong"),
            "status": self._status_reply,
        }

    def route(self, address: str, args: tuple[Any, ...]) -> Action:
        parts = address.split("/")
        if len(parts) < 3 or parts[0] or parts[1] != PREFIX:
            raise RouteError("unknown_address", address)
        name = parts[2]
        if len(parts) == 3 and name in self._globals:
            return self._globals[name](args)
        if len(parts) == 4 and name == HEAD and parts[3] == "ypr":
            return self._head_ypr(args)
        dims = self._region_dims()
        if len(parts) == 4 and name in SHOW_FAMILIES and name not in dims:
            return _show_route(name, parts[3], args, address)
        if len(parts) == 4 and parts[3] in REGION_ROUTES:
            return self._region(name, REGION_ROUTES[parts[3]], args, dims)
        raise RouteError("unknown_address", address)

    @staticmethod
    def _region(region: str, spec: RegionRoute, args: tuple[Any, ...], dims: Mapping[str, int]) -> SetAxes:
        if region not in dims:
            raise RouteError("unknown_region", region)
        if len(args) < spec.min_args or (spec.max_args is not None and len(args) > spec.max_args):
            raise RouteError("wrong_arg_count", f"/{PREFIX}/{region}: got {len(args)} arguments")
        try:
            return SetAxes(wire_control.region_axes(region, args, dims, spec.first_axis))
        except wire_control.ControlDecodeError as e:
            raise RouteError(e.reason, e.detail) from None

    @staticmethod
    def _head_ypr(args: tuple[Any, ...]) -> SetAxes:
        """``/facerig/head/ypr f f f``: yaw, pitch, roll in degrees (clamped by the control state)."""
        if len(args) != 3:
            raise RouteError("wrong_arg_count", f"/{PREFIX}/head/ypr takes 3 arguments, got {len(args)}")
        try:
            return SetAxes(tuple((HEAD, i, wire_control.check_number(v, f"head/ypr[{i}]")) for i, v in enumerate(args)))
        except wire_control.ControlDecodeError as e:
            raise RouteError(e.reason, e.detail) from None

    @staticmethod
    def _smoothing(args: tuple[Any, ...]) -> SetSmoothing:
        if len(args) != 1:
            raise RouteError("wrong_arg_count", f"/{PREFIX}/smoothing takes 1 argument, got {len(args)}")
        try:
            return SetSmoothing(wire_control.check_smoothing(args[0]))
        except wire_control.ControlDecodeError as e:
            raise RouteError(e.reason, e.detail) from None

    @staticmethod
    def _source(args: tuple[Any, ...]) -> SetSource:
        if len(args) != 1:
            raise RouteError("wrong_arg_count", f"/{PREFIX}/source takes 1 argument, got {len(args)}")
        try:
            return SetSource(check_source_name(args[0]))
        except ValueError as e:
            raise RouteError("bad_value", str(e)) from None

    @staticmethod
    def _calibrate(args: tuple[Any, ...]) -> Calibrate:
        if len(args) > 1:
            raise RouteError("wrong_arg_count", f"/{PREFIX}/calibrate takes 0 or 1 argument, got {len(args)}")
        if not args:
            return Calibrate()
        try:
            seconds = wire_control.check_number(args[0], "calibrate seconds")
        except wire_control.ControlDecodeError as e:
            raise RouteError(e.reason, e.detail) from None
        if not 0 < seconds <= 60:
            raise RouteError("bad_value", f"/{PREFIX}/calibrate: seconds must be in (0, 60], got {seconds}")
        return Calibrate(seconds)

    def _status_reply(self, args: tuple[Any, ...]) -> Reply:
        try:
            text = json.dumps(self._status(), default=_json_default)
        except Exception as e:  # noqa: BLE001 - a broken status callable must not kill the receive loop
            log.exception("osc: building /facerig/status failed")
            text = json.dumps({"error": f"{type(e).__name__}: {e}"})
        return Reply(f"/{PREFIX}/status", (text,))


# -- show commands (SPEC §5) -----------------------------------------------------------------------------
def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _arity(address: str, args: tuple[Any, ...], low: int, high: int) -> None:
    if not low <= len(args) <= high:
        want = str(low) if low == high else f"{low} to {high}"
        raise RouteError("wrong_arg_count", f"{address} takes {want} arguments, got {len(args)}")


def _string(address: str, value: Any, what: str) -> str:
    if not isinstance(value, str):
        raise RouteError("wrong_type", f"{address}: {what} must be a string, got {value!r}")
    return value


def _cue_number(address: str, value: Any) -> str:
    """A cue number as text: QLab and desks send it as a string, ``facerig send 1.5`` as a float32."""
    if isinstance(value, str):
        return value
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    if isinstance(value, float) and math.isfinite(value):
        return f"{value:.7g}"  # a float32 carries about 7 digits: 1.1 arrives as 1.10000002
    raise RouteError("wrong_type", f"{address}: a cue number must be a string or a number, got {value!r}")


def _show_route(family: str, word: str, args: tuple[Any, ...], address: str) -> ShowCall:
    """``/facerig/<family>/<word> args`` -> the ShowTarget call; argument errors are RouteErrors."""
    if family == "preset":
        if word == "save":
            _arity(address, args, 1, 1)
            return ShowCall("preset_save", (_string(address, args[0], "the preset name"),))
        _arity(address, args, 0, 1)
        seconds = None
        if args:
            if not _is_number(args[0]):
                raise RouteError("wrong_type", f"{address}: the transition time must be a number, got {args[0]!r}")
            if not math.isfinite(args[0]) or args[0] < 0:
                raise RouteError("bad_value", f"{address}: the transition time must be >= 0, got {args[0]!r}")
            seconds = float(args[0])
        return ShowCall("preset_recall", (word, seconds))
    if family == "clip":
        if word == "play":
            _arity(address, args, 1, 2)
            name = _string(address, args[0], "the clip name")
            loop = None
            if len(args) == 2:
                if not (isinstance(args[1], bool) or isinstance(args[1], int) and args[1] in (0, 1)):
                    raise RouteError("wrong_type", f"{address}: loop must be 0 or 1 (i) or T/F, got {args[1]!r}")
                loop = bool(args[1])
            return ShowCall("clip_play", (name, loop))
        if word == "stop":
            _arity(address, args, 0, 0)
            return ShowCall("clip_stop")
        if word == "speed":
            _arity(address, args, 1, 1)
            if not _is_number(args[0]):
                raise RouteError("wrong_type", f"{address}: the speed must be a number, got {args[0]!r}")
            if not math.isfinite(args[0]):
                raise RouteError("not_finite", f"{address}: {args[0]!r}")
            return ShowCall("clip_speed", (float(args[0]),))
    if family == "record":
        if word == "start":
            _arity(address, args, 0, 1)
            return ShowCall("record_start", (_string(address, args[0], "the take name"),) if args else ())
        if word == "stop":
            _arity(address, args, 0, 0)
            return ShowCall("record_stop")
    if family == "cue":
        if word in ("go", "stop", "resume"):
            _arity(address, args, 0, 1)
            return ShowCall(f"cue_{word}", (_cue_number(address, args[0]),) if args else ())
        if word == "load":
            _arity(address, args, 1, 1)
            return ShowCall("cue_load", (_cue_number(address, args[0]),))
        if word in ("all_off", "reset"):
            _arity(address, args, 0, 0)
            return ShowCall(word)
    raise RouteError("unknown_address", address)


def _json_default(value: Any) -> Any:
    """numpy scalars and arrays (from the runtime's status) as plain numbers; anything else as text."""
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


# -- transport -----------------------------------------------------------------------------------------
def networks(values: Any) -> tuple[Any, ...]:
    """The ``allow`` option: addresses or networks ("10.0.0.7", "192.168.1.0/24"); ValueError otherwise."""
    import ipaddress

    if isinstance(values, str):
        values = [values]
    return tuple(ipaddress.ip_network(str(v), strict=False) for v in values)


def allowed(nets: tuple[Any, ...], host: str) -> bool:
    """Whether ``host`` is inside one of ``nets`` (every host when there are none)."""
    import ipaddress

    if not nets:
        return True
    try:
        addr = ipaddress.ip_address(host.split("%")[0])
    except ValueError:
        return False
    if addr.version == 6 and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return any(addr.version == n.version and addr in n for n in nets)


def _is_loopback(host: str) -> bool:
    import ipaddress

    try:
        return ipaddress.ip_address(host.split("%")[0]).is_loopback
    except ValueError:
        return False


def limit_reply(reply: bytes, request_bytes: int, host: str, factor: int) -> bytes | None:
    """A UDP reply to a sender beyond loopback is at most ``factor`` times its request's size (a few-byte
    ``/facerig/status`` would otherwise ask for kilobytes sent to whatever address the datagram claims: an
    amplifier).  A larger one is replaced by a short one at the same address, whose JSON says to ask over
    TCP (SPEC §5 keeps the address space: ``/facerig/status s`` with ``{"error": ...}``), or None when even
    that is too large.  Returns ``reply`` itself when it may go as it is."""
    limit = factor * max(request_bytes, 1)
    if len(reply) <= limit or _is_loopback(host):
        return reply
    try:
        address = wire.decode_packet(reply)[0].address
    except (wire.OSCDecodeError, IndexError):
        return None
    note = wire.encode_message(address, [json.dumps({"error": "reply too large for UDP beyond loopback: ask over TCP"})])
    return note if len(note) <= limit else None


class OSCController(Controller):
    """OSC over UDP and TCP on one port; see the module docstring for bundles and time tags.

    Options: ``bundle_timetags`` (False), ``bundle_max_ahead_s`` (60: later time tags are dropped as
    ``timetag_too_far`` so a wrong clock cannot fill the schedule), ``tcp`` (True),
    ``max_connections`` (16), ``max_packet`` (65536 bytes), ``rcvbuf`` (4 MiB), ``tcp_idle_s`` (120: a TCP
    client that sends nothing this long is closed, ``tcp_idle_closed``; 0 never), ``udp_reply_factor`` (8:
    a UDP reply to a sender beyond loopback is at most this many times its request, ``reply_too_large``),
    ``allow`` (addresses or networks; a datagram or connection from elsewhere is dropped as ``not_allowed``),
    ``receive`` ("process": UDP is read in a receive process of its own, :mod:`controllers.osc_receive`,
    restarted with backoff if it dies, ``process_restarts``; "thread": on a thread of the server, as TCP is),
    ``batch_ms`` (5: the receive process hands the server its merged values at most this often), ``nice``
    (15: the receive process's niceness, so that the render goes first when the cores are short).
    """

    name: ClassVar[str] = "osc"
    flag: ClassVar[str] = "--osc"
    default_endpoint: ClassVar[str] = "127.0.0.1:9000"
    source: ClassVar[str] = "osc"

    def __init__(self, endpoint: str | None, context: ControllerContext,
                 options: Mapping[str, Any] | None = None) -> None:
        super().__init__(endpoint or self.default_endpoint, context, options)
        opts = self.options
        self.bundle_timetags = bool(opts.get("bundle_timetags", False))
        self.bundle_max_ahead_s = float(opts.get("bundle_max_ahead_s", 60.0))
        self.tcp_enabled = bool(opts.get("tcp", True))
        self.max_connections = int(opts.get("max_connections", 16))
        self.max_packet = int(opts.get("max_packet", wire.MAX_PACKET))
        self.rcvbuf = int(opts.get("rcvbuf", 4 << 20))
        self.tcp_idle_s = float(opts.get("tcp_idle_s", 120.0))  # a TCP client silent this long is closed (0: never)
        self.udp_reply_factor = int(opts.get("udp_reply_factor", 8))  # non-loopback: reply <= factor x request
        self.allow = networks(opts.get("allow") or ())  # () = every sender that can reach the port
        self.allow_text = tuple(str(n) for n in self.allow)
        self.receiving = ReceiveOptions.from_options(opts)  # receive, batch_ms, nice
        if not (self.tcp_idle_s >= 0 and math.isfinite(self.tcp_idle_s)):
            raise ValueError(f"tcp_idle_s: {self.tcp_idle_s}; must be a finite number of seconds >= 0")
        if not 1 <= self.udp_reply_factor <= 1000:
            raise ValueError(f"udp_reply_factor: {self.udp_reply_factor}; must be 1 to 1000")
        # Upper bounds: each raises what one sender can make facerig hold (SPEC §4 leaves them open).
        if not 16 <= self.max_packet <= 16 << 20:
            raise ValueError(f"max_packet: {self.max_packet} bytes; must be 16 to {16 << 20} (16 MiB)")
        if not 0 <= self.max_connections <= 1024:
            raise ValueError(f"max_connections: {self.max_connections}; must be 0 to 1024")
        if not 4096 <= self.rcvbuf <= 256 << 20:
            raise ValueError(f"rcvbuf: {self.rcvbuf} bytes; must be 4096 to {256 << 20} (256 MiB)")
        self.router = OSCRouter(lambda: self.context.target.region_dims, self.context.status)
        self._udp: socket.socket | None = None
        self._tcp: socket.socket | None = None
        self._conns: dict[socket.socket, threading.Thread] = {}
        self._conns_lock = threading.Lock()
        self._receiver: Any = None  # facerig.control.receive.ReceiveProcess (receive = "process")

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port), useful after binding port 0."""
        if self._udp is None:
            raise RuntimeError("osc controller is not started")
        host, port = self._udp.getsockname()[:2]
        return host, port

    # -- packets (no sockets) ---------------------------------------------------------------------------
    def handle_packet(self, data: bytes, reply: Callable[[bytes], None], now: float | None = None) -> None:
        """Decode, route and apply one packet; replies go to ``reply`` as encoded OSC packets."""
        self.count("received")
        try:
            messages = wire.decode_packet(data)
        except wire.OSCDecodeError as e:
            self.count_bad(e.reason, str(e))
            return
        self.count("messages", len(messages))
        groups: dict[float | None, list[tuple[str, int, float]]] = {}
        for msg in messages:
            try:
                action = self.router.route(msg.address, msg.args)
            except RouteError as e:
                self.count_bad(e.reason, e.detail)
                continue
            if isinstance(action, SetAxes):
                groups.setdefault(msg.timetag if self.bundle_timetags else None, []).extend(action.axes)
            elif isinstance(action, SetSmoothing):
                self.context.target.set_smoothing(action.time_constant)
            elif isinstance(action, SetSource):
                self.context.target.set_priority(action.source)
            elif isinstance(action, ShowCall):
                self._show_call(action)
            elif isinstance(action, Calibrate):
                hub = self.context.calibration
                if hub is None or not hub.request(action.seconds):
                    self.count_bad("no_capture", "/facerig/calibrate: facerig serve runs without --capture")
                else:
                    self.count("calibrate_requests")
            else:
                self._reply(reply, action)
        if not groups:
            return
        received = time.time() if now is None else now
        for at, axes in groups.items():
            if at is not None and at > received + self.bundle_max_ahead_s:
                self.count_bad("timetag_too_far", f"bundle time tag is {at - received:.0f} s ahead")
                continue
            self.emit(ControlEvent(self.source, tuple(axes), received=received), at)

    def _show_call(self, call: ShowCall) -> None:
        show = self.context.show
        if show is None:
            self.count_bad("no_show", f"{call.method}: facerig serve runs without a show folder")
            return
        try:
            getattr(show, call.method)(*call.args)
        except ShowError as e:
            self.count_bad(e.reason, e.detail)
        else:
            self.count("show_commands")

    def _reply(self, reply: Callable[[bytes], None], action: Reply) -> None:
        try:
            reply(wire.encode_message(action.address, action.args))
        except (OSError, ValueError) as e:
            self.count("reply_failed")
            log.debug("osc: reply %s failed: %s", action.address, e)
        else:
            self.count("replies")

    # -- lifecycle -----------------------------------------------------------------------------------------
    def _open(self) -> None:
        host, port, family, sockaddr = self._resolve_udp()
        for attempt in range(8):  # port 0: UDP picks a port, TCP may find it taken; try another
            udp = self._bind_udp(host, port, family, sockaddr, self.rcvbuf, POLL_S)
            bound = (sockaddr[0], udp.getsockname()[1], *sockaddr[2:])
            if not self.tcp_enabled:
                break
            tcp = socket.socket(family, socket.SOCK_STREAM)
            try:
                tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                tcp.bind(bound)
                tcp.listen(self.max_connections)
            except OSError as e:
                tcp.close()
                udp.close()
                if port == 0 and e.errno == errno.EADDRINUSE and attempt < 7:
                    continue
                raise self._fail("bind TCP", host, bound[1], e.strerror or str(e)) from None
            tcp.settimeout(POLL_S)
            self._tcp = tcp
            break
        self._udp = udp
        if self.receiving.process:
            try:
                self._start_receiver()
            except FacerigError:
                self._close()
                raise
        log.info("osc: listening on %s:%d (UDP%s%s)", host, bound[1], " in a receive process" if self._receiver else "",
                 " and TCP" if self._tcp else "")

    # -- the receive process (receive = "process") --------------------------------------------------------
    def _start_receiver(self) -> None:
        from facerig.control.receive import ReceiveProcess

        from .osc_receive import ReceiveSettings, run

        settings = ReceiveSettings(
            region_dims=dict(self.context.target.region_dims), max_packet=self.max_packet, allow=self.allow_text,
            bundle_timetags=self.bundle_timetags, udp_reply_factor=self.udp_reply_factor, receiving=self.receiving,
            kernel_drops=self._kernel_drops is not None)
        self._receiver = ReceiveProcess("osc", run, (self._udp, settings))
        self._receiver.start()

    def apply_batch(self, batch: Any) -> None:
        """One batch of the receive process (:class:`facerig.control.receive.Batch`): its counts, its merged
        values as one control event per segment, its forwarded packets through :meth:`handle_packet`."""
        self.add_counts(batch.counts, batch.bad, batch.details)
        if batch.kernel_dropped is not None:
            self._kernel_drops = batch.kernel_dropped
        sock = self._udp
        for item in batch.items:
            if item[0] == "axes":
                self.emit(ControlEvent(self.source, item[1], received=item[2]))
            else:
                _, data, (peer, size) = item
                self.handle_packet(data, lambda b, peer=tuple(peer), n=size: self._udp_reply(sock, peer, n, b))

    def _extra_threads(self) -> list[Callable[[], None]]:
        return [self._accept_loop] if self._tcp is not None else []

    def _run(self) -> None:
        if self._receiver is not None:
            self._receiver.run(self.stopping, self.apply_batch, self.count, POLL_S)
            return
        sock = self._udp
        assert sock is not None
        while not self.stopping.is_set():
            try:
                data, peer = self.recv_datagram(sock, self.max_packet)
            except TimeoutError:
                continue
            except OSError as e:
                if self.stopping.is_set() or sock.fileno() < 0:
                    return
                log.debug("osc: UDP receive error: %s", e)
                continue
            if self.stopping.is_set():
                return
            if not allowed(self.allow, peer[0]):
                self.count("received")
                self.count_bad("not_allowed", f"a datagram from {peer[0]}, not in allow")
                continue
            size = len(data)
            self.handle_packet(data, lambda b, peer=peer, n=size: self._udp_reply(sock, peer, n, b))

    def _udp_reply(self, sock: Any, peer: Any, request_bytes: int, reply: bytes) -> None:
        """Send a UDP reply, no larger than :func:`limit_reply` allows."""
        limited = limit_reply(reply, request_bytes, peer[0], self.udp_reply_factor)
        if limited is not reply:
            self.count("reply_too_large")
        if limited is not None:
            sock.sendto(limited, peer)

    def _accept_loop(self) -> None:
        lsock = self._tcp
        assert lsock is not None
        while not self.stopping.is_set():
            try:
                conn, peer = lsock.accept()
            except TimeoutError:
                continue
            except OSError as e:
                if self.stopping.is_set() or lsock.fileno() < 0:
                    return
                log.warning("osc: TCP accept failed: %s", e)
                self.stopping.wait(POLL_S)  # e.g. out of file descriptors: do not spin
                continue
            if self.stopping.is_set():
                conn.close()
                return
            if not allowed(self.allow, peer[0]):
                conn.close()
                self.count_bad("not_allowed", f"a TCP connection from {peer[0]}, not in allow")
                continue
            with self._conns_lock:
                if len(self._conns) >= self.max_connections:
                    refused = True
                else:
                    refused = False
                    t = threading.Thread(target=self._serve_connection, args=(conn,),
                                         name=f"facerig-osc-tcp-{peer[1]}", daemon=True)
                    self._conns[conn] = t
            if refused:
                conn.close()
                self.count("tcp_refused")
                log.warning("osc: refused a TCP connection from %s: %d connections already open",
                            peer[0], self.max_connections)
                continue
            self.count("tcp_connections")
            t.start()

    def _serve_connection(self, conn: socket.socket) -> None:
        """One TCP client: framing from its first byte, replies framed the same way."""
        decoder = wire.StreamDecoder(max_packet=self.max_packet)
        conn.settimeout(POLL_S)
        last = time.monotonic()

        def reply(packet: bytes) -> None:
            conn.sendall(wire.frame(packet, decoder.framing or wire.LENGTH))

        try:
            while not self.stopping.is_set():
                try:
                    data = conn.recv(65536)
                except TimeoutError:
                    if self.tcp_idle_s and time.monotonic() - last > self.tcp_idle_s:
                        self.count("tcp_idle_closed")  # an idle client would hold a slot for ever
                        return
                    continue
                except OSError:
                    return
                if not data:
                    return
                last = time.monotonic()
                try:
                    packets = decoder.feed(data)
                except wire.FramingError as e:
                    self.count("received")
                    self.count_bad(e.reason, f"{e}; closing the TCP connection")
                    return
                for reason, n in decoder.take_dropped().items():
                    for _ in range(n):
                        self.count("received")
                        self.count_bad(reason, "bad SLIP frame")
                for packet in packets:
                    self.handle_packet(packet, reply)
        finally:
            with self._conns_lock:
                self._conns.pop(conn, None)
            conn.close()

    def _wake(self) -> None:
        # An empty datagram and a connection to ourselves end the blocking recvfrom and accept at once;
        # where they cannot be sent, the sockets' timeouts end the loops soon anyway.
        for sock, kind in ((self._udp, socket.SOCK_DGRAM), (self._tcp, socket.SOCK_STREAM)):
            if sock is None or (kind == socket.SOCK_DGRAM and self.receiving.process):
                continue
            host, port = sock.getsockname()[:2]
            loopback = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)
            try:
                with socket.socket(sock.family, kind) as s:
                    s.settimeout(POLL_S)
                    if kind == socket.SOCK_DGRAM:
                        s.sendto(b"", (loopback, port))
                    else:
                        s.connect((loopback, port))
            except OSError:
                pass
        with self._conns_lock:
            conns = list(self._conns)
        for conn in conns:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def _close(self) -> None:
        with self._conns_lock:
            threads = list(self._conns.values())
        for t in threads:
            t.join(POLL_S * 2)
        if self._receiver is not None:
            self._receiver.stop()
        for sock in (self._udp, self._tcp):
            if sock is not None:
                sock.close()
