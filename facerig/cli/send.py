"""``facerig send ADDRESS [ARGS...]``: one OSC message to a running server; prints the reply."""

from __future__ import annotations

import argparse

from facerig.cli.argtypes import positive_float
from facerig.errors import FacerigError


def add_parser(subparsers) -> argparse.ArgumentParser:
    se = subparsers.add_parser(
        "send", help="send one OSC message; print the reply if one comes",
        description="Send one OSC message. Arguments are typed by their form: int (-3), float (0.5), else "
                    "string. Example: facerig send /facerig/eyes/xy -3 -3")
    se.add_argument("address", help="OSC address, e.g. /facerig/mouth/y or /facerig/ping")
    se.add_argument("args", nargs="*", help="arguments")
    se.add_argument("--to", default="127.0.0.1:9000", metavar="HOST:PORT", help="default 127.0.0.1:9000")
    se.add_argument("--tcp", action="store_true", help="send over TCP (SLIP framing) instead of UDP")
    se.add_argument("--timeout", type=positive_float, default=0.5, help="how long to wait for a reply (s)")
    return se


def run(args: argparse.Namespace) -> int:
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
