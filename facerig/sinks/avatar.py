"""The avatar bus out (SPEC §5c, issue 13 item 4): VMC (``--vmc-out``) and Live Link Face (``--livelink-out``).

Per rendered frame, from the sink's own thread: the frame's latents mapped to the 52 ARKit coefficients
through the head's ARKit mapping (``options["arkit_mapping"]``, the inverse maps), and the head pose.

- :class:`VMCOutSink`: one VMC bundle per frame (:class:`facerig.wire.vmc.FrameEncoder`: root, the head
  bone, 52 ``/VMC/Ext/Blend/Val``, Apply, ``/VMC/Ext/OK 1``, ``/VMC/Ext/T``), names in ``[sinks]
  arkit_spelling`` (lowerCamel unless configured).  A target equal to facerig's own VMC input address
  (``options["vmc_in"]``) is refused at start: the face would drive itself.
- :class:`LiveLinkOutSink`: a Live Link Face packet (version 6, 61 floats: the coefficients, the head
  rotation in radians, the eye yaw and pitch from the eyeLook coefficients, as
  :func:`facerig.wire.pose.eye_rotations_from_look` gives them, the eye rolls 0), subject ``[sinks] livelink_subject``, a device id made at
  start, the frame time as frames of the serve rate since start (frame number and sub-frame).

Both send through a connected UDP socket of their own.  Nobody listening (ICMP port unreachable) is
counted as ``refused`` and the stream goes on; a host that does not resolve is one warning line,
counted (``unresolved``) and looked up again every ``RESOLVE_EVERY_S``.  The render loop only queues.
"""

from __future__ import annotations

import errno
import logging
import socket
import time
from typing import Any, ClassVar

import numpy as np

from facerig.errors import FacerigError
from facerig.sinks.base import Frame, Sink
from facerig.wire import arkit
from facerig.wire import livelink as wire_livelink
from facerig.wire import pose as wire_pose
from facerig.wire import vmc as wire_vmc
from facerig.wire.arkit_map import ArkitMapping, default_mapping

log = logging.getLogger(__name__)

RESOLVE_EVERY_S = 2.0


def parse_udp_target(value: str, flag: str) -> tuple[str, int]:
    """``HOST:PORT`` (a name, IPv4, or ``[IPv6]``) -> (host, port); FacerigError naming the flag."""
    host, sep, port = value.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise FacerigError(f"{flag} {value}: expected HOST:PORT, e.g. 127.0.0.1:39540")
    return host, int(port)


def _is_local(ip: str, family: int) -> bool:
    """Whether ``ip`` is an address of this machine (a socket can bind to it)."""
    try:
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.bind((ip, 0))
        return True
    except OSError:
        return False


def same_udp_endpoint(target: str, listen: str) -> bool:
    """Whether datagrams sent to ``target`` (HOST:PORT) would reach a socket bound to ``listen``."""
    try:
        th, tp = parse_udp_target(target, "target")
        lh, lp = parse_udp_target(listen, "listen")
    except FacerigError:
        return False
    if tp != lp:
        return False
    try:
        t_info = socket.getaddrinfo(th, tp, type=socket.SOCK_DGRAM)
        l_info = socket.getaddrinfo(lh, lp, type=socket.SOCK_DGRAM, flags=socket.AI_PASSIVE)
    except (OSError, UnicodeError):
        return False
    listen_ips = {i[4][0] for i in l_info}
    for fam, _, _, _, addr in t_info:
        ip = addr[0]
        if ip in listen_ips:
            return True
        if listen_ips & {"0.0.0.0", "::"} and _is_local(ip, fam):
            return True
    return False


def check_vmc_out(target: str, vmc_in: str, flag: str = "--vmc-out") -> None:
    """A VMC out target: HOST:PORT, and not facerig's own VMC input (FacerigError, one line)."""
    parse_udp_target(target, flag)
    if vmc_in != "none" and same_udp_endpoint(target, vmc_in):
        raise FacerigError(f"{flag} {target}: that is facerig's own VMC input (--vmc {vmc_in}): the face would "
                           f"drive itself. Send to the receiver's address (a VMC marionette listens on "
                           f"{wire_vmc.DEFAULT_PORT}, a performer on {wire_vmc.PERFORMER_PORT} by default), or "
                           f"move the input with --vmc HOST:PORT (or --vmc none)")


class UDPSender:
    """A connected UDP socket to one HOST:PORT that never raises: refusals and failures are counted."""

    def __init__(self, host: str, port: int, what: str) -> None:
        self.host, self.port, self.what = host, port, what
        self.sock: socket.socket | None = None
        self.datagrams = self.bytes = self.refused = self.failed = self.unresolved = 0
        self.last_error = ""
        self._next_resolve = 0.0
        self._warned_unresolved = False

    def _resolve(self) -> bool:
        if self.sock is not None:
            return True
        now = time.monotonic()
        if now < self._next_resolve:
            return False
        self._next_resolve = now + RESOLVE_EVERY_S
        try:
            family, _, _, _, address = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)[0]
            sock = socket.socket(family, socket.SOCK_DGRAM)
        except (OSError, UnicodeError) as exc:
            if not self._warned_unresolved:
                log.warning("%s %s:%d: %s (counted; tried again every %.0f s)", self.what, self.host, self.port,
                            exc, RESOLVE_EVERY_S)
                self._warned_unresolved = True
            return False
        try:
            sock.connect(address)  # connected: the kernel reports a target that refuses
        except OSError as exc:
            sock.close()
            self._error(exc)
            return False
        self.sock = sock
        return True

    def send(self, datagram: bytes) -> bool:
        if not self._resolve():
            self.unresolved += 1
            return False
        try:
            self.sock.send(datagram)
        except OSError as exc:
            if exc.errno == errno.ECONNREFUSED:
                self.refused += 1
            else:
                self.failed += 1
            self._error(exc)
            return False
        self.datagrams += 1
        self.bytes += len(datagram)
        return True

    def _error(self, exc: OSError) -> None:
        if str(exc) != self.last_error:
            log.warning("%s %s:%d: %s (counted; the stream goes on)", self.what, self.host, self.port, exc)
            self.last_error = str(exc)

    def stats(self) -> dict[str, Any]:
        return {"datagrams": self.datagrams, "bytes": self.bytes, "refused": self.refused, "failed": self.failed,
                "unresolved": self.unresolved, "resolved": self.sock is not None}

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class _AvatarOut(Sink):
    """What both outputs share: the target, the mapping, the coefficient step per frame."""

    needs_arkit_mapping: ClassVar[bool] = True
    what: ClassVar[str] = ""

    def _open(self) -> None:
        self.host, self.port = parse_udp_target(self.endpoint, self.flag)
        mapping = self.options.get("arkit_mapping")
        self.mapping: ArkitMapping | None = mapping
        self.sender = UDPSender(self.host, self.port, self.what)
        self.sender._resolve()  # the first look-up now: a name that does not resolve is logged at start
        self.t0 = time.time()

    def coefficients(self, frame: Frame) -> np.ndarray:
        if self.mapping is None:  # a sink started without facerig serve: the default for these regions
            self.mapping = default_mapping({k: len(v) for k, v in frame.latents.items()})
        return self.mapping.to_coefficients(frame.latents)

    def stats(self) -> dict[str, Any]:
        sender = getattr(self, "sender", None)
        return {**super().stats(), **(sender.stats() if sender is not None else {})}

    def _close(self) -> None:
        sender = getattr(self, "sender", None)
        if sender is not None:
            sender.close()


class VMCOutSink(_AvatarOut):
    """VMC out: one bundle per rendered frame to a VMC marionette (Unity, VSeeFace as a receiver, Warudo)."""

    name = "vmc_out"
    flag = "--vmc-out"
    what = "vmc out"

    def _open(self) -> None:
        check_vmc_out(self.endpoint, str(self.options.get("vmc_in", "none")))
        spelling = str(self.options.get("arkit_spelling", "lowerCamel"))
        if spelling not in arkit.SPELLINGS:
            raise FacerigError(f"{self.flag}: arkit_spelling must be one of {', '.join(arkit.SPELLINGS)}")
        self.encoder = wire_vmc.FrameEncoder(spelling)
        super()._open()

    def _send(self, frame: Frame) -> bool:
        data = self.encoder.encode(self.coefficients(frame), frame.head, frame.t - self.t0)
        return self.sender.send(data)


class LiveLinkOutSink(_AvatarOut):
    """Live Link Face out: Unreal's Live Link (the LiveLinkFace source) takes facerig as a face."""

    name = "livelink_out"
    flag = "--livelink-out"
    what = "livelink out"

    def _open(self) -> None:
        parse_udp_target(self.endpoint, self.flag)
        self.subject = str(self.options.get("livelink_subject", "facerig"))
        self.device_id = wire_livelink.new_device_id()
        self.fps = float(self.options.get("fps", 30.0))
        super()._open()

    def _send(self, frame: Frame) -> bool:
        values = np.zeros(wire_livelink.VALUE_COUNT, np.float32)
        values[: arkit.COUNT] = self.coefficients(frame)
        values[arkit.COUNT: arkit.COUNT + 3] = np.radians(frame.head)
        (lyaw, lpitch), (ryaw, rpitch) = wire_pose.eye_rotations_from_look(values[: arkit.COUNT])
        values[arkit.COUNT + 3:] = np.radians([lyaw, lpitch, 0.0, ryaw, rpitch, 0.0])
        elapsed = max(0.0, frame.t - self.t0) * self.fps
        fps = (round(self.fps), 1) if float(self.fps).is_integer() else (round(self.fps * 1000), 1000)
        data = wire_livelink.encode(values, self.subject, self.device_id, int(elapsed), elapsed % 1.0, fps)
        return self.sender.send(data)
