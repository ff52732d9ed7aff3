"""Receive facerig's frames and meshes with nothing but pyzmq and numpy (docs/consumers.md).

    python receive.py [tcp://127.0.0.1:5556] [--frames N] [--jpeg]

Keeps only the newest frame when it falls behind (small RCVHWM, drain without blocking), and reports
the frames it missed from the gaps in the header's seq: the server cannot see them.
"""

import argparse
import json

import numpy as np
import zmq

p = argparse.ArgumentParser()
p.add_argument("endpoint", nargs="?", default="tcp://127.0.0.1:5556")
p.add_argument("--frames", type=int, default=100)
p.add_argument("--jpeg", action="store_true", help="the jpeg topic instead of raw frames")
args = p.parse_args()

sock = zmq.Context().socket(zmq.SUB)
sock.setsockopt(zmq.RCVHWM, 2)  # never ZMQ_CONFLATE: it tears multipart messages
for topic in (b"jpeg" if args.jpeg else b"frame", b"mesh", b"topology"):
    sock.setsockopt(zmq.SUBSCRIBE, topic)
sock.connect(args.endpoint)

triangles = uvs = vertices = None
frames = missed = 0
last_seq = None
while frames < args.frames:
    newest = {}
    sock.poll()  # wait for something, then drain what is queued and keep the newest of each topic
    while True:
        try:
            topic, header, *payload = sock.recv_multipart(zmq.NOBLOCK)
        except zmq.Again:
            break
        newest[topic] = (json.loads(header), payload)
    if b"topology" in newest:
        h, (tri, uv) = newest[b"topology"]
        triangles = np.frombuffer(tri, "<i4").reshape(h["triangle_count"], 3)
        uvs = np.frombuffer(uv, "<f4").reshape(h["vertex_count"], 2)
    if b"mesh" in newest and triangles is not None:
        h, (data,) = newest[b"mesh"]
        vertices = np.frombuffer(data, "<f4").reshape(h["vertex_count"], 3)
    for topic in (b"frame", b"jpeg"):
        if topic not in newest:
            continue
        h, (data,) = newest[topic]
        if h["format"] == "jpeg":
            image = data  # a JPEG file's bytes: open(f"{h['seq']}.jpg", "wb").write(data)
        else:
            image = np.frombuffer(data, np.uint8).reshape(h["height"], h["width"], 3)
        if last_seq is not None and h["seq"] > last_seq + 1:
            missed += h["seq"] - last_seq - 1
        last_seq = h["seq"]
        frames += 1
        mesh = "" if vertices is None else f" mesh {len(vertices)} vertices {len(triangles)} triangles"
        print(f"frame {h['seq']} {h['width']}x{h['height']} {h['format']} latents {h['latents']} "
              f"missed {missed}{mesh}")
