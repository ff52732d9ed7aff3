"""The other side of the avatar bus, written from the protocols' descriptions (not from facerig's code), so
tests check facerig against the protocols rather than against itself:

- :func:`unity_euler`: Unity's ``Quaternion.Euler``, as a VMC sender computes a bone's rotation;
- :func:`read_osc`: a minimal OSC 1.0 reader (messages and bundles; types i f s), as a VMC receiver has;
- :class:`VMCReceiver`: a marionette's view of a VMC frame (the blend values applied at Apply, the head
  bone, OK and T);
- :func:`read_live_link`: a Live Link Face packet decoder after SPEC §5c.
"""

from __future__ import annotations

import math
import struct
from typing import Any


def unity_euler(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """Unity's ``Quaternion.Euler(x, y, z)`` (degrees): z, then x, then y about the world axes (q = qy qx qz)."""
    def axis(ax, deg):
        h = math.radians(deg) / 2
        return (ax[0] * math.sin(h), ax[1] * math.sin(h), ax[2] * math.sin(h), math.cos(h))

    def mul(a, b):
        ax, ay, az, aw = a
        bx, by, bz, bw = b
        return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)

    return mul(mul(axis((0, 1, 0), y), axis((1, 0, 0), x)), axis((0, 0, 1), z))


def _string(data: bytes, at: int) -> tuple[str, int]:
    end = data.index(b"\0", at)
    return data[at:end].decode("utf-8"), (end + 4) & ~3


def read_osc(data: bytes) -> list[tuple[str, list[Any]]]:
    """OSC 1.0: a packet is a message (address, type tags, arguments) or ``#bundle``, a time tag and
    size-prefixed elements; every field is padded to 4 bytes, numbers big-endian."""
    if data.startswith(b"#bundle\0"):
        out, at = [], 16
        while at < len(data):
            (size,) = struct.unpack_from(">i", data, at)
            out += read_osc(data[at + 4: at + 4 + size])
            at += 4 + size
        return out
    address, at = _string(data, 0)
    tags, at = _string(data, at)
    args: list[Any] = []
    for tag in tags[1:]:
        if tag == "i":
            args.append(struct.unpack_from(">i", data, at)[0])
            at += 4
        elif tag == "f":
            args.append(struct.unpack_from(">f", data, at)[0])
            at += 4
        elif tag == "s":
            s, at = _string(data, at)
            args.append(s)
        else:
            raise ValueError(f"type tag {tag!r} not read here")
    return [(address, args)]


class VMCReceiver:
    """A marionette: blend values accumulate and take effect at ``/VMC/Ext/Blend/Apply``."""

    def __init__(self) -> None:
        self.pending: dict[str, float] = {}
        self.applied: dict[str, float] = {}
        self.frames = 0
        self.bones: dict[str, tuple[float, ...]] = {}
        self.ok: int | None = None
        self.t: float | None = None
        self.root = False

    def feed(self, data: bytes) -> None:
        for address, args in read_osc(data):
            if address == "/VMC/Ext/Blend/Val":
                self.pending[args[0]] = args[1]
            elif address == "/VMC/Ext/Blend/Apply":
                self.applied.update(self.pending)
                self.pending.clear()
                self.frames += 1
            elif address == "/VMC/Ext/Bone/Pos":
                self.bones[args[0]] = tuple(args[1:8])
            elif address == "/VMC/Ext/Root/Pos":
                self.root = True
            elif address == "/VMC/Ext/OK":
                self.ok = args[0]
            elif address == "/VMC/Ext/T":
                self.t = args[0]


def read_live_link(data: bytes) -> dict[str, Any]:
    """SPEC §5c: uint32 LE version, 37-byte device id, then big-endian: int32 name length, the name, int32
    frame, float32 sub-frame, int32 fps numerator and denominator, uint8 count, count float32."""
    (version,) = struct.unpack_from("<I", data, 0)
    at = 4 + 37
    (n,) = struct.unpack_from(">i", data, at)
    at += 4
    subject = data[at: at + n].decode("utf-8")
    at += n
    frame, subframe, num, den = struct.unpack_from(">ifii", data, at)
    at += 16
    out = {"version": version, "device": data[4:41].rstrip(b"\0").decode("utf-8"), "subject": subject,
           "frame": frame, "subframe": subframe, "fps": (num, den), "values": None}
    if at < len(data):
        count = data[at]
        out["values"] = list(struct.unpack_from(f">{count}f", data, at + 1))
        assert at + 1 + 4 * count == len(data), "trailing bytes"
    return out
