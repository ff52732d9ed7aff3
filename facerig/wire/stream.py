"""The frame and mesh stream (SPEC §5b), defined once for the ZeroMQ sink and ``facerig tap``.

Multipart messages ``[topic, header, payload...]``; the header is UTF-8 JSON with ``"v": 1``; binary
numbers are little-endian.  Topics: ``frame`` (pixels), ``jpeg`` (the same frames as JPEG, header as for
``frame`` with ``"format": "jpeg"``; its own topic because ZeroMQ matches prefixes, so a topic starting
with ``frame`` would reach every ``frame`` subscriber too), ``mesh`` (V x 3 float32 vertices) and
``topology`` (triangles T x 3 int32 and UVs V x 2 float32, sent at start and every few seconds).
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

VERSION = 1
FRAME = b"frame"
JPEG = b"jpeg"
MESH = b"mesh"
TOPOLOGY = b"topology"
TOPICS = (FRAME, JPEG, MESH, TOPOLOGY)
PIXEL_FORMATS = {"rgb8": 3, "rgba8": 4}
JPEG_SOI = b"\xff\xd8"  # every JPEG file starts with its start-of-image marker


class WireError(ValueError):
    """A message that does not follow the stream format."""


def _header(fields: Mapping[str, Any]) -> bytes:
    return json.dumps({"v": VERSION, **fields}, separators=(",", ":")).encode()


def _head(head: Sequence[float] | None) -> dict[str, list[float]]:
    return {} if head is None else {"head": [round(float(x), 4) for x in head]}


def _latents(latents: Mapping[str, Sequence[float]]) -> dict[str, list[float]]:
    return {k: [float(x) for x in v] for k, v in latents.items()}


def encode_frame(
    pixels: np.ndarray,
    seq: int,
    t: float,
    latents: Mapping[str, Sequence[float]],
    control_seq: int,
    control_t: float,
    head: Sequence[float] | None = None,
) -> list[bytes | memoryview]:
    """(H, W, 3|4) uint8 pixels, top row first -> multipart ``frame`` message (no copy of the pixels).

    ``head`` (yaw, pitch, roll in degrees) adds the header field ``"head"``: the pose it was rendered with."""
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] not in (3, 4):
        raise WireError(f"frame pixels must be (H, W, 3|4) uint8, got {pixels.dtype} {pixels.shape}")
    h, w, c = pixels.shape
    header = _header({
        "seq": int(seq), "t": float(t), "width": int(w), "height": int(h),
        "format": "rgb8" if c == 3 else "rgba8", "latents": _latents(latents),
        "control_seq": int(control_seq), "control_t": float(control_t), **_head(head),
    })
    return [FRAME, header, memoryview(np.ascontiguousarray(pixels)).cast("B")]


def encode_jpeg(
    pixels: np.ndarray,
    seq: int,
    t: float,
    latents: Mapping[str, Sequence[float]],
    control_seq: int,
    control_t: float,
    quality: int = 85,
    head: Sequence[float] | None = None,
) -> list[bytes]:
    """(H, W, 3|4) uint8 pixels -> multipart ``jpeg`` message (baseline JPEG, 4:2:0; alpha is dropped).

    For consumers short of bandwidth: a 512x512 face is about 45 KB at quality 85 instead of 768 KB.
    """
    from PIL import Image

    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] not in (3, 4):
        raise WireError(f"frame pixels must be (H, W, 3|4) uint8, got {pixels.dtype} {pixels.shape}")
    h, w, _ = pixels.shape
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels[..., :3])).save(buf, "JPEG", quality=int(quality))
    header = _header({
        "seq": int(seq), "t": float(t), "width": int(w), "height": int(h), "format": "jpeg",
        "latents": _latents(latents), "control_seq": int(control_seq), "control_t": float(control_t),
        **_head(head),
    })
    return [JPEG, header, buf.getvalue()]


def jpeg_pixels(data: bytes) -> np.ndarray:
    """JPEG bytes -> (H, W, 3) uint8 pixels, top row first; WireError when they are not a JPEG."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            if img.format != "JPEG":
                raise WireError(f"jpeg payload is a {img.format} image")
            return np.asarray(img.convert("RGB"))
    except (OSError, UnidentifiedImageError, Image.DecompressionBombError) as exc:
        raise WireError(f"jpeg payload does not decode: {exc}") from None


def encode_mesh(
    vertices: np.ndarray,
    seq: int,
    t: float,
    latents: Mapping[str, Sequence[float]],
    control_seq: int,
    control_t: float,
    head: Sequence[float] | None = None,
) -> list[bytes | memoryview]:
    """(V, 3) vertices -> multipart ``mesh`` message, float32 little-endian, in the head's own frame
    (``head``, the pose, is a header field: a consumer applies it as the renderer does)."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    if v.ndim != 2 or v.shape[1] != 3:
        raise WireError(f"mesh vertices must be (V, 3), got {v.shape}")
    header = _header({
        "seq": int(seq), "t": float(t), "vertex_count": int(len(v)), "dtype": "float32",
        "latents": _latents(latents), "control_seq": int(control_seq), "control_t": float(control_t),
        **_head(head),
    })
    return [MESH, header, memoryview(v).cast("B")]


def encode_topology(triangles: np.ndarray, uvs: np.ndarray) -> list[bytes | memoryview]:
    tri = np.ascontiguousarray(triangles, dtype="<i4")
    uv = np.ascontiguousarray(uvs, dtype="<f4")
    header = _header({"vertex_count": int(len(uv)), "triangle_count": int(len(tri))})
    return [TOPOLOGY, header, memoryview(tri).cast("B"), memoryview(uv).cast("B")]


@dataclass(frozen=True, eq=False)
class Message:
    """A decoded stream message: its topic, header and the arrays its payload holds."""

    topic: bytes
    header: dict[str, Any]
    pixels: np.ndarray | None = None  # frame: (H, W, C) uint8; jpeg: (H, W, 3) with decode(..., decode_jpeg=True)
    jpeg: bytes | None = None  # jpeg (or a frame with "format": "jpeg"): the encoded image, as sent
    vertices: np.ndarray | None = None  # mesh: (V, 3) float32
    triangles: np.ndarray | None = None  # topology: (T, 3) int32
    uvs: np.ndarray | None = None  # topology: (V, 2) float32


def decode(parts: Sequence[bytes], decode_jpeg: bool = False) -> Message:
    """Multipart message -> :class:`Message`; WireError for anything that does not follow the format.

    A JPEG payload is kept as its bytes (``Message.jpeg``: saving it needs no re-encode); with
    ``decode_jpeg`` its pixels are decoded too and checked against the header's size.
    """
    if len(parts) < 2:
        raise WireError(f"expected at least 2 parts, got {len(parts)}")
    topic = bytes(parts[0])
    if topic not in TOPICS:
        raise WireError(f"unknown topic {topic!r}")
    try:
        header = json.loads(bytes(parts[1]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"header is not UTF-8 JSON: {exc}") from None
    if not isinstance(header, dict) or header.get("v") != VERSION:
        raise WireError(f"header must be an object with v={VERSION}")
    try:
        if topic == JPEG or (topic == FRAME and header.get("format") == "jpeg"):
            return _decode_jpeg(topic, header, parts, decode_jpeg)
        if topic == FRAME:
            fmt = header["format"]
            if fmt not in PIXEL_FORMATS:
                raise WireError(f"frame format {fmt!r} is not decoded here (known: rgb8, rgba8, jpeg)")
            h, w, c = int(header["height"]), int(header["width"]), PIXEL_FORMATS[fmt]
            data = bytes(parts[2]) if len(parts) == 3 else b""
            if len(data) != h * w * c:
                raise WireError(f"frame payload is {len(data)} bytes, header says {w}x{h}x{c}")
            return Message(topic, header, pixels=np.frombuffer(data, np.uint8).reshape(h, w, c))
        if topic == MESH:
            n = int(header["vertex_count"])
            data = bytes(parts[2]) if len(parts) == 3 else b""
            if header.get("dtype") != "float32" or len(data) != n * 12:
                raise WireError(f"mesh payload is {len(data)} bytes, header says {n} float32 vertices")
            return Message(topic, header, vertices=np.frombuffer(data, "<f4").reshape(n, 3))
        n, m = int(header["vertex_count"]), int(header["triangle_count"])
        if len(parts) != 4 or len(parts[2]) != m * 12 or len(parts[3]) != n * 8:
            raise WireError("topology parts do not match vertex_count / triangle_count")
        tri = np.frombuffer(bytes(parts[2]), "<i4").reshape(m, 3)
        uv = np.frombuffer(bytes(parts[3]), "<f4").reshape(n, 2)
        return Message(topic, header, triangles=tri, uvs=uv)
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, WireError):
            raise
        raise WireError(f"bad {topic.decode()} header: {exc!r}") from None


def _decode_jpeg(topic: bytes, header: dict[str, Any], parts: Sequence[bytes], pixels: bool) -> Message:
    if header.get("format") != "jpeg":
        raise WireError(f"jpeg header format is {header.get('format')!r}, not 'jpeg'")
    h, w = int(header["height"]), int(header["width"])
    data = bytes(parts[2]) if len(parts) == 3 else b""
    if not data.startswith(JPEG_SOI):
        raise WireError(f"{topic.decode()} payload ({len(data)} bytes) is not a JPEG")
    if not pixels:
        return Message(topic, header, jpeg=data)
    px = jpeg_pixels(data)
    if px.shape[:2] != (h, w):
        raise WireError(f"jpeg payload is {px.shape[1]}x{px.shape[0]}, header says {w}x{h}")
    return Message(topic, header, pixels=px, jpeg=data)
