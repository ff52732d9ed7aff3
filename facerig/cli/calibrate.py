"""``facerig calibrate SOURCE``: record a performer's neutral and range for the capture source.

The same recording ``/facerig/calibrate`` makes while serving (README, "Live capture"): the next
``--seconds`` of frames with a face from SOURCE (a camera, a video file, a ZeroMQ frame stream), neutral
first, then a range of motion; written to ``--out`` (default the show folder's
``capture-calibration.json``, which ``facerig serve --capture`` reads at start).  Use it before the show
when the camera is free; while serving, send ``/facerig/calibrate`` instead (``facerig send
/facerig/calibrate 3``).  Importing this module is light (argparse only).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from facerig.cli.argtypes import positive_float


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "calibrate", help="record a capture performer's neutral face and range of motion",
        description="Read SOURCE (a camera /dev/videoN or N, a video file, or a ZeroMQ frame stream tcp://...) "
                    "and record the next --seconds of frames with a face: hold a neutral face first (the first "
                    "fifth of the window), then move brows, eyes, jaw, lips and smile. The neutral and each "
                    "axis's range are written to --out, which facerig serve --capture reads at start.")
    p.add_argument("source", metavar="SOURCE", help="camera, video file or tcp:// frame stream")
    p.add_argument("--head", type=Path, help="head folder (default: the built-in demo head)")
    p.add_argument("--mode", choices=("encoder", "landmarks"), default="landmarks",
                   help="capture mode to calibrate (encoder also records the neutral latents; default landmarks)")
    p.add_argument("--seconds", type=positive_float, default=3.0, help="length of the recording (default 3)")
    p.add_argument("--out", type=Path, help="calibration file (default SHOW/capture-calibration.json)")
    p.add_argument("--show", type=Path, default=Path("facerig-show"), help="show folder (default ./facerig-show)")
    p.add_argument("--curve-server-key", type=Path, metavar="FILE",
                   help="a tcp:// SOURCE that speaks CURVE: its server's public key (server.key)")
    p.add_argument("--curve-client-key", type=Path, metavar="FILE",
                   help="... and this client's secret key (NAME.key_secret, from facerig keys DIR --client NAME)")
    return p


def run(args: argparse.Namespace) -> int:
    from facerig.capture.facemesh import require_capture

    require_capture()
    import threading

    import numpy as np

    from facerig.capture.live import LiveOptions, LivePipeline
    from facerig.capture.sources import open_source
    from facerig.control.calibration import calibrate, save_calibration
    from facerig.errors import FacerigError
    from facerig.head import demo_head_path

    out = args.out or args.show / "capture-calibration.json"
    if bool(args.curve_server_key) != bool(args.curve_client_key):
        raise FacerigError("--curve-server-key and --curve-client-key go together")
    curve = (str(args.curve_server_key), str(args.curve_client_key)) if args.curve_server_key else None
    if curve is not None:
        from facerig.wire.curve import load_keys

        load_keys(curve[0], secret=False)  # a file that is not a key: one line now, not a reader that retries
        load_keys(curve[1], secret=True)
    pipeline = LivePipeline(args.head or demo_head_path(), LiveOptions(mode=args.mode))
    source = open_source(args.source, curve=curve)
    stop = threading.Event()
    reader = threading.Thread(target=source.run, args=(stop,), name="facerig-calibrate-reader", daemon=True)
    reader.start()
    feats, heads, lat = [], [], []
    started = None
    last = -1
    deadline = time.monotonic() + args.seconds + 30.0  # a source that never shows a face
    try:
        print(f"calibrating from {args.source}: hold a neutral face, then move for {args.seconds:g} s")
        while time.monotonic() < deadline:
            item = source.newest(last, timeout=0.2)
            if item is None:
                if source.stats()["state"] == "ended":
                    break
                continue
            last = item.seq
            res = pipeline.process(item.rgb, item.seq, item.t)
            if not res.face:
                continue
            started = item.t if started is None else started
            if item.t - started > args.seconds:
                break
            feats.append(res.features)
            heads.append(res.head)
            if res.latents:
                lat.append(res.latents)
    finally:
        stop.set()
        reader.join(timeout=5)
        pipeline.close()
    latents = {r: np.array([x[r] for x in lat]) for r in lat[0]} if lat else {}
    try:
        cal = calibrate(np.array(feats), np.array(heads) if heads else None, latents, seconds=args.seconds)
    except ValueError as exc:
        raise FacerigError(f"{args.source}: {exc}") from None
    save_calibration(cal, out)
    print(f"{cal.samples} frames -> {out}")
    return 0
