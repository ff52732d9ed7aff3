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
