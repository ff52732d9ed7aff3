"""A virtual camera (``facerig serve --vcam [DEVICE]``): the rendered frames as a webcam other programs open.

For video calls, OBS's *Video Capture Device*, browsers, Zoom: anything that takes a camera takes the face.
Through pyvirtualcam (``pip install 'facerig[vcam]'``), which on Linux writes into a v4l2loopback device
(``sudo modprobe v4l2loopback devices=1 exclusive_caps=1 card_label=facerig`` makes ``/dev/video0``, or
the next free number); on Windows and macOS pyvirtualcam's own backends (OBS's virtual camera) apply.
``--vcam`` alone (``auto``) takes the first loopback device, ``--vcam /dev/video7`` that one.

Without pyvirtualcam, or without a loopback device, the output says so in one line at start and the
server serves on without it (:class:`facerig.sinks.base.SinkUnavailable`).  The camera is opened at the
serve size (an odd width or height is cropped to the even size below: the loopback's YUV formats need
it) and rate; frames go in as RGB (pyvirtualcam converts them to the device's format in C) from the
sink's own thread, never paced by pyvirtualcam (the render loop owns the clock).  A write that fails
mid-run (the module unloaded, the device gone) is counted, the camera closed and opened again every
``REOPEN_EVERY_S`` while frames are counted as dropped; the render loop is never touched.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from facerig.errors import FacerigError
from facerig.sinks.base import Frame, Sink, SinkUnavailable

log = logging.getLogger(__name__)

INSTALL = "pip install 'facerig[vcam]' (pyvirtualcam)"
LOOPBACK_HINT = ("on Linux load v4l2loopback first: sudo modprobe v4l2loopback devices=1 exclusive_caps=1 "
                 "card_label=facerig")
REOPEN_EVERY_S = 2.0
LOG_EVERY_S = 10.0


def check_device(value: str, flag: str = "--vcam") -> str:
    """``auto`` (the first loopback device) or a device path / name; FacerigError for an empty one."""
    if not value or not value.isprintable():
        raise FacerigError(f"{flag} {value!r}: expected a device such as /dev/video0, or auto")
    return value


def even_size(width: int, height: int) -> tuple[int, int]:
    """The camera's size for frames of ``width`` x ``height``: even (YUV 4:2:x), at least 2 x 2."""
    return max(2, width - width % 2), max(2, height - height % 2)


def camera_frame(pixels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A rendered frame as the camera takes it: (h, w, 3) uint8 RGB, C-contiguous, cropped to ``size``
    (w, h) from the top-left (a frame at most one pixel larger each way: the even size)."""
    w, h = size
    view = pixels[:h, :w, :3]
    if view.shape[:2] != (h, w):
        raise ValueError(f"frame {pixels.shape[1]}x{pixels.shape[0]} is smaller than the camera's {w}x{h}")
    return np.ascontiguousarray(view, dtype=np.uint8)


class VirtualCameraSink(Sink):
    """Frames into a virtual camera (v4l2loopback on Linux) through pyvirtualcam."""

    name = "vcam"
    flag = "--vcam"

    def _open(self) -> None:
        check_device(self.endpoint, self.flag)
        try:
            import pyvirtualcam
        except ImportError as exc:
            raise SinkUnavailable(f"{self.flag} {self.endpoint}: the virtual camera needs pyvirtualcam ({exc}); "
                                  f"{INSTALL}. The virtual camera stays off") from None
        self._lib = pyvirtualcam
        self.fps = float(self.options.get("fps", 30.0))
        width, height = int(self.options.get("width", 512)), int(self.options.get("height", 512))
        self.size = even_size(width, height)
        if self.size != (width, height):
            log.info("%s: frames %dx%d are cropped to %dx%d (the camera's YUV needs an even size)", self.flag,
                     width, height, *self.size)
        self.device = "" if self.endpoint == "auto" else self.endpoint
        self._camera: Any = None
        self.failed = 0
        self.closed_frames = 0  # frames dropped while the camera was gone (between reopen attempts)
        self.reopened = 0
        self.last_error = ""
        self._next_open = 0.0
        self._next_log = 0.0
        try:
            self._camera = self._make_camera()
        except Exception as exc:  # noqa: BLE001 - pyvirtualcam raises RuntimeError, the backend others
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise SinkUnavailable(f"{self.flag} {self.endpoint}: no virtual camera ({first}); {LOOPBACK_HINT}. "
                                  f"The virtual camera stays off") from None
        self.bound_endpoint = f"virtual camera {self._camera.device} ({self.size[0]}x{self.size[1]}, RGB in)"

    def _make_camera(self) -> Any:
        w, h = self.size
        return self._lib.Camera(w, h, self.fps, fmt=self._lib.PixelFormat.RGB, device=self.device or None)

    def _send(self, frame: Frame) -> bool:
        if self._camera is None and not self._reopen():
            self.closed_frames += 1
            return False
        try:
            self._camera.send(camera_frame(frame.pixels, self.size))
        except Exception as exc:  # noqa: BLE001 - the device went away or refused: counted, reopened later
            self.failed += 1
            self._log(f"writing a frame failed ({exc}; {self.failed} so far, counted); the camera is opened "
                      f"again every {REOPEN_EVERY_S:g} s")
            self._drop_camera()
            return False
        return True

    def _reopen(self) -> bool:
        now = time.monotonic()
        if now < self._next_open:
            return False
        self._next_open = now + REOPEN_EVERY_S
        try:
            self._camera = self._make_camera()
        except Exception as exc:  # noqa: BLE001 - still gone: try again later
            self._log(f"the camera is still gone ({str(exc).splitlines()[0] if str(exc) else exc!r})")
            return False
        self.reopened += 1
        log.info("%s: virtual camera %s open again", self.flag, self._camera.device)
        return True

    def _drop_camera(self) -> None:
        camera, self._camera = self._camera, None
        self._next_open = time.monotonic() + REOPEN_EVERY_S
        if camera is not None:
            try:
                camera.close()
            except Exception:  # noqa: BLE001 - it is already broken
                pass

    def _log(self, what: str) -> None:
        now = time.monotonic()
        if what != self.last_error or now >= self._next_log:
            log.warning("%s %s: %s", self.flag, self.endpoint, what)
            self.last_error, self._next_log = what, now + LOG_EVERY_S

    def _close(self) -> None:
        if getattr(self, "_camera", None) is not None:
            self._drop_camera()

    def stats(self) -> dict[str, Any]:
        camera = getattr(self, "_camera", None)
        return {**super().stats(), "failed": getattr(self, "failed", 0),
                "closed_frames": getattr(self, "closed_frames", 0), "reopened": getattr(self, "reopened", 0),
                "open": camera is not None, "device": getattr(camera, "device", None) or self.endpoint}
