"""docs/consumers.md's example clients, run against the real PUB sink on 127.0.0.1: the Python one always,
the Node.js one where node and the npm ``zeromq`` package are there (else skipped, saying why).  The
guide shows each file whole, so what is tested is what a reader copies.  A deliberate gap in the frames'
seq shows up as ``missed`` in the client's output: what a PUB stream lets a consumer see that the server
cannot."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from facerig.sinks.base import Frame, Topology
from facerig.sinks.zmq_pub import ZMQPubSink
from waiting import HANG_GUARD_S

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "consumers.md"
EXAMPLES = ROOT / "docs" / "examples"
TRIS = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
UVS = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
GAP = 10  # frames the feeder leaves out of seq once the client is subscribed


@pytest.fixture()
def stream():
    """A PUB sink fed 100 frames a second; once a frame subscriber is there, seq jumps by GAP once."""
    sink = ZMQPubSink("tcp://127.0.0.1:0", Topology(TRIS, UVS), options={"topology_every_s": 3600.0})
    sink.start()
    stop = threading.Event()

    def feed() -> None:
        seq, subscribed_at = 0, None
        verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
        while not stop.is_set():
            if subscribed_at is None and sink.stats()["subscriptions"].get("frame"):
                subscribed_at = seq
            if subscribed_at is not None and seq == subscribed_at + 20:
                seq += GAP
            px = np.full((6, 8, 3), seq % 256, np.uint8)
            sink.put(Frame(seq, time.time(), px, verts, {"eyes": (0.5, -1.0)}, seq, time.time()))
            seq += 1
            stop.wait(0.01)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        yield sink.bound_endpoint
    finally:
        stop.set()
        feeder.join()
        sink.stop()


def check_output(out: str, frames: int) -> None:
    lines = [line for line in out.splitlines() if line.startswith("frame ")]
    assert len(lines) == frames, out
    assert all(" 8x6 " in line and "eyes" in line for line in lines), out
    assert lines[-1].endswith("mesh 4 vertices 2 triangles"), out
    assert int(lines[-1].split("missed ")[1].split()[0]) >= GAP, out  # the gap the server made


def test_the_guide_shows_each_example_client_whole():
    guide = GUIDE.read_text()
    for name in ("receive.py", "receive.js"):
        assert (EXAMPLES / name).read_text().strip() in guide, f"docs/consumers.md does not show {name} as it is"


def test_the_python_example_client_receives_frames_and_meshes_and_reports_gaps(stream):
    res = subprocess.run([sys.executable, str(EXAMPLES / "receive.py"), stream, "--frames", "40"],
                         capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert res.returncode == 0, res.stderr
    check_output(res.stdout, 40)


def test_the_node_example_client_receives_frames_and_meshes_and_reports_gaps(stream):
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    probe = subprocess.run([node, "-e", "require('zeromq')"], capture_output=True, text=True, timeout=60)
    if probe.returncode != 0:
        pytest.skip("the npm package zeromq is not installed (npm install zeromq@6; NODE_PATH may point at it)")
    res = subprocess.run([node, str(EXAMPLES / "receive.js"), stream, "40"], capture_output=True, text=True,
                         timeout=HANG_GUARD_S)
    assert res.returncode == 0, res.stderr
    check_output(res.stdout, 40)
