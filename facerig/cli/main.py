"""The ``facerig`` command.  Each subcommand is one module of :mod:`facerig.cli` with ``add_parser``
(argparse only, so ``facerig --help`` stays light) and ``run`` (which imports what the command needs).
Bad flags and files give one clear line on stderr and a non-zero exit, never a traceback."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

from facerig import __version__
from facerig.errors import FacerigError

#: Subcommands in the order ``--help`` lists them; each is the module ``facerig.cli.<name>``.
SUBCOMMANDS = ("serve", "tap", "send", "midi", "keys", "calibrate", "prepare", "train", "map", "distill", "eval", "encode", "render", "bench",
               "plugins")


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line that points at --help."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _module(command: str):
    return importlib.import_module(f"facerig.cli.{command}")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="facerig", description="Drive a photoreal hybrid face model live (Paier et al. 2020).")
    p.add_argument("--version", action="version", version=f"facerig {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for command in SUBCOMMANDS:
        _module(command).add_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    # torch's OpenMP threads spin-wait by default; on a 2-core machine shared with llvmpipe and the I/O
    # threads that turns a 0.1 s step into seconds.  Set before torch is imported anywhere.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    # Log records go through a bounded queue to one writer thread: a stderr nobody reads must not block
    # the render loop (facerig.infra.logoutput).  Where logging is already set up (an embedding
    # program, pytest), it is left alone, as logging.basicConfig would.
    output = None
    if not logging.getLogger().handlers:
        from facerig.infra.logoutput import LogOutput

        output = LogOutput(sys.stderr, logging.DEBUG if args.verbose else logging.INFO,
                           "facerig: %(message)s" if not args.verbose else "%(asctime)s %(name)s: %(message)s").start()
    try:
        return _module(args.command).run(args)
    except FacerigError as exc:
        if output is not None:
            output.stop()  # what was logged before comes before the error line
            output = None
        print(f"facerig {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        if output is not None:
            output.stop()


if __name__ == "__main__":
    sys.exit(main())
