"""The frame/mesh/topology stream format: round trips and malformed messages."""

import json

import numpy as np
import pytest

from facerig.wire import stream


def test_frame_round_trip():
    px = np.random.default_rng(0).integers(0, 255, (4, 6, 3), dtype=np.uint8)
    parts = stream.encode_frame(px, 7, 123.5, {"eyes": (1.0, -2.0)}, 17, 100.25)
    msg = stream.decode([bytes(p) for p in parts])
    assert msg.topic == b"frame"
    h = msg.header
    assert h == {"v": 1, "seq": 7, "t": 123.5, "width": 6, "height": 4, "format": "rgb8",
                 "latents": {"eyes": [1.0, -2.0]}, "control_seq": 17, "control_t": 100.25}
    assert np.array_equal(msg.pixels, px)


def test_mesh_and_topology_round_trip():
    v = np.arange(12, dtype=np.float32).reshape(4, 3)
    msg = stream.decode([bytes(p) for p in stream.encode_mesh(v, 1, 2.0, {}, 3, 4.0)])
    assert msg.header["vertex_count"] == 4 and msg.header["dtype"] == "float32"
    assert np.array_equal(msg.vertices, v)
    assert bytes(stream.encode_mesh(v, 1, 2.0, {}, 3, 4.0)[2]) == v.astype("<f4").tobytes()  # little-endian
    tri = np.array([[0, 1, 2], [1, 2, 3]], np.int32)
    uv = np.zeros((4, 2), np.float32)
    top = stream.decode([bytes(p) for p in stream.encode_topology(tri, uv)])
    assert top.header == {"v": 1, "vertex_count": 4, "triangle_count": 2}
    assert np.array_equal(top.triangles, tri) and top.uvs.shape == (4, 2)


@pytest.mark.parametrize(
    "parts, message",
    [
        ([b"frame"], "at least 2 parts"),
        ([b"video", b"{}"], "unknown topic"),
        ([b"frame", b"\xff"], "not UTF-8 JSON"),
        ([b"frame", json.dumps({"v": 2}).encode()], "v=1"),
        ([b"frame", json.dumps({"v": 1, "format": "rgb8", "width": 2, "height": 2}).encode(), b"123"],
         "payload is 3 bytes"),
        ([b"frame", json.dumps({"v": 1, "format": "yuv", "width": 2, "height": 2}).encode(), b""], "format"),
        ([b"mesh", json.dumps({"v": 1}).encode(), b""], "bad mesh header"),
        ([b"topology", json.dumps({"v": 1, "vertex_count": 1, "triangle_count": 1}).encode(), b""],
         "topology parts"),
    ],
)
def test_malformed_messages_raise_wire_error(parts, message):
    with pytest.raises(stream.WireError, match=message):
        stream.decode(parts)


def _face(h: int = 48, w: int = 64) -> np.ndarray:
    """Smooth gradients and a block: what JPEG keeps well, so the round trip can be checked closely."""
    y, x = np.mgrid[0:h, 0:w]
    px = np.stack([x * 255 // w, y * 255 // h, np.full_like(x, 128)], -1).astype(np.uint8)
    px[10:30, 20:40] = (250, 40, 40)
    return px


def test_jpeg_round_trip_keeps_the_frame_header_with_format_jpeg():
    px = _face()
    parts = stream.encode_jpeg(px, 7, 123.5, {"eyes": (1.0, -2.0)}, 17, 100.25, quality=90)
    assert parts[0] == b"jpeg" and len(parts) == 3 and parts[2][:2] == b"\xff\xd8"
    msg = stream.decode([bytes(p) for p in parts])
    assert msg.header == {"v": 1, "seq": 7, "t": 123.5, "width": 64, "height": 48, "format": "jpeg",
                          "latents": {"eyes": [1.0, -2.0]}, "control_seq": 17, "control_t": 100.25}
    assert msg.jpeg == parts[2] and msg.pixels is None  # kept as sent; pixels only when asked for
    decoded = stream.decode([bytes(p) for p in parts], decode_jpeg=True).pixels
    assert decoded.shape == px.shape and np.abs(decoded.astype(int) - px).mean() < 3


def test_jpeg_drops_alpha_and_is_smaller_than_the_raw_frame():
    px = np.dstack([_face(), np.full((48, 64), 7, np.uint8)])
    parts = stream.encode_jpeg(px, 0, 0.0, {}, 0, 0.0)
    assert len(parts[2]) < px[..., :3].nbytes / 4
    assert stream.decode(parts, decode_jpeg=True).pixels.shape == (48, 64, 3)


def test_a_frame_topic_message_in_jpeg_format_decodes_too():
    """SPEC §5b lists "jpeg" among the frame topic's formats: a sender may use it there."""
    _, header, data = stream.encode_jpeg(_face(), 1, 2.0, {}, 3, 4.0)
    msg = stream.decode([b"frame", header, data], decode_jpeg=True)
    assert msg.topic == b"frame" and msg.jpeg == data and msg.pixels.shape == (48, 64, 3)


@pytest.mark.parametrize(
    "header, payload, message",
    [
        ({"format": "rgb8", "width": 64, "height": 48}, b"\xff\xd8", "not 'jpeg'"),
        ({"format": "jpeg", "width": 64, "height": 48}, b"\x89PNG....", "not a JPEG"),
        ({"format": "jpeg", "height": 48}, b"\xff\xd8", "bad jpeg header"),
        ({"format": "jpeg", "width": 64, "height": 48}, b"\xff\xd8garbage", "does not decode"),
        ({"format": "jpeg", "width": 32, "height": 48}, None, "header says 32x48"),
    ],
)
def test_malformed_jpeg_messages_raise_wire_error(header, payload, message):
    if payload is None:
        payload = stream.encode_jpeg(_face(), 0, 0.0, {}, 0, 0.0)[2]
    with pytest.raises(stream.WireError, match=message):
        stream.decode([b"jpeg", json.dumps({"v": 1, **header}).encode(), payload], decode_jpeg=True)
