"""Live Link Face in (SPEC §4, §5c): the iPhone app's ARKit-mode packets over UDP.

Off unless ``--livelink HOST:PORT`` names an address: the app sends to port 11111, which Unreal's own
receiver also uses (``--livelink 0.0.0.0:11111`` where Unreal is not on the same host, and point the
app at this machine).  Each packet's 52 coefficients go through the head's ARKit mapping, and
HeadYaw/HeadPitch/HeadRoll (radians, facerig's signs: :mod:`facerig.wire.pose`) become the head pose.
The gaze reaches the eye latents through the eyeLook coefficients; the ``gaze`` option says where those
come from: ``auto`` (the default) takes the packet's own, and where all eight are 0 while the eye
rotations are not (a sender that fills in the rotations only), the eye rotations converted
(:func:`facerig.wire.pose.eye_look_from_rotations`); ``coefficients`` the packet's only; ``rotations``
the eye rotations always.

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
from facerig.wire import pose
from facerig_controllers.avatar import UDPInput

GAZE_SOURCES = ("auto", "coefficients", "rotations")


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
        self.gaze = str(self.options.get("gaze", "auto"))
        if self.gaze not in GAZE_SOURCES:
            raise ValueError(f"livelink gaze: must be one of {', '.join(GAZE_SOURCES)}, got {self.gaze!r}")
        self.gaze_from_rotations = 0  # packets whose eyeLook coefficients came from the eye rotations
        self.last_subject: str | None = None
        self.last_frame: int | None = None

    def state_stats(self) -> dict[str, Any]:
        return {"subject": self.last_subject, "frame": self.last_frame, "gaze_from_rotations": self.gaze_from_rotations}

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
        self.emit_face(self._with_gaze(packet), head, received=now)

    def _with_gaze(self, packet: wire.LiveLinkPacket) -> np.ndarray:
        """The packet's coefficients, their eyeLook part from the eye rotations where ``gaze`` says so."""
        c = packet.coefficients
        if self.gaze == "coefficients":
            return c
        left, right = packet.eyes_yp_rad
        if self.gaze == "auto" and (np.any(c[list(pose.EYE_LOOK_INDICES)] > 1e-6)
                                    or not any(abs(v) > 1e-6 for v in (*left, *right))):
            return c
        c = np.array(c, np.float64)
        deg = (math.degrees(left[0]), math.degrees(left[1])), (math.degrees(right[0]), math.degrees(right[1]))
        for i, v in pose.eye_look_from_rotations(*deg).items():
            c[i] = v
        self.gaze_from_rotations += 1
        return c
