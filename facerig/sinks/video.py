"""Live video out (``facerig serve --video-out URL|FILE``): H.264 as MPEG-TS over UDP, or to a file.

For a crew that takes the face into ffplay, VLC, OBS or a video mixer without writing a client.  H.264 is
encoded by libx264 through PyAV (which bundles FFmpeg) in this sink's own thread, so the render loop only
hands frames to the queue the Sink base class owns (drop oldest, counted).

- ``udp://HOST:PORT[?pkt_size=1316&ttl=N&connect=1]``: MPEG-TS in datagrams of ``pkt_size`` bytes (7
  TS packets, what fits an Ethernet MTU).  The datagrams go out through a socket this module owns, not
  FFmpeg's ``udp:`` protocol: FFmpeg's output stops for good after the first refused datagram (its I/O
  error is sticky), while here a refusal is counted and the stream goes on, so a receiver that starts
  later joins a running stream.  The socket is connected (``connect=0`` sends unconnected), which is what
  lets the kernel report a target that refuses (ICMP port unreachable: nobody listening there yet).  A
  host name that does not resolve is one warning line at start; frames are counted as dropped and the
  name is looked up again every ``RESOLVE_EVERY_S``.
- a file ``.ts`` (MPEG-TS), ``.mp4`` (fragmented: playable while it is written and after a crash) or
  ``.mkv`` (Matroska), written while serving and finished at shutdown.

Low latency: preset ``ultrafast``, tune ``zerolatency`` (no B-frames, no lookahead, one frame in, one
packet out), constant quality (``video_crf``) under a VBV cap (``video_maxrate_kbps``).  A receiver that
joins mid-stream shows a picture within about a second: x264 makes a keyframe every ``fps`` frames
(``keyint``, no scene cuts) and this sink forces one whenever ``video_keyint_s`` (1 s) of frame time has
passed without one (when the loop runs slower or faster than its nominal rate); every keyframe carries
the SPS and PPS in the stream (``repeat-headers=1``, in .mp4 and .mkv too, beside their global header)
and the muxer repeats its PAT and PMT (every 0.1 s, FFmpeg's default).
Timestamps are the frames' own finish times on the ``1/fps`` clock, so frames the queue dropped leave a
gap in time instead of speeding the video up.  An odd width or height is scaled to the even size H.264's
4:2:0 needs.
"""

from __future__ import annotations

import errno
import logging
import math
import socket
import time
import urllib.parse
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from facerig import FacerigError, Frame, Sink

log = logging.getLogger(__name__)

FILE_FORMATS = {".ts": "mpegts", ".mp4": "mp4", ".mkv": "matroska"}
CONTAINER_OPTIONS = {
    # moov first and a fragment per keyframe: a file cut short by a crash still plays
    "mp4": {"movflags": "frag_keyframe+empty_moov+default_base_moof"},
}
X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")
TS_PACKET = 188
DEFAULT_PKT_SIZE = 7 * TS_PACKET  # 1316: seven TS packets, the usual MPEG-TS-over-UDP datagram
UDP_QUERY_KEYS = ("pkt_size", "ttl", "connect")
RESOLVE_EVERY_S = 2.0  # how often a host name that did not resolve is tried again


@dataclass(frozen=True)
class UDPTarget:
    host: str
    port: int
    pkt_size: int = DEFAULT_PKT_SIZE
    ttl: int | None = None  # multicast TTL
    connect: bool = True


def parse_target(value: str, flag: str = "--video-out") -> UDPTarget | Path:
    """``udp://HOST:PORT[?...]`` -> UDPTarget, a ``.ts``/``.mp4``/``.mkv`` path -> Path; FacerigError else."""
    if "://" in value:
        url = urllib.parse.urlsplit(value)
        if url.scheme != "udp":
            raise FacerigError(f"{flag} {value}: only udp://HOST:PORT URLs (MPEG-TS) or a .ts/.mp4/.mkv file")
        try:
            port = url.port
        except ValueError:
            port = None
        if not url.hostname or port is None or not 0 < port < 65536:
            raise FacerigError(f"{flag} {value}: expected udp://HOST:PORT, e.g. udp://127.0.0.1:1234")
        query = urllib.parse.parse_qs(url.query, keep_blank_values=True)
        unknown = sorted(set(query) - set(UDP_QUERY_KEYS))
        if unknown:
            raise FacerigError(f"{flag} {value}: unknown option {unknown[0]!r} (known: {', '.join(UDP_QUERY_KEYS)})")

        def number(key: str, default: int | None, low: int, high: int) -> int | None:
            if key not in query:
                return default
            try:
                n = int(query[key][-1])
            except ValueError:
                n = low - 1
            if not low <= n <= high:
                raise FacerigError(f"{flag} {value}: {key} must be an integer in {low}..{high}")
            return n

        pkt = number("pkt_size", DEFAULT_PKT_SIZE, TS_PACKET, 65000)
        if pkt % TS_PACKET:
            raise FacerigError(f"{flag} {value}: pkt_size must be a multiple of {TS_PACKET} (the TS packet size)")
        return UDPTarget(url.hostname, port, pkt, number("ttl", None, 0, 255), bool(number("connect", 1, 0, 1)))
    path = Path(value).expanduser()
    if path.suffix.lower() not in FILE_FORMATS:
        raise FacerigError(f"{flag} {value}: a file must end in .ts, .mp4 or .mkv (or use udp://HOST:PORT)")
    return path


class _UDPWriter:
    """The file object PyAV's MPEG-TS muxer writes into: whole ``pkt_size`` datagrams on our own socket.

    ``write`` never raises (an exception there would make FFmpeg's I/O error sticky and end the stream):
    what the kernel refuses is counted and dropped.  ``flush`` sends the tail of a frame's packets.
    """

    def __init__(self, target: UDPTarget) -> None:
        self.target = target
        self.sock: socket.socket | None = None
        self.address: tuple[Any, ...] | None = None
        self.resolve_error = ""
        self._next_resolve = 0.0
        self._buf = bytearray()
        self.datagrams = 0
        self.bytes = 0
        self.refused = 0  # datagrams the kernel refused (ICMP port unreachable: nobody listening yet)
        self.failed = 0  # datagrams that failed otherwise (no route, ...)
        self.unresolved = 0  # bytes dropped because the host name did not resolve
        self.last_error = ""
        self._frame_failed = False

    def resolve(self) -> bool:
        """Look the host up (again, at most every RESOLVE_EVERY_S) and open the socket; True when it is open."""
        if self.sock is not None:
            return True
        now = time.monotonic()
        if now < self._next_resolve:
            return False
        self._next_resolve = now + RESOLVE_EVERY_S
        t = self.target
        try:
            family, _, _, _, address = socket.getaddrinfo(t.host, t.port, type=socket.SOCK_DGRAM)[0]
        except (OSError, UnicodeError) as exc:
            self.resolve_error = str(exc)
            return False
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if t.ttl is not None:
                if family == socket.AF_INET6:
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, t.ttl)
                else:
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, t.ttl)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            if t.connect:
                sock.connect(address)
        except OSError as exc:
            sock.close()
            self.resolve_error = f"{address[0]}: {exc}"
            return False
        self.sock, self.address, self.resolve_error = sock, address, ""
        return True

    def write(self, data: bytes) -> int:
        self._buf += data
        pkt = self.target.pkt_size
        while len(self._buf) >= pkt:
            self._send(bytes(self._buf[:pkt]))
            del self._buf[:pkt]
        return len(data)

    def flush(self) -> None:
        if self._buf:
            self._send(bytes(self._buf))
            self._buf.clear()

    def frame_failed(self) -> bool:
        """Whether a datagram since the last call failed (the sink counts that frame as dropped)."""
        failed, self._frame_failed = self._frame_failed, False
        return failed

    def _send(self, datagram: bytes) -> None:
        if self.sock is None:
            self.unresolved += len(datagram)
            self._frame_failed = True
            return
        try:
            if self.target.connect:
                self.sock.send(datagram)
            else:
                self.sock.sendto(datagram, self.address)
        except OSError as exc:
            if exc.errno == errno.ECONNREFUSED:
                self.refused += 1
            else:
                self.failed += 1
            self._frame_failed = True
            if str(exc) != self.last_error:
                log.warning("video out udp://%s:%d: %s (counted; the stream goes on)",
                            self.target.host, self.target.port, exc)
                self.last_error = str(exc)
            return
        self.datagrams += 1
        self.bytes += len(datagram)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class VideoSink(Sink):
    """H.264 (libx264, low latency) as MPEG-TS over UDP, or into a .ts/.mp4/.mkv file, while serving."""

    name = "video"
    flag = "--video-out"

    def _open(self) -> None:
        try:
            import av
        except ImportError:
            raise FacerigError(f"{self.flag} needs PyAV (pip install av): it bundles FFmpeg with libx264") from None
        self._av = av
        o = self.options
        self.fps = float(o.get("fps", 30.0))
        self.keyint_s = float(o.get("video_keyint_s", 1.0))
        self.crf = int(o.get("video_crf", 23))
        self.maxrate_kbps = int(o.get("video_maxrate_kbps", 8000))
        self.preset = str(o.get("video_preset", "ultrafast"))
        self.threads = int(o.get("video_threads", 1))
        if not 0 < self.fps <= 1000 or not self.keyint_s > 0 or not 0 <= self.crf <= 51 or self.maxrate_kbps < 0:
            raise FacerigError(f"{self.flag}: bad encoder settings (fps {self.fps}, keyint_s {self.keyint_s}, "
                               f"crf {self.crf}, maxrate_kbps {self.maxrate_kbps})")
        if self.preset not in X264_PRESETS:
            raise FacerigError(f"{self.flag}: video_preset must be one of {', '.join(X264_PRESETS)}")
        self.target = parse_target(self.endpoint, self.flag)
        self._writer: _UDPWriter | None = None
        self._container: Any = None
        self._stream: Any = None
        self._size: tuple[int, int] | None = None
        self._t0: float | None = None
        self._last_pts = -1
        self._last_key_t: float | None = None
        self.frames_encoded = 0
        self.keyframes = 0
        self.unresolved_frames = 0
        self.refused_frames = 0
        if isinstance(self.target, UDPTarget):
            self._writer = _UDPWriter(self.target)
            if not self._writer.resolve():
                log.warning("%s udp://%s:%d: cannot resolve %r (%s); frames are counted as dropped and the "
                            "name is tried again every %g s", self.flag, self.target.host, self.target.port,
                            self.target.host, self._writer.resolve_error, RESOLVE_EVERY_S)
            self._container = av.open(self._writer, "w", format="mpegts", options={"flush_packets": "1"})
            self.bound_endpoint = f"udp://{self.target.host}:{self.target.port} (MPEG-TS, H.264)"
        else:
            path = self.target
            if not path.parent.is_dir():
                raise FacerigError(f"{self.flag} {path}: folder {path.parent} does not exist")
            fmt = FILE_FORMATS[path.suffix.lower()]
            try:
                self._container = av.open(str(path), "w", format=fmt, options=CONTAINER_OPTIONS.get(fmt, {}))
            except (OSError, av.FFmpegError) as exc:
                raise FacerigError(f"{self.flag} {path}: cannot write it ({exc})") from None
            self.bound_endpoint = f"{path} ({fmt}, H.264)"

    @property
    def keyint(self) -> int:
        """x264's keyframe interval in frames: one per second at the nominal rate (at least 1)."""
        return max(1, math.ceil(self.fps * self.keyint_s))

    def _add_stream(self, width: int, height: int) -> None:
        rate = Fraction(self.fps).limit_denominator(1001)
        s = self._container.add_stream("libx264", rate=rate)
        s.width, s.height, s.pix_fmt = width, height, "yuv420p"
        s.codec_context.time_base = 1 / rate
        params = [f"keyint={self.keyint}", f"min-keyint={self.keyint}", "scenecut=0", "repeat-headers=1",
                  "bframes=0"]
        if self.maxrate_kbps:
            params += [f"vbv-maxrate={self.maxrate_kbps}", f"vbv-bufsize={max(1, self.maxrate_kbps // 2)}"]
        s.options = {"preset": self.preset, "tune": "zerolatency", "crf": str(self.crf),
                     "threads": str(self.threads), "x264-params": ":".join(params)}
        self._stream, self._size, self._rate = s, (width, height), rate

    def _send(self, frame: Frame) -> bool:
        av = self._av
        writer = self._writer
        if writer is not None and writer.sock is None:
            if not writer.resolve():
                self.unresolved_frames += 1  # nowhere to send: not encoded (the stream restarts on a keyframe)
                self._last_key_t = None
                return False
            log.info("%s: %s resolved to %s; streaming", self.flag, self.target.host, writer.address[0])
        h, w = frame.pixels.shape[:2]
        if self._stream is None:
            self._add_stream(w - w % 2, h - h % 2)
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame.pixels[..., :3]), format="rgb24")
        vf = vf.reformat(width=self._size[0], height=self._size[1], format="yuv420p")
        if self._t0 is None:
            self._t0 = frame.t
        pts = max(self._last_pts + 1, round((frame.t - self._t0) * self._rate))
        vf.pts, self._last_pts = pts, pts
        # Half a frame early, so a loop at exactly the nominal rate is not pushed a frame past the second.
        if self._last_key_t is None or frame.t - self._last_key_t >= self.keyint_s - 0.5 / self.fps:
            vf.pict_type = av.video.frame.PictureType.I
        for packet in self._stream.encode(vf):
            self._mux(packet, frame.t)
        self.frames_encoded += 1
        if writer is not None:
            writer.flush()
            if writer.frame_failed():
                self.refused_frames += 1
                return False
        return True

    def _mux(self, packet: Any, t: float) -> None:
        if packet.is_keyframe:
            self.keyframes += 1
            self._last_key_t = t
        self._container.mux(packet)

    def _close(self) -> None:
        container = getattr(self, "_container", None)
        if container is None:
            return
        try:
            if self._stream is not None:
                for packet in self._stream.encode(None):
                    self._mux(packet, time.time())
            container.close()
            if self._writer is not None:
                self._writer.flush()
        except Exception as exc:  # noqa: BLE001 - shutting down: say what was lost, do not raise
            log.warning("%s %s: closing the stream failed (%s)", self.flag, self.endpoint, exc)
        finally:
            self._container = None
            if self._writer is not None:
                self._writer.close()

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {**super().stats(), "encoded": getattr(self, "frames_encoded", 0),
                               "keyframes": getattr(self, "keyframes", 0)}
        writer = getattr(self, "_writer", None)
        if writer is not None:
            out.update(datagrams=writer.datagrams, bytes=writer.bytes, refused=writer.refused,
                       failed=writer.failed, refused_frames=self.refused_frames,
                       unresolved_frames=self.unresolved_frames, resolved=writer.sock is not None)
        return out
