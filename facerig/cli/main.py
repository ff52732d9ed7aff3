"""The ``facerig`` command.  Every subcommand explains itself with ``--help``; bad flags and files give
one clear line on stderr and a non-zero exit, never a traceback."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from facerig import __version__
from facerig.cli.argtypes import positive_float, positive_int
from facerig.errors import FacerigError

log = logging.getLogger("facerig")

ENDPOINT_FLAGS = {
    "osc": "OSC in over UDP and TCP, HOST:PORT (default 127.0.0.1:9000)",
    "vmc": "VMC / ARKit blendshapes in, HOST:PORT (not built in this version: only 'none')",
    "zmq_in": "ZeroMQ control SUB endpoint (default tcp://127.0.0.1:5557)",
    "zmq_pull": "ZeroMQ control PULL endpoint (default tcp://127.0.0.1:5558)",
    "zmq_out": "ZeroMQ PUB endpoint for frames and meshes (default tcp://127.0.0.1:5556)",
    "web": "web control page, HOST:PORT (not built in this version: only 'none')",
    "midi": "MIDI input NAME|virtual|none (not built in this version: only 'none')",
}


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line that points at --help."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _size(value: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 512x512, got {value!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size {value} out of range (16..8192 per side)")
    return w, h


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="facerig", description="Drive a photoreal hybrid face model live (Paier et al. 2020).")
    p.add_argument("--version", action="version", version=f"facerig {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("serve", help="serve a head: controllers in, frames and meshes out",
                       description="Load a head and its region plugins, start the controllers and sinks, and "
                                   "render at a fixed rate. With no arguments it serves the built-in demo head. "
                                   "Ctrl-C or SIGTERM shuts down cleanly.")
    s.add_argument("--config", type=Path, help="serve config TOML (see configs/serve.toml)")
    s.add_argument("--head", type=Path, help="head folder (default: the built-in demo head)")
    s.add_argument("--frames", type=positive_int, help="render N frames, then shut down (exit 0)")
    s.add_argument("--fps", type=positive_float, help="frame rate (default 30)")
    s.add_argument("--size", type=_size, help="output WIDTHxHEIGHT (default 512x512)")
    for key, text in ENDPOINT_FLAGS.items():
        s.add_argument("--" + key.replace("_", "-"), dest=key, metavar="ENDPOINT", help=text + "; 'none' disables")

    t = sub.add_parser("tap", help="subscribe to the frame or mesh stream; save PNG/OBJ; print rate and latency",
                       description="Subscribe to facerig's ZeroMQ stream, print frame rate and control-to-frame "
                                   "latency each second and a summary at the end; with --out, save each frame "
                                   "as PNG (or each mesh as OBJ).")
    t.add_argument("endpoint", nargs="?", default="tcp://127.0.0.1:5556", help="default tcp://127.0.0.1:5556")
    t.add_argument("--topic", choices=("frame", "mesh"), default="frame")
    t.add_argument("--frames", type=positive_int, help="stop after N messages (default: until Ctrl-C)")
    t.add_argument("--out", type=Path, help="folder to save frame_SEQ.png / mesh_SEQ.obj into")
    t.add_argument("--timeout", type=positive_float, default=10.0, help="give up when nothing arrives (s)")

    se = sub.add_parser("send", help="send one OSC message; print the reply if one comes",
                        description="Send one OSC message. Arguments are typed by their form: int (-3), float "
                                    "(0.5), else string. Example: facerig send /facerig/eyes/xy -3 -3")
    se.add_argument("address", help="OSC address, e.g. /facerig/mouth/y or /facerig/ping")
    se.add_argument("args", nargs="*", help="arguments")
    se.add_argument("--to", default="127.0.0.1:9000", metavar="HOST:PORT", help="default 127.0.0.1:9000")
    se.add_argument("--tcp", action="store_true", help="send over TCP (SLIP framing) instead of UDP")
    se.add_argument("--timeout", type=positive_float, default=0.5, help="how long to wait for a reply (s)")

    pr = sub.add_parser("prepare", help="capture pipeline: videos of one performer -> head and region datasets",
                        description="Track a performer's face in one or more videos (several videos are several "
                                    "takes), fit the template, extract textures and write a dataset: DATASET/head/, "
                                    "per-region arrays, manifest.json, report.json and figures. Resumable: run it "
                                    "again to continue where it stopped.")
    pr.add_argument("videos", nargs="+", metavar="VIDEO")
    pr.add_argument("--out", required=True, metavar="DATASET", help="dataset folder (created or resumed)")
    pr.add_argument("--rig", metavar="FILE", help="camera calibration (TOML) for synchronised multi-view takes")
    pr.add_argument("--regions", metavar="FILE", help="region rectangles (default configs/regions.toml)")
    pr.add_argument("--texture-size", type=positive_int, default=512, help="texture width = height (default 512)")
    pr.add_argument("--max-frames", type=positive_int, help="use at most N frames per video (quick runs)")

    from facerig.cli import bench as bench_cli
    from facerig.cli import eval as eval_cli
    from facerig.cli import train as train_cli
    from facerig.models import encode

    train_cli.add_parser(sub)
    eval_cli.add_parser(sub)
    encode.add_parser(sub)
    bench_cli.add_parser(sub)

    sub.add_parser("plugins", help="list region models, controllers and sinks, with any load error",
                   description="List every discovered plugin of the facerig.region_model, facerig.controllers and "
                               "facerig.sinks entry-point groups, its distribution, and any load error.")
    return p


def _serve_config(args: argparse.Namespace):
    from facerig.runtime.config import ENDPOINTS, ServeConfig, load_serve_config

    cfg = load_serve_config(args.config) if args.config else ServeConfig()
    endpoints = cfg.endpoints
    for key in ENDPOINT_FLAGS:
        value = getattr(args, key)
        if value is not None:
            endpoints = dataclasses.replace(endpoints, **{key: value})
    for key, (_, plugin) in ENDPOINTS.items():
        value = getattr(endpoints, key)
        if plugin is None and value != "none":
            flag = "--" + key.replace("_", "-")
            raise FacerigError(f"{flag} {value}: this transport is not built in this version of facerig; "
                               f"use {flag} none")
    changes = {"endpoints": endpoints}
    if args.fps is not None:
        changes["fps"] = args.fps
    if args.size is not None:
        changes["width"], changes["height"] = args.size
    if args.head is not None:
        changes["head"] = str(args.head)
    return dataclasses.replace(cfg, **changes)


def cmd_serve(args: argparse.Namespace) -> int:
    from facerig.head import demo_head_path, load_head
    from facerig.registry import Registry
    from facerig.runtime.server import Server

    cfg = _serve_config(args)
    head = load_head(cfg.head or demo_head_path())
    server = Server(cfg, head, Registry())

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


def cmd_tap(args: argparse.Namespace) -> int:
    from facerig.tools.tap import tap

    stop = {"now": False}

    def _stop(_signum, _frame):
        stop["now"] = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    res = tap(args.endpoint, args.topic, args.frames, args.out, args.timeout,
              report=lambda line: print(line, flush=True), stop=lambda: stop["now"])
    print(f"tap: {res.summary()}" + (f"; saved {len(res.saved)} files to {args.out}" if args.out else ""))
    return 0


def cmd_send(args: argparse.Namespace) -> int:
    from facerig.tools.send import send

    try:
        reply = send(args.address, args.args, to=args.to, tcp=args.tcp, timeout=args.timeout)
    except ValueError as exc:
        raise FacerigError(str(exc)) from None
    except OSError as exc:
        raise FacerigError(f"cannot send to {args.to}: {exc.strerror or exc}") from None
    if reply is not None:
        address, values = reply
        print(" ".join([address, *(str(v) for v in values)]))
    return 0


def cmd_plugins(args: argparse.Namespace) -> int:
    from facerig.registry import Registry

    infos = Registry().all()
    if not infos:
        print("no plugins found (is facerig installed? pip install -e .)")
        return 1
    width = max(len(i.name) for i in infos)
    group = None
    for info in infos:
        if info.group != group:
            group = info.group
            print(f"{group}:")
        state = "ok" if info.ok else f"ERROR: {info.error}"
        print(f"  {info.name:<{width}}  {info.distribution} {info.version}  {info.value}  {state}")
    return 0


def cmd_prepare(args: argparse.Namespace) -> int:
    from facerig.capture.prepare import run_cli

    return run_cli(args.videos, args.out, args.rig, args.regions, args.texture_size, args.max_frames)


COMMANDS = {"prepare": cmd_prepare, "serve": cmd_serve, "tap": cmd_tap, "send": cmd_send, "plugins": cmd_plugins}


def _lazy(module: str) -> object:
    """A command whose module is imported only when it runs (keeps `facerig --help` and discovery light)."""

    def run(args: argparse.Namespace) -> int:
        import importlib

        return importlib.import_module(module).run(args)

    return run


COMMANDS["train"] = _lazy("facerig.cli.train")
COMMANDS["eval"] = _lazy("facerig.cli.eval")
COMMANDS["encode"] = _lazy("facerig.models.encode")
COMMANDS["bench"] = _lazy("facerig.cli.bench")


def main(argv: Sequence[str] | None = None) -> int:
    import os

    # torch's OpenMP threads spin-wait by default; on a 2-core machine shared with llvmpipe and the I/O
    # threads that turns a 0.1 s step into seconds.  Set before torch is imported anywhere.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="facerig: %(message)s" if not args.verbose else "%(asctime)s %(name)s: %(message)s")
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return COMMANDS[args.command](args)
    except FacerigError as exc:
        print(f"facerig {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
