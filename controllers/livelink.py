"""Live Link Face in (SPEC §4, §5c): the iPhone app's ARKit-mode packets over UDP.

Off unless ``--livelink HOST:PORT`` names an address: the app sends to port 11111, which Unreal's own
receiver also uses (``--livelink 0.0.0.0:11111`` where Unreal is not on the same host, and point the
app at this machine).  Each packet's 52 coefficients go through the head's ARKit mapping, and
HeadYaw/HeadPitch/HeadRoll (radians, facerig's signs: :mod:`facerig.wire.pose`) become the head pose;
the eye rotations are not used (the eye latents' gaze comes from the eyeLook coefficients).

A packet without a face (the header alone) holds the face where it is and is counted as ``no_face``;
one of the wrong length or version, with non-finite values or a subject other than the ``subject``
option (when set), is dropped and counted under its reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from facerig import ControllerContext
from facerig.wire import livelink as wire
from facerig_controllers.avatar import UDPInput


class LiveLinkController(UDPInput):
    """Live Link Face over UDP; see the module docstring."""

    name: ClassVar[str] = "livelink"
    flag: ClassVar[str] = "--livelink"
    default_endpoint: ClassVar[str] = "127.0.0.1:11111"
    source: ClassVar[str] = "livelink"

    def __init__(self, endpoint: str | None, context: ControllerContext,
                 options: Mapping[str, Any] | None = None) -> None:
        super().__init__(endpoint, context, options)
        self.subject = str(self.options.get("subject", ""))
        self.last_subject: str | None = None
        self.last_frame: int | None = None

    def state_stats(self) -> dict[str, Any]:
        return {"subject": self.last_subject, "frame": self.last_frame}

    def handle_packet(self, data: bytes, now: float | None = None) -> None:
        self.count("received")
        try:
            packet = wire.decode(data)
        except wire.LiveLinkDecodeError as e:
            self.count_bad(e.reason, f"{e.detail} ({len(data)} bytes)")
            return
        if self.subject and packet.subject != self.subject:
            self.count_bad("other_subject", f"subject {packet.subject!r}, listening for {self.subject!r}")
            return
        self.last_subject, self.last_frame = packet.subject, packet.frame
        if packet.values is None:
            self.count("no_face")
            return
        if not np.isfinite(packet.values).all():
            self.count_bad("not_finite", "a coefficient or rotation is NaN or infinite")
            return
        self.count("frames")
        head = tuple(math.degrees(v) for v in packet.head_ypr_rad)
        self.emit_face(packet.coefficients, head, received=now)
