"""NDI video out (``facerig serve --ndi NAME``): the rendered frames as an NDI source on the local network.

For vision mixers, OBS (with its NDI plugin), TouchDesigner, vMix, Resolume and Unreal's NDI plugin: they
list the source as ``HOST (NAME)``.  The binding is cyndilib (``pip install 'facerig[ndi]'``), whose wheel
carries NDI's own runtime library (libndi), so there is nothing else to install; NDI's discovery uses
mDNS (on Linux through avahi-daemon where it runs) or the IPs / discovery server named in NDI's own
config file (``$NDI_CONFIG_DIR/ndi-config.v1.json``, ``"networks": {"ips": "..."}``).

Without cyndilib, or where its runtime does not start, the output says so in one line at start and the
server serves on without it (:class:`facerig.sinks.base.SinkUnavailable`).  Frames go out as RGBX (the
rendered RGB with an opaque fourth byte, converted into a buffer this sink keeps), at the serve rate,
from the sink's own thread: ``write_video`` copies the frame and NDI compresses it (SpeedHQ) in the
call, never in the render loop.  NDI clocks nothing here (``clock_video`` off): the render loop owns the
clock.  A send that fails mid-run is counted (``failed``, the first logged, then one line every 10 s)
and the next frame is tried as usual.
"""

from __future__ import annotations

import logging
import time
from fractions import Fraction
from typing import Any

import numpy as np

from facerig.errors import FacerigError
from facerig.sinks.base import Frame, Sink, SinkUnavailable

log = logging.getLogger(__name__)

INSTALL = "pip install 'facerig[ndi]' (cyndilib, which carries NDI's runtime)"
LOG_EVERY_S = 10.0
CONNECTIONS_EVERY_S = 1.0  # how often the number of receivers is asked for (for the status)
MAX_NAME = 253  # NDI source names: keep them short and printable


def check_ndi_name(name: str, flag: str = "--ndi") -> str:
    """An NDI source name: printable, no ``(`` or ``)`` (NDI shows sources as ``HOST (NAME)``)."""
    if not name or len(name) > MAX_NAME or not name.isprintable() or any(c in name for c in "()"):
        raise FacerigError(f"{flag} {name!r}: an NDI source name is 1 to {MAX_NAME} printable characters "
                           f"without parentheses, e.g. --ndi facerig")
    return name


def to_rgbx(pixels: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 4) uint8 RGBX (the fourth byte 255), into ``out`` when it fits."""
    h, w = pixels.shape[:2]
    if out is None or out.shape != (h, w, 4):
        out = np.empty((h, w, 4), np.uint8)
        out[..., 3] = 255
    out[..., :3] = pixels[..., :3]
    return out


class NDISink(Sink):
    """Frames as an NDI source named by the endpoint (``--ndi NAME``), through cyndilib."""

    name = "ndi"
    flag = "--ndi"

    def _open(self) -> None:
        check_ndi_name(self.endpoint, self.flag)
        try:
            import cyndilib
        except ImportError as exc:
            raise SinkUnavailable(f"{self.flag} {self.endpoint}: NDI out needs cyndilib ({exc}); {INSTALL}. "
                                  f"NDI out stays off") from None
        except OSError as exc:  # the wheel is there but its libndi does not load
            raise SinkUnavailable(f"{self.flag} {self.endpoint}: NDI's runtime library does not load ({exc}); "
                                  f"NDI out stays off") from None
        self._lib = cyndilib
        self.fps = float(self.options.get("fps", 30.0))
        self.width = int(self.options.get("width", 0))
        self.height = int(self.options.get("height", 0))
        self._buffer: np.ndarray | None = None
        self._sender: Any = None
        self._size: tuple[int, int] | None = None
        self.failed = 0
        self.wrong_size = 0
        self.connections = 0
        self.last_error = ""
        self._next_log = 0.0
        self._next_connections = 0.0
        if self.width and self.height:
            self._start_sender(self.width, self.height)  # at start, so a runtime that fails says so now
        self.bound_endpoint = f"NDI source {self.endpoint!r} (RGBX)"

    def _start_sender(self, width: int, height: int) -> None:
        lib = self._lib
        try:
            sender = lib.Sender(self.endpoint, clock_video=False)
            vf = lib.VideoSendFrame()
            vf.set_resolution(width, height)
            vf.set_frame_rate(Fraction(self.fps).limit_denominator(1001))
            vf.set_fourcc(lib.FourCC.RGBX)
            sender.set_video_frame(vf)
            sender.open()
        except Exception as exc:  # noqa: BLE001 - cyndilib raises plain exceptions when NDI cannot start
            raise SinkUnavailable(f"{self.flag} {self.endpoint}: NDI did not start ({exc}); NDI out stays off") from None
        self._sender, self._size = sender, (width, height)
        log.info("%s: NDI source %r is %s, %dx%d at %g fps", self.flag, self.endpoint,
                 getattr(sender.source, "name", self.endpoint), width, height, self.fps)

    def _send(self, frame: Frame) -> bool:
        h, w = frame.pixels.shape[:2]
        if self._sender is None:
            self._start_sender(w, h)
        if (w, h) != self._size:
            self.wrong_size += 1  # the server's frames keep one size; a stray one is not sent
            return False
        self._buffer = to_rgbx(frame.pixels, self._buffer)
        try:
            ok = bool(self._sender.write_video(self._buffer.reshape(-1)))
        except Exception as exc:  # noqa: BLE001 - a failed send is counted, the stream goes on
            ok = False
            self._note_failure(str(exc) or type(exc).__name__)
        else:
            if not ok:
                self._note_failure("NDI refused the frame")
        now = time.monotonic()
        if now >= self._next_connections:
            self._next_connections = now + CONNECTIONS_EVERY_S
            try:
                self.connections = int(self._sender.get_num_connections(0.0))
            except Exception:  # noqa: BLE001 - only for the status
                pass
        return ok

    def _note_failure(self, what: str) -> None:
        self.failed += 1
        now = time.monotonic()
        if what != self.last_error or now >= self._next_log:
            log.warning("%s %s: sending a frame failed (%s; %d so far, counted; the stream goes on)",
                        self.flag, self.endpoint, what, self.failed)
            self.last_error, self._next_log = what, now + LOG_EVERY_S

    def _close(self) -> None:
        sender = getattr(self, "_sender", None)
        if sender is not None:
            try:
                sender.close()
            except Exception as exc:  # noqa: BLE001 - shutting down
                log.warning("%s %s: closing NDI failed (%s)", self.flag, self.endpoint, exc)
            self._sender = None

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "failed": getattr(self, "failed", 0), "wrong_size": getattr(self, "wrong_size", 0),
                "connections": getattr(self, "connections", 0), "source": self.endpoint}
