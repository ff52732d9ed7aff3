"""Helpers shared by tests (importable because pyproject sets pytest's pythonpath to tests/)."""

from __future__ import annotations

from facerig.runtime.netutil import free_port  # noqa: F401  (re-exported: tests import it from here)


def make_face_video(path, n_frames: int = 24, size: int = 256, blank: tuple[int, ...] = (), fps: int = 25,
                    yaw_deg: float = 8.0):
    """An H.264 clip of the demo head rendered by the project's renderer, turning a little and opening
    its mouth; frames in ``blank`` show no face.  Returns the rotation angles (degrees) per frame."""
    import math

    import av
    import numpy as np

    from facerig.head import demo_head_path, load_head
    from facerig.registry import Registry, load_region_models
    from facerig.render.renderer import Renderer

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
