"""The VMC protocol's OSC addresses and a fast encoder for the frames facerig sends (SPEC §5c).

A VMC sender's frame, as facerig sends it, is one OSC bundle (time tag "immediately")::

    /VMC/Ext/Root/Pos  s "root"  f px py pz  f qx qy qz qw     identity: the face does not walk
    /VMC/Ext/Bone/Pos  s "Head"  f px py pz  f qx qy qz qw     the head pose (Unity quaternion)
    /VMC/Ext/Blend/Val s NAME  f VALUE                         x 52, every ARKit coefficient
    /VMC/Ext/Blend/Apply
    /VMC/Ext/OK        i 1                                     the model is loaded
    /VMC/Ext/T         f SECONDS                               the sender's clock

About 3 KB: one datagram (IP fragments it beyond the MTU; VMC receivers read whole datagrams).  The
messages' fixed parts are built once per name, so a frame costs one ``struct.pack`` per value.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

from facerig.wire import arkit
from facerig.wire.pose import ypr_to_unity_quaternion

ROOT_POS = "/VMC/Ext/Root/Pos"
BONE_POS = "/VMC/Ext/Bone/Pos"
BLEND_VAL = "/VMC/Ext/Blend/Val"
BLEND_APPLY = "/VMC/Ext/Blend/Apply"
OK = "/VMC/Ext/OK"
TIME = "/VMC/Ext/T"
HEAD_BONE = "Head"
NECK_BONE = "Neck"
#: A nominal Neck-to-Head offset (metres, Unity axes) for the head bone's position: receivers that copy
#: bone positions (EVMC4U's option) keep the head on the neck; most use only the rotation.
HEAD_OFFSET = (0.0, 0.1, 0.0)
DEFAULT_PORT = 39539  # a marionette (receiver) listens here
PERFORMER_PORT = 39540

__all__ = ["BLEND_APPLY", "BLEND_VAL", "BONE_POS", "OK", "ROOT_POS", "TIME", "FrameEncoder"]


def _osc_string(s: str) -> bytes:
    b = s.encode("utf-8") + b"\0"
    return b + b"\0" * (-len(b) % 4)


def _message(address: str, tags: str, fixed: bytes = b"") -> bytes:
    return _osc_string(address) + _osc_string("," + tags) + fixed


def _element(message: bytes) -> bytes:
    return struct.pack(">i", len(message)) + message


class FrameEncoder:
    """Encodes one VMC frame (see the module docstring) from 52 coefficients, a pose and a time."""

    def __init__(self, spelling: str = "lowerCamel") -> None:
        self.names = arkit.names(spelling)
        # Each Blend/Val element without its float: size prefix, address, ",sf", the padded name.
        self._blend_heads = []
        for name in self.names:
            head = _message(BLEND_VAL, "sf", _osc_string(name))
            self._blend_heads.append(struct.pack(">i", len(head) + 4) + head)
        self._root = _element(_message(ROOT_POS, "sfffffff", _osc_string("root"))
                              + struct.pack(">7f", 0, 0, 0, 0, 0, 0, 1))
        self._bone_head = _message(BONE_POS, "sfffffff", _osc_string(HEAD_BONE))
        self._tail = _element(_message(BLEND_APPLY, "")) + _element(_message(OK, "i", struct.pack(">i", 1)))
        self._time_head = _message(TIME, "f")

    def encode(self, coefficients: Sequence[float], ypr_deg: Sequence[float], t: float) -> bytes:
        """The frame's bundle: ``coefficients`` (52, canonical order), ``ypr_deg`` facerig's head pose."""
        q = ypr_to_unity_quaternion(*ypr_deg)
        parts = [b"#bundle\0", struct.pack(">Q", 1), self._root,
                 _element(self._bone_head + struct.pack(">7f", *HEAD_OFFSET, *q))]
        parts += [h + struct.pack(">f", float(v)) for h, v in zip(self._blend_heads, coefficients, strict=True)]
        parts += [self._tail, _element(self._time_head + struct.pack(">f", float(t)))]
        return b"".join(parts)
