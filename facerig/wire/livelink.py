"""Live Link Face packets (SPEC §5c): the iPhone app's ARKit-mode UDP datagram, version 6.

Layout (every field big-endian except the version)::

    uint32 LE  version (= 6)
    37 bytes   device id, UTF-8 (the app sends "$" and a UUID)
    int32      subject name length, then the name (UTF-8)
    int32      frame number
    float32    sub-frame
    int32      fps numerator, int32 fps denominator
    uint8      count (= 61)                      } absent in a packet without a face:
    61 float32 the 52 ARKit coefficients, then   } the header alone
               HeadYaw, HeadPitch, HeadRoll, LeftEyeYaw/Pitch/Roll, RightEyeYaw/Pitch/Roll

:func:`decode` raises :class:`LiveLinkDecodeError` with a counter name (``wrong_version``,
``wrong_length``, ``wrong_count``, ``bad_name``); a header-only packet decodes with ``values`` None.
"""

from __future__ import annotations

import struct
import uuid
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from facerig.wire import arkit

VERSION = 6
DEVICE_ID_BYTES = 37
VALUE_COUNT = arkit.COUNT + len(arkit.HEAD_AND_EYES)  # 61
MAX_NAME = 1024  # a subject name longer than this is not a Live Link packet
_TIME = struct.Struct(">ifii")
_VALUES = struct.Struct(f">B{VALUE_COUNT}f")

__all__ = ["VALUE_COUNT", "VERSION", "LiveLinkDecodeError", "LiveLinkPacket", "decode", "encode", "new_device_id"]


class LiveLinkDecodeError(ValueError):
    """A datagram that is not a Live Link Face packet facerig reads; ``reason`` is the counter name."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True, eq=False)
class LiveLinkPacket:
    device_id: str
    subject: str
    frame: int
    subframe: float
    fps: tuple[int, int]
    values: np.ndarray | None  # (61,) float32, or None for a packet without a face

    @property
    def coefficients(self) -> np.ndarray | None:
        return None if self.values is None else self.values[: arkit.COUNT]

    @property
    def head_ypr_rad(self) -> tuple[float, float, float] | None:
        """HeadYaw, HeadPitch, HeadRoll (radians)."""
        if self.values is None:
            return None
        return tuple(float(v) for v in self.values[arkit.COUNT: arkit.COUNT + 3])  # type: ignore[return-value]

    @property
    def eyes_yp_rad(self) -> tuple[tuple[float, float], tuple[float, float]] | None:
        """(LeftEyeYaw, LeftEyePitch), (RightEyeYaw, RightEyePitch) in radians; the rolls are not read."""
        if self.values is None:
            return None
        v = [float(x) for x in self.values[arkit.COUNT + 3:]]
        return (v[0], v[1]), (v[3], v[4])


def new_device_id() -> str:
    """A device id as the app makes one: "$" and a UUID, 37 characters."""
    return "$" + str(uuid.uuid4()).upper()


def encode(values: Sequence[float] | None, subject: str = "facerig", device_id: str = "", frame: int = 0,
           subframe: float = 0.0, fps: tuple[int, int] = (30, 1)) -> bytes:
    """A packet; ``values`` the 61 floats, or None for the header alone (no face)."""
    dev = (device_id or new_device_id()).encode("utf-8")[:DEVICE_ID_BYTES].ljust(DEVICE_ID_BYTES, b"\0")
    name = subject.encode("utf-8")
    out = [struct.pack("<I", VERSION), dev, struct.pack(">i", len(name)), name,
           _TIME.pack(int(frame) & 0x7FFFFFFF, float(subframe), int(fps[0]), int(fps[1]))]
    if values is not None:
        v = np.asarray(values, np.float32).reshape(-1)
        if v.shape != (VALUE_COUNT,):
            raise ValueError(f"a Live Link Face packet carries {VALUE_COUNT} values, got {v.size}")
        out.append(_VALUES.pack(VALUE_COUNT, *v.tolist()))
    return b"".join(out)


def decode(data: bytes) -> LiveLinkPacket:
    """Bytes -> :class:`LiveLinkPacket`; :class:`LiveLinkDecodeError` when it is not one."""
    if len(data) < 4:
        raise LiveLinkDecodeError("wrong_length", f"{len(data)} bytes, shorter than the version field")
    (version,) = struct.unpack_from("<I", data)
    if version != VERSION:
        raise LiveLinkDecodeError("wrong_version", f"version {version}, facerig reads version {VERSION}")
    at = 4 + DEVICE_ID_BYTES
    if len(data) < at + 4:
        raise LiveLinkDecodeError("wrong_length", f"{len(data)} bytes, shorter than the header")
    (name_len,) = struct.unpack_from(">i", data, at)
    at += 4
    if not 0 <= name_len <= MAX_NAME or len(data) < at + name_len + _TIME.size:
        raise LiveLinkDecodeError("wrong_length", f"{len(data)} bytes with a subject name of {name_len} bytes")
    try:
        device = data[4: 4 + DEVICE_ID_BYTES].rstrip(b"\0").decode("utf-8")
        subject = data[at: at + name_len].decode("utf-8")
    except UnicodeDecodeError:
        raise LiveLinkDecodeError("bad_name", "the device id or subject name is not UTF-8") from None
    at += name_len
    frame, subframe, num, den = _TIME.unpack_from(data, at)
    at += _TIME.size
    rest = len(data) - at
    values = None
    if rest and not (rest == 1 and data[at] == 0):  # a count of 0 and no values is no face, too
        if data[at] != VALUE_COUNT:
            raise LiveLinkDecodeError("wrong_count", f"{data[at]} values, the ARKit layout has {VALUE_COUNT}")
        if rest != _VALUES.size:
            raise LiveLinkDecodeError("wrong_length", f"{rest} bytes after the header, {_VALUES.size} expected")
        values = np.array(_VALUES.unpack_from(data, at)[1:], np.float32)
    return LiveLinkPacket(device, subject, int(frame), float(subframe), (int(num), int(den)), values)
