"""``facerig tap``: subscribe to the frame or mesh stream, save PNG/OBJ, print rate and latency."""

from __future__ import annotations

import argparse
import signal
from pathlib import Path

from facerig.cli.argtypes import positive_float, positive_int


def add_parser(subparsers) -> argparse.ArgumentParser:
    t = subparsers.add_parser(
        "tap", help="subscribe to the frame, jpeg or mesh stream; save PNG/JPEG/OBJ; print rate and latency",
        description="Subscribe to facerig's ZeroMQ stream, print frame rate and control-to-frame latency each "
                    "second and a summary at the end (missed: gaps in the frames' seq, the frames this "
                    "subscriber did not get); with --out, save each frame as PNG (--topic jpeg: as the JPEG "
                    "the server sent, which it encodes only while someone subscribes) or each mesh as OBJ.")
    t.add_argument("endpoint", nargs="?", default="tcp://127.0.0.1:5556", help="default tcp://127.0.0.1:5556")
    t.add_argument("--topic", choices=("frame", "jpeg", "mesh"), default="frame")
    t.add_argument("--frames", type=positive_int, help="stop after N messages (default: until Ctrl-C)")
    t.add_argument("--out", type=Path, help="folder to save frame_SEQ.png|.jpg / mesh_SEQ.obj into")
    t.add_argument("--timeout", type=positive_float, default=10.0, help="give up when nothing arrives (s)")
    t.add_argument("--curve-server-key", type=Path, metavar="FILE",
                   help="the server's public key (server.key from facerig keys) when its stream speaks CURVE")
    t.add_argument("--curve-client-key", type=Path, metavar="FILE",
                   help="this client's secret key (NAME.key_secret from facerig keys --client NAME)")
    return t


def run(args: argparse.Namespace) -> int:
    from facerig.tools.tap import tap

    stop = {"now": False}

    def _stop(_signum, _frame):
        stop["now"] = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    from facerig.errors import FacerigError

    if (args.curve_server_key is None) != (args.curve_client_key is None):
        raise FacerigError("facerig tap: --curve-server-key and --curve-client-key go together")
    curve = (args.curve_server_key, args.curve_client_key) if args.curve_server_key else None
    res = tap(args.endpoint, args.topic, args.frames, args.out, args.timeout,
              report=lambda line: print(line, flush=True), stop=lambda: stop["now"], curve=curve)
    print(f"tap: {res.summary()}" + (f"; saved {len(res.saved)} files to {args.out}" if args.out else ""))
    return 0
