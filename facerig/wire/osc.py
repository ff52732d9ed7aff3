"""OSC 1.0/1.1 on the wire: message encoding, packet decoding, TCP framing and time tags.

Pure and symmetric, so the OSC controller and ``facerig send`` speak exactly the same format.  Parsing
of single messages is python-osc's; the bundle walk is our own because python-osc's bundle parser loops
forever on a negative element size and silently skips elements it does not recognise.  Whatever goes
wrong while decoding surfaces as one exception type, :class:`OSCDecodeError` (a ``ValueError``), so a
receive loop needs a single ``except``.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Iterable
from typing import Any, NamedTuple

from pythonosc import osc_bundle, osc_message, osc_message_builder

__all__ = [
    "IMMEDIATELY",
    "LENGTH",
    "SLIP",
    "MAX_PACKET",
    "FramingError",
    "Message",
    "OSCDecodeError",
    "StreamDecoder",
    "decode_packet",
    "encode_bundle",
    "encode_message",
    "frame_length_prefixed",
    "frame_slip",
    "frame",
    "ntp_to_unix",
    "unix_to_ntp",
]

#: The OSC time tag meaning "now" (63 zero bits and a one).
IMMEDIATELY = 1
#: Largest packet accepted on any transport: a UDP datagram's payload cannot be larger anyway.
MAX_PACKET = 65536
#: Nesting limit for bundles inside bundles; deeper is treated as malformed rather than recursed into.
MAX_BUNDLE_DEPTH = 8

_NTP_DELTA = 2208988800  # seconds from 1900-01-01 (NTP epoch) to 1970-01-01 (Unix epoch)
_BUNDLE_PREFIX = b"#bundle\x00"
# Type tags python-osc parses; anything else would be skipped without consuming its bytes.
_KNOWN_TAGS = frozenset("ihfdsbrmtTFN[]")

SLIP_END = 0xC0
_SLIP_ESC = 0xDB
_SLIP_ESC_END = 0xDC
_SLIP_ESC_ESC = 0xDD

SLIP = "slip"
LENGTH = "length"


class OSCDecodeError(ValueError):
    """A packet or stream could not be decoded; ``reason`` is the counter name for it."""

    def __init__(self, message: str, reason: str = "malformed") -> None:
        super().__init__(message)
        self.reason = reason


class FramingError(OSCDecodeError):
    """A TCP stream cannot be framed any further (the connection must be closed)."""


class Message(NamedTuple):
    """One OSC message; ``timetag`` is the Unix time of the innermost enclosing bundle, or None (now)."""

    address: str
    args: tuple[Any, ...]
    timetag: float | None = None


# -- time tags -----------------------------------------------------------------------------------------
def ntp_to_unix(timetag: int) -> float | None:
    """64-bit NTP fixed point -> Unix seconds; None for "immediately" (1)."""
    if timetag == IMMEDIATELY:
        return None
    return (timetag >> 32) - _NTP_DELTA + (timetag & 0xFFFFFFFF) / 2**32


def unix_to_ntp(t: float | None) -> int:
    """Unix seconds -> 64-bit NTP fixed point; None -> "immediately"."""
    if t is None:
        return IMMEDIATELY
    if not math.isfinite(t):
        raise ValueError(f"time tag must be a finite Unix time, got {t!r}")
    ntp = round((t + _NTP_DELTA) * 2**32)
    if not 0 <= ntp < 2**64:
        raise ValueError(f"time tag {t!r} is outside the NTP era 0 (1900-2036)")
    return ntp


# -- encoding ------------------------------------------------------------------------------------------
def encode_message(address: str, args: Iterable[int | float | str] = ()) -> bytes:
    """One OSC message datagram.  ints go as ``i`` (``h`` past 32 bits), floats as ``f``, str as ``s``."""
    if not isinstance(address, str) or not address.startswith("/"):
        raise ValueError(f"OSC address must start with '/', got {address!r}")
    if "\0" in address:
        raise ValueError(f"OSC address {address!r} contains a NUL character (OSC strings end at one)")
    builder = osc_message_builder.OscMessageBuilder(address=address)
    for arg in args:
        if isinstance(arg, bool) or not isinstance(arg, (int, float, str)):
            raise ValueError(f"OSC argument must be an int, float or str, got {type(arg).__name__}")
        if isinstance(arg, str) and "\0" in arg:  # python-osc would build it, then fail to parse its own bytes
            raise ValueError(f"OSC string argument {arg!r} contains a NUL character (OSC strings end at one)")
        if isinstance(arg, int) and not -(2**63) <= arg < 2**63:
            raise ValueError(f"OSC integer argument {arg} does not fit in 64 bits")
        builder.add_arg(arg)
    try:
        return builder.build().dgram
    except osc_message_builder.BuildError as e:
        raise ValueError(f"cannot encode OSC message {address!r}: {e}") from e


def encode_bundle(elements: Iterable[bytes], at: float | None = None) -> bytes:
    """A bundle of already encoded messages or bundles, to apply at Unix time ``at`` (None: now)."""
    out = [_BUNDLE_PREFIX, struct.pack(">Q", unix_to_ntp(at))]
    for element in elements:
        if len(element) % 4:
            raise ValueError("OSC bundle elements must be a multiple of 4 bytes long")
        out += [struct.pack(">i", len(element)), element]
    return b"".join(out)


# -- decoding ------------------------------------------------------------------------------------------
def decode_packet(data: bytes, max_depth: int = MAX_BUNDLE_DEPTH) -> list[Message]:
    """A datagram (or a de-framed TCP packet) -> its messages in order, nested bundles flattened."""
    data = bytes(data)
    out: list[Message] = []
    try:
        _decode_element(data, None, 0, max_depth, out)
    except OSCDecodeError:
        raise
    except Exception as e:  # noqa: BLE001 - python-osc leaks IndexError, UnicodeDecodeError, ...
        raise OSCDecodeError(f"malformed OSC packet: {type(e).__name__}: {e}") from e
    return out


def _decode_element(data: bytes, timetag: float | None, depth: int, max_depth: int,
                    out: list[Message]) -> None:
    if osc_bundle.OscBundle.dgram_is_bundle(data):
        _decode_bundle(data, depth, max_depth, out)
    elif osc_message.OscMessage.dgram_is_message(data):
        out.append(_decode_message(data, timetag))
    elif not data:
        raise OSCDecodeError("empty OSC packet")
    else:
        raise OSCDecodeError(f"OSC packet starts with neither '/' nor '#bundle': {data[:8]!r}")


def _decode_bundle(data: bytes, depth: int, max_depth: int, out: list[Message]) -> None:
    if depth >= max_depth:
        raise OSCDecodeError(f"OSC bundles nested deeper than {max_depth}")
    if len(data) < 16:
        raise OSCDecodeError("OSC bundle shorter than its header")
    timetag = ntp_to_unix(struct.unpack_from(">Q", data, 8)[0])
    index = 16
    while index < len(data):
        if index + 4 > len(data):
            raise OSCDecodeError("OSC bundle element size is truncated")
        (size,) = struct.unpack_from(">i", data, index)
        index += 4
        if size <= 0 or size % 4 or index + size > len(data):
            raise OSCDecodeError(f"OSC bundle element size {size} is invalid")
        _decode_element(data[index:index + size], timetag, depth + 1, max_depth, out)
        index += size


def _decode_message(data: bytes, timetag: float | None) -> Message:
    if len(data) % 4:
        raise OSCDecodeError("OSC message length is not a multiple of 4")
    # python-osc skips unknown type tags without consuming their bytes: refuse them up front.
    address_end = data.find(b"\x00")
    tags_start = (address_end // 4 + 1) * 4 if address_end >= 0 else len(data)
    if tags_start < len(data):
        if data[tags_start:tags_start + 1] != b",":
            raise OSCDecodeError("OSC type tag string does not start with ','")
        tags_end = data.find(b"\x00", tags_start)
        tags = data[tags_start + 1:tags_end if tags_end >= 0 else len(data)]
        bad = set(tags.decode("latin-1")) - _KNOWN_TAGS
        if bad:
            raise OSCDecodeError(f"unsupported OSC type tags {''.join(sorted(bad))!r}")
    if tags_start < len(data) and tags and not tags.strip(b"ifd"):
        # The messages a show sends most (numbers only): unpacked here, five times faster than python-osc's
        # parser, which matters to a receive loop under a flood.  The same values, checks and errors.
        args_start = tags_start + _pad4(len(tags) + 2)
        expected = args_start + 4 * len(tags) + 4 * tags.count(b"d")
        if expected != len(data):
            raise OSCDecodeError(f"OSC message is {len(data)} bytes, its type tags say {expected}")
        try:
            address = data[:address_end].decode("utf-8")
        except UnicodeDecodeError as e:
            raise OSCDecodeError(f"malformed OSC message: {e}") from e
        return Message(address, struct.unpack_from(">" + tags.decode(), data, args_start), timetag)
    try:
        msg = osc_message.OscMessage(data)
    except osc_message.ParseError as e:
        raise OSCDecodeError(f"malformed OSC message: {e}") from e
    if tags_start < len(data):
        # python-osc zero-pads a truncated trailing float (a Reaktor quirk): check the exact length.
        tag_string_size = _pad4(data.index(b"\x00", tags_start) - tags_start + 1)
        expected = tags_start + tag_string_size + _args_size(tags.decode("latin-1"), msg.params)
        if expected != len(data):
            raise OSCDecodeError(f"OSC message is {len(data)} bytes, its type tags say {expected}")
    return Message(msg.address, tuple(msg.params), timetag)


_FIXED_SIZES = {"i": 4, "f": 4, "r": 4, "m": 4, "h": 8, "d": 8, "t": 8, "T": 0, "F": 0, "N": 0}


def _pad4(n: int) -> int:
    return (n + 3) & ~3


def _args_size(tags: str, params: list[Any]) -> int:
    values: list[Any] = []
    stack = [iter(params)]
    while stack:  # flatten arrays in order, matching the tags without '[' and ']'
        for v in stack[-1]:
            if isinstance(v, list):
                stack.append(iter(v))
                break
            values.append(v)
        else:
            stack.pop()
    size = 0
    for tag, value in zip((t for t in tags if t not in "[]"), values, strict=True):
        if tag == "s":
            size += _pad4(len(value.encode("utf-8")) + 1)
        elif tag == "b":
            size += 4 + _pad4(len(value))
        else:
            size += _FIXED_SIZES[tag]
    return size


# -- TCP framing ---------------------------------------------------------------------------------------
def frame_length_prefixed(packet: bytes) -> bytes:
    """OSC 1.0 stream framing: a 4-byte big-endian length, then the packet."""
    return struct.pack(">I", len(packet)) + packet


def frame_slip(packet: bytes) -> bytes:
    """OSC 1.1 stream framing: SLIP (RFC 1055) with an END byte on both sides."""
    escaped = packet.replace(b"\xdb", b"\xdb\xdd").replace(b"\xc0", b"\xdb\xdc")
    return b"\xc0" + escaped + b"\xc0"


def frame(packet: bytes, framing: str) -> bytes:
    """Frame ``packet`` as ``"slip"`` or ``"length"``."""
    if framing == SLIP:
        return frame_slip(packet)
    if framing == LENGTH:
        return frame_length_prefixed(packet)
    raise ValueError(f"unknown OSC framing {framing!r}")


class StreamDecoder:
    """Incremental TCP de-framer: ``feed(bytes) -> complete packets``, with a bounded buffer.

    ``framing=None`` detects it from the stream's first byte (0xC0: SLIP, else a length prefix).  A SLIP
    frame that is too long or badly escaped is dropped and tallied (see :meth:`take_dropped`), since
    the next END byte resynchronises the stream; an oversize length prefix cannot be skipped safely, so
    it raises :class:`FramingError` and the decoder stays broken.  Empty frames are ignored.
    """

    def __init__(self, framing: str | None = None, max_packet: int = MAX_PACKET) -> None:
        if framing not in (None, SLIP, LENGTH):
            raise ValueError(f"unknown OSC framing {framing!r}")
        self.framing = framing
        self.max_packet = max_packet
        self._buf = bytearray()
        self._skipping = False  # SLIP: inside an oversize frame, dropping bytes until the next END
        self._broken: FramingError | None = None
        self._dropped: Counter[str] = Counter()

    def feed(self, data: bytes) -> list[bytes]:
        if self._broken is not None:
            raise self._broken
        if self.framing is None:
            if not data:
                return []
            self.framing = SLIP if data[0] == SLIP_END else LENGTH
        return self._feed_slip(data) if self.framing == SLIP else self._feed_length(data)

    def take_dropped(self) -> dict[str, int]:
        """Frames dropped since the last call, by reason ("oversize", "malformed")."""
        out, self._dropped = dict(self._dropped), Counter()
        return out

    def _feed_length(self, data: bytes) -> list[bytes]:
        self._buf += data
        out = []
        while len(self._buf) >= 4:
            (size,) = struct.unpack_from(">I", self._buf)
            if size > self.max_packet:
                self._buf.clear()
                self._broken = FramingError(
                    f"OSC packet of {size} bytes exceeds the {self.max_packet}-byte limit", "oversize")
                raise self._broken
            if len(self._buf) < 4 + size:
                break
            packet = bytes(self._buf[4:4 + size])
            del self._buf[:4 + size]
            if packet:
                out.append(packet)
        return out

    def _feed_slip(self, data: bytes) -> list[bytes]:
        out = []
        start = 0
        while True:
            end = data.find(b"\xc0", start)
            chunk = data[start:] if end < 0 else data[start:end]
            if not self._skipping:
                self._buf += chunk
                # An escaped frame is at most twice the packet, plus a trailing ESC.
                if len(self._buf) > 2 * self.max_packet + 1:
                    self._buf.clear()
                    self._skipping = True
            if end < 0:
                return out
            if self._skipping:
                self._dropped["oversize"] += 1
                self._skipping = False
            elif self._buf:
                packet = self._unescape(bytes(self._buf))
                if packet is None:
                    self._dropped["malformed"] += 1
                elif len(packet) > self.max_packet:
                    self._dropped["oversize"] += 1
                else:
                    out.append(packet)
            self._buf.clear()
            start = end + 1

    @staticmethod
    def _unescape(frame_: bytes) -> bytes | None:
        if b"\xdb" not in frame_:
            return frame_
        out = bytearray()
        it = iter(frame_)
        for b in it:
            if b != _SLIP_ESC:
                out.append(b)
                continue
            nxt = next(it, None)
            if nxt == _SLIP_ESC_END:
                out.append(SLIP_END)
            elif nxt == _SLIP_ESC_ESC:
                out.append(_SLIP_ESC)
            else:
                return None
        return bytes(out)

