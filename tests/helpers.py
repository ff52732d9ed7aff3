"""Helpers shared by tests (importable because pyproject sets pytest's pythonpath to tests/)."""

from __future__ import annotations

import contextlib

from facerig.demo.clip import make_face_video  # noqa: F401  (re-exported: the package makes the clip)
from facerig.runtime.netutil import free_port  # noqa: F401  (re-exported: tests import it from here)


def make_multiview_take(folder, n_frames: int = 16, size: int = 256, yaw_deg: float = 10.0):
    """A synchronised 3-camera take of the demo head (numpy renderer, unlit), cameras at -30/0/+30 deg
    around it, with its rig file.  Returns (video paths, rig path)."""
    import math
    from pathlib import Path

    import av
    import numpy as np

    from facerig.capture.camera import PinholeCamera, rodrigues
    from facerig.capture.multiview import render_view
    from facerig.capture.rig import save_rig
    from facerig.head import demo_head_path, load_head

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    head = load_head(demo_head_path())
    cams = []
    for a in (0.0, -30.0, 30.0):  # the reference camera first
        # World -> camera: turn the world by -a about y, then look at it frontally from 520 mm.
        e = np.eye(4)
        e[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ rodrigues(np.array([0.0, -math.radians(a), 0.0]))
        e[:3, 3] = [0.0, 0.0, 520.0]
        f = (size / 2) / math.tan(math.radians(30) / 2)
        cams.append(PinholeCamera(size, size, f, f, size / 2, size / 2, world_to_camera=e))
    rig = save_rig(folder / "rig.toml", cams, names=["centre", "left", "right"])
    paths = [folder / f"{n}.mp4" for n in ("centre", "left", "right")]
    containers = [av.open(str(p), "w") for p in paths]
    streams = []
    for c in containers:
        s = c.add_stream("libx264", rate=25)
        s.width = s.height = size
        s.pix_fmt = "yuv420p"
        s.options = {"crf": "16", "preset": "ultrafast"}
        streams.append(s)
    for i in range(n_frames):
        a = math.radians(yaw_deg * math.sin(2 * math.pi * i / n_frames))
        verts = head.vertices.astype(np.float64) @ rodrigues(np.array([0.0, a, 0.0])).T
        for cam, c, s in zip(cams, containers, streams, strict=True):
            img, _ = render_view(verts, head.triangles, head.uvs, head.texture, cam, background=0.15)
            frame = av.VideoFrame.from_ndarray((np.clip(img, 0, 1) * 255).astype(np.uint8), format="rgb24")
            for packet in s.encode(frame):
                c.mux(packet)
    for c, s in zip(containers, streams, strict=True):
        for packet in s.encode():
            c.mux(packet)
        c.close()
    return paths, rig


def list_sink(topology, queue_size: int = 8):
    """A started in-memory sink whose ``frames`` list collects what it was sent (its own thread sends)."""
    from facerig.sinks.base import Sink

    class ListSink(Sink):
        name = "list"

        def _open(self):
            self.frames = []

        def _send(self, frame):
            self.frames.append(frame)
            return True

    sink = ListSink("mem", topology, queue_size=queue_size)
    sink.start()
    return sink


@contextlib.contextmanager
def read_only_folder(folder):
    """``folder`` made unwritable for the duration: chmod 555, or for root (who ignores modes) the immutable
    attribute (``chattr +i``, ext4 and most local file systems); skips with the reason where neither holds."""
    import os
    import subprocess

    import pytest

    if os.geteuid() != 0:
        folder.chmod(0o555)
        try:
            yield
        finally:
            folder.chmod(0o755)
        return
    res = subprocess.run(["chattr", "+i", str(folder)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"root ignores folder modes, and chattr +i failed here: {res.stderr.strip() or res.returncode}")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(folder)], check=True)
