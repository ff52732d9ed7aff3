"""A short synthetic face clip made by the package itself: the demo head rendered turning a little and
opening its mouth, encoded as H.264.

It exists so that ``facerig prepare`` can be exercised anywhere facerig is installed (the tests, the wheel
check in CI) without shipping or downloading video: ``python -m facerig.demo.clip OUT.mp4``.  It needs
the GL renderer, torch (the demo head's mouth model) and PyAV (``facerig[capture]``).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger(__name__)


def make_face_video(path: str | Path, n_frames: int = 24, size: int = 256, blank: Sequence[int] = (),
                    fps: int = 25, yaw_deg: float = 8.0) -> list[float]:
    """Write an H.264 clip of the demo head, rendered by the project's renderer, turning by up to
    ``yaw_deg`` and opening its mouth along the mouth model's latent axis 1 (``1.5 sin(pi i / n)``);
    frames in ``blank`` show no face.  Returns the rotation angle (degrees) of each frame."""
    import numpy as np

    from facerig.capture.video import require_av
    from facerig.head import demo_head_path, load_head
    from facerig.registry import Registry, load_region_models
    from facerig.render.renderer import Renderer

    av = require_av()
    head = load_head(demo_head_path())
    models = load_region_models(head, Registry())
    r = Renderer(head.triangles, head.uvs, head.spec.camera, (size, size), samples=4)
    r.program["ambient"].value = 0.85
    blank = set(blank)
    angles = []
    try:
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
    finally:
        r.release()
    return angles


def _frame_list(value: str) -> list[int]:
    try:
        return [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected frame numbers such as 3,4,5, got {value!r}") from None


def _positive(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}")
    return n


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m facerig.demo.clip OUT.mp4 [--frames N] [--size PX] [--fps N] [--blank 3,4]``."""
    from facerig.errors import FacerigError

    parser = argparse.ArgumentParser(prog="python -m facerig.demo.clip",
                                     description="Render a short clip of the demo head (for trying facerig prepare).")
    parser.add_argument("out", type=Path, metavar="OUT.mp4")
    parser.add_argument("--frames", type=_positive, default=30, help="number of frames (default 30)")
    parser.add_argument("--size", type=_positive, default=256, help="width = height in pixels (default 256)")
    parser.add_argument("--fps", type=_positive, default=25, help="frame rate (default 25)")
    parser.add_argument("--blank", type=_frame_list, default=[], metavar="I,J",
                        help="frames that show no face (default none)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="facerig.demo.clip: %(message)s")
    try:
        make_face_video(args.out, n_frames=args.frames, size=args.size, blank=args.blank, fps=args.fps)
    except FacerigError as exc:
        log.error("%s", exc)
        return 1
    log.info("wrote %s (%d frames, %dx%d)", args.out, args.frames, args.size, args.size)
    return 0


if __name__ == "__main__":
    sys.exit(main())
