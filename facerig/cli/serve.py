"""``facerig serve``: load a head, start controllers and sinks, render at a fixed rate (SPEC §1, §4)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
from pathlib import Path

from facerig.cli.argtypes import positive_float, positive_int, size
from facerig.errors import FacerigError

log = logging.getLogger("facerig")

#: Endpoint flags (SPEC §1): each overrides the config's ``[endpoints]`` key of the same name.
ENDPOINT_FLAGS = {
    "osc": "OSC in over UDP and TCP, HOST:PORT (default 127.0.0.1:9000)",
    "vmc": "VMC in (OSC over UDP: ARKit blendshapes in any spelling, VRM presets, the head bone), HOST:PORT "
           "(default 127.0.0.1:39539)",
    "livelink": "Live Link Face in (the iPhone app's UDP packets), HOST:PORT (default none; the app sends to 11111, "
                "Unreal's own port: --livelink 0.0.0.0:11111 where Unreal is not on this host)",
    "zmq_in": "ZeroMQ control SUB endpoint (default tcp://127.0.0.1:5557)",
    "zmq_pull": "ZeroMQ control PULL endpoint (default tcp://127.0.0.1:5558)",
    "zmq_out": "ZeroMQ PUB endpoint for frames and meshes (default tcp://127.0.0.1:5556)",
    "video_out": "live video out, H.264 with low-latency settings: udp://HOST:PORT for MPEG-TS over UDP (e.g. "
                 "udp://127.0.0.1:1234; ffplay, VLC and OBS open it) or a .ts/.mp4/.mkv FILE written while serving "
                 "(default none)",
    "web": "the control page (manifolds, preview, show buttons, MIDI learn) and GET /status, HOST:PORT (default "
           "127.0.0.1:8000; bound beyond loopback, every request needs the token printed in the log)",
    "vmc_out": "VMC out to a marionette (the latents as ARKit blendshapes, the head bone), HOST:PORT (default "
               "none; never facerig's own --vmc address)",
    "livelink_out": "Live Link Face packets out (Unreal's Live Link takes facerig as a face), HOST:PORT (default "
                    "none; Unreal listens on 11111)",
    "ndi": "NDI video out: the frames as an NDI source called NAME (vision mixers, OBS, TouchDesigner list it); needs "
           "pip install 'facerig[ndi]' (without it, one line at start and the rest serves) (default none)",
    "midi": "MIDI in: all (every input port, also ones plugged in later; the default), a port NAME, or virtual "
            "(a port called facerig that other programs send to); mapping in configs/midi.toml",
    "capture": "live capture in: a camera (/dev/videoN or an index N), a video FILE (played at its own rate) or "
               "another facerig's ZeroMQ frame stream tcp://HOST:PORT (facerig connects); its heavy work runs in a "
               "process of its own (default none)",
}


def add_parser(subparsers) -> argparse.ArgumentParser:
    s = subparsers.add_parser(
        "serve", help="serve a head: controllers in, frames and meshes out",
        description="Load a head and its region plugins, start the controllers and sinks, and render at a fixed "
                    "rate. With no arguments it serves the built-in demo head. Ctrl-C or SIGTERM shuts down "
                    "cleanly.")
    s.add_argument("--config", type=Path, help="serve config TOML (see configs/serve.toml)")
    s.add_argument("--head", type=Path, help="head folder (default: the built-in demo head)")
    s.add_argument("--frames", type=positive_int, help="render N frames, then shut down (exit 0)")
    s.add_argument("--fps", type=positive_float, help="frame rate (default 30)")
    s.add_argument("--size", type=size, help="output WIDTHxHEIGHT (default 512x512)")
    s.add_argument("--show", metavar="DIR",
                   help="show folder: show.toml (presets, clips, cues) and takes/ (default ./facerig-show; created "
                        "only when something is saved or recorded); 'none' for no show")
    s.add_argument("--plate", metavar="FILE",
                   help="render the face over this background plate, an image at the head's camera (scaled to the "
                        "output height and centred), its border feathered into it; 'head' for the head's own plate "
                        "(the demo head's is the portrait it was built from); 'none' (the default) for the plain "
                        "background")
    for key, text in ENDPOINT_FLAGS.items():
        s.add_argument("--" + key.replace("_", "-"), dest=key, metavar="ENDPOINT", help=text + "; 'none' disables")
    s.add_argument("--vcam", nargs="?", const="auto", metavar="DEVICE",
                   help="a virtual camera other programs open as a webcam: the first v4l2loopback device (--vcam "
                        "alone) or DEVICE (e.g. /dev/video7); needs pip install 'facerig[vcam]' and, on Linux, "
                        "modprobe v4l2loopback (without either, one line at start and the rest serves); 'none' "
                        "disables (default)")
    s.add_argument("--capture-mode", choices=("encoder", "landmarks"),
                   help="how --capture drives the face: encoder (the head's region encoders: the performer the head "
                        "was trained on; the default) or landmarks (any performer: ARKit coefficients from the "
                        "landmarks, through the head's ARKit mapping)")
    s.add_argument("--capture-loop", action="store_true", help="a --capture video file starts again at its end")
    return s


def serve_config(args: argparse.Namespace):
    """The config file's settings (or the defaults) with the command line's flags applied on top."""
    from facerig.runtime.config import ENDPOINTS, ServeConfig, load_serve_config

    cfg = load_serve_config(args.config) if args.config else ServeConfig()
    endpoints = cfg.endpoints
    for key in (*ENDPOINT_FLAGS, "vcam"):
        value = getattr(args, key, None)
        if value is not None:
            endpoints = dataclasses.replace(endpoints, **{key: value})
    for key, (_, plugin) in ENDPOINTS.items():
        value = getattr(endpoints, key)
        if plugin is None and value != "none":
            flag = "--" + key.replace("_", "-")
            raise FacerigError(f"{flag} {value}: this transport is not built in this version of facerig; "
                               f"use {flag} none")
    if endpoints.video_out != "none":  # a bad URL or file kind is one line before anything loads
        from facerig.sinks.video import parse_target

        parse_target(endpoints.video_out)
    if endpoints.vmc_out != "none" or endpoints.livelink_out != "none":  # the same, for the avatar bus
        from facerig.sinks.avatar import check_vmc_out, parse_udp_target

        if endpoints.livelink_out != "none":
            parse_udp_target(endpoints.livelink_out, "--livelink-out")
        if endpoints.vmc_out != "none":
            check_vmc_out(endpoints.vmc_out, endpoints.vmc)
    if endpoints.ndi != "none":
        from facerig.sinks.ndi import check_ndi_name

        check_ndi_name(endpoints.ndi)
    if endpoints.vcam != "none":
        from facerig.sinks.vcam import check_device

        check_device(endpoints.vcam)
    changes = {"endpoints": endpoints}
    if getattr(args, "capture_mode", None) or getattr(args, "capture_loop", False):
        capture = cfg.capture
        if args.capture_mode:
            capture = dataclasses.replace(capture, mode=args.capture_mode)
        if args.capture_loop:
            capture = dataclasses.replace(capture, loop=True)
        changes["capture"] = capture
    if args.fps is not None:
        changes["fps"] = args.fps
    if args.size is not None:
        changes["width"], changes["height"] = args.size
    if args.head is not None:
        changes["head"] = str(args.head)
    if args.show is not None:
        changes["show"] = args.show
    if args.plate is not None:
        if not args.plate:
            raise FacerigError("--plate: expected an image file, 'head' or 'none'")
        changes["plate"] = args.plate
    return dataclasses.replace(cfg, **changes)


def run(args: argparse.Namespace) -> int:
    from facerig.head import demo_head_path, load_head
    from facerig.registry import Registry
    from facerig.runtime.server import Server

    cfg = serve_config(args)
    head = load_head(cfg.head or demo_head_path())
    capture_worker = None
    if cfg.endpoints.capture != "none":  # FaceMesh and PyAV are the capture extra's: one line when missing
        from facerig.capture.facemesh import require_capture
        from facerig.capture.live import run_worker as capture_worker

        require_capture()
    server = Server(cfg, head, Registry(), capture_worker=capture_worker)

    def _stop(signum, _frame):
        log.info("%s: shutting down", signal.Signals(signum).name)
        server.stop_event.set()

    old = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.start()
        log.info("serving head %r (%s) at %dx%d, %g fps; GL: %s", head.spec.name, head.root, cfg.width,
                 cfg.height, cfg.fps, server.renderer.gl_renderer)
        n = server.run(args.frames)
        log.info("rendered %d frames; %s", n, server.status_line())
    finally:
        server.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return 0
