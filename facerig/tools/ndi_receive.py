"""``python -m facerig.tools.ndi_receive NAME``: find an NDI source, receive its frames, say what came.

A receiver for checking ``facerig serve --ndi NAME`` without a vision mixer (cyndilib, the ``ndi`` extra):
it finds the source whose name ends in ``(NAME)``, receives frames as RGBA for ``--seconds`` or
``--frames``, prints one JSON line (frames, size, the mean colour, fps), and saves the last frame as a
PNG with ``--out``.  ``--ips 127.0.0.1`` makes NDI look for sources at those addresses (NDI's unicast
discovery, through a config file of its own) where mDNS does not reach, e.g. on a machine without
avahi-daemon: sender and receiver on one host need it there.  SIGTERM or Ctrl-C ends it with the summary.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path


def unicast_config(ips: str) -> Path:
    """A folder with an NDI config that looks for sources at ``ips`` (comma-separated); for NDI_CONFIG_DIR."""
    folder = Path(tempfile.mkdtemp(prefix="facerig-ndi-"))
    (folder / "ndi-config.v1.json").write_text(json.dumps({"ndi": {"networks": {"ips": ips}}}))
    return folder


def receive(name: str, seconds: float = 10.0, frames: int = 0, out: Path | None = None,
            stop: list[bool] | None = None) -> dict:
    """Receive from the source ``NAME`` until ``seconds`` pass or ``frames`` arrived -> the summary."""
    import numpy as np
    from cyndilib import Finder, FrameType, Receiver, RecvBandwidth, RecvColorFormat, VideoRecvFrame

    stop = stop if stop is not None else [False]
    deadline = time.monotonic() + seconds
    finder = Finder()
    finder.open()
    try:
        source = None
        while source is None and time.monotonic() < deadline and not stop[0]:
            finder.wait_for_sources(0.5)
            for n in finder.get_source_names():
                if n.endswith(f"({name})"):
                    source = finder.get_source(n)
        if source is None:
            return {"error": f"no NDI source ({name}) found", "sources": finder.get_source_names()}
        receiver = Receiver(color_format=RecvColorFormat.RGBX_RGBA, bandwidth=RecvBandwidth.highest)
        vf = VideoRecvFrame()
        receiver.set_video_frame(vf)
        receiver.set_source(source)
        count, first_t, last_t, size, mean, pixels, buf = 0, None, None, None, None, None, None
        while time.monotonic() < deadline and not stop[0] and not (frames and count >= frames):
            if not receiver.receive(FrameType.video, 200) & FrameType.video:
                continue
            now = time.monotonic()
            first_t = now if first_t is None else first_t
            last_t, count = now, count + 1
            w, h = vf.get_resolution()
            if buf is None or buf.size != vf.get_data_size():
                buf = np.empty(vf.get_data_size(), np.uint8)
            vf.fill_p_data(buf)  # copies the oldest buffered frame and frees its slot (else the buffer fills)
            pixels = buf[: h * vf.get_line_stride()].reshape(h, -1)[:, : w * 4].reshape(h, w, 4)[..., :3]
            size = [w, h]
        if pixels is not None:
            pixels = pixels.copy()
            mean = [round(float(c), 1) for c in pixels.reshape(-1, 3).mean(0)]
        fps = (count - 1) / (last_t - first_t) if count > 1 and last_t > first_t else None
        if out is not None and pixels is not None:
            from PIL import Image

            Image.fromarray(pixels).save(out)
        return {"source": source.name, "frames": count, "size": size, "mean_rgb": mean,
                "fps": None if fps is None else round(fps, 2)}
    finally:
        finder.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facerig.tools.ndi_receive", description=__doc__.split("\n\n")[0])
    p.add_argument("name", help="the source name given to facerig serve --ndi")
    p.add_argument("--seconds", type=float, default=10.0, help="give up / stop after this long (default 10)")
    p.add_argument("--frames", type=int, default=0, help="stop after this many frames (default: --seconds only)")
    p.add_argument("--out", type=Path, help="save the last frame here (PNG)")
    p.add_argument("--ips", help="look for sources at these addresses (comma-separated), e.g. 127.0.0.1")
    args = p.parse_args(argv)
    if args.ips:  # before cyndilib is imported: NDI reads its config when it starts
        os.environ["NDI_CONFIG_DIR"] = str(unicast_config(args.ips))
    stop = [False]

    def _stop(*_: object) -> None:
        stop[0] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        summary = receive(args.name, args.seconds, args.frames, args.out, stop)
    except ImportError as exc:
        print(f"ndi_receive: needs cyndilib ({exc}); pip install 'facerig[ndi]'", file=sys.stderr)
        return 1
    print(json.dumps(summary), flush=True)
    return 0 if summary.get("frames") else 1


if __name__ == "__main__":
    raise SystemExit(main())
