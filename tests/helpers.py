"""Helpers shared by tests (importable because pyproject sets pytest's pythonpath to tests/)."""

from __future__ import annotations

import socket


def free_port() -> int:
    """A port free for both UDP and TCP on 127.0.0.1 (OSC binds both)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
            t.bind(("127.0.0.1", 0))
            port = t.getsockname()[1]
            try:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
                    u.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


def make_face_video(path, n_frames: int = 24, size: int = 256, blank: tuple[int, ...] = (), fps: int = 25,
                    yaw_deg: float = 8.0):
    """An H.264 clip of the demo head rendered by the project's renderer, turning a little and opening
    its mouth; frames in ``blank`` show no face.  Returns the rotation angles (degrees) per frame."""
    import math

    import av
    import numpy as np

    from facerig.head import demo_head_path, load_head
    from facerig.plugins import Registry
    from facerig.render import Renderer
    from facerig.runtime import load_region_models

    head = load_head(demo_head_path())
    models = load_region_models(head, Registry())
    r = Renderer(head.triangles, head.uvs, head.spec.camera, (size, size), samples=4)
    r.program["ambient"].value = 0.85
    angles = []
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width = stream.height = size
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "18", "preset": "ultrafast"}
        for i in range(n_frames):
            a = yaw_deg * math.sin(2 * math.pi * i / n_frames)
            angles.append(a)
            tex = head.texture.copy()
            verts = head.vertices.copy()
            z = np.array([0.0, 1.5 * math.sin(math.pi * i / n_frames)], np.float32)
            patch, rv = models["mouth"].decode(z)
            x, y, w, h = head.region("mouth").roi
            tex[y : y + h, x : x + w] = (patch * 255).astype(np.uint8)
            verts[head.region_vertices["mouth"]] = rv
            c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
            rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], np.float32)
            r.set_texture(tex)
            img = r.render(verts @ rot.T).copy()
            if i in blank:
                img[:] = 40
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    r.release()
    return angles
