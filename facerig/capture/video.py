"""Reading video clips frame by frame with PyAV (which bundles FFmpeg's libraries; no ffmpeg program needed)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np

from facerig.capture.facemesh import missing_dependency
from facerig.errors import FacerigError


@dataclass(frozen=True)
class ClipInfo:
    path: Path
    width: int
    height: int
    fps: float
    frames: int  # as the container says; 0 when unknown


def require_av() -> ModuleType:
    """The ``av`` module (PyAV), or a one-line error that says what to install (``facerig[capture]``)."""
    try:
        import av
    except ImportError as exc:
        raise missing_dependency("video files (PyAV)", exc) from None
    return av


def probe(path: str | Path) -> ClipInfo:
    """Size, rate and frame count of a clip; FacerigError naming the file when it is not a readable video."""
    av = require_av()
    path = Path(path)
    if not path.is_file():
        raise FacerigError(f"{path}: no such video file")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise FacerigError(f"{path}: has no video stream")
            s = container.streams.video[0]
            fps = float(s.average_rate) if s.average_rate else 25.0
            return ClipInfo(path, int(s.codec_context.width), int(s.codec_context.height), fps, int(s.frames or 0))
    except av.error.FFmpegError as exc:
        raise FacerigError(f"{path}: not a readable video ({exc})") from None


def frames(path: str | Path) -> Iterator[np.ndarray]:
    """(H, W, 3) uint8 RGB frames in order.  A decode error mid-clip ends the clip with a FacerigError."""
    av = require_av()
    path = Path(path)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                yield frame.to_ndarray(format="rgb24")
    except av.error.FFmpegError as exc:
        raise FacerigError(f"{path}: decoding failed ({exc})") from None
