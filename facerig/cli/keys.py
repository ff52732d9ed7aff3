"""``facerig keys DIR``: make ZeroMQ CURVE key pairs for the server and its clients.

Writes ``DIR/server.key`` (public: give it to every client) and ``DIR/server.key_secret`` (keep it on the
server; ``[zmq] curve_secret_key``), and one pair per ``--client NAME`` (``DIR/clients/NAME.key``, the
folder ``[zmq] curve_clients`` names, and ``DIR/NAME.key_secret`` for that client).  Existing files are
not overwritten.  Importing this module is light (argparse only).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "keys", help="make ZeroMQ CURVE keys for the server and its clients",
        description="Make a CURVE key pair for the server (DIR/server.key, DIR/server.key_secret) and one per "
                    "--client (DIR/clients/NAME.key, DIR/NAME.key_secret). Point [zmq] curve_secret_key at "
                    "DIR/server.key_secret and, to let in only the listed clients, [zmq] curve_clients at "
                    "DIR/clients.")
    p.add_argument("folder", metavar="DIR", type=Path, help="where to write the keys")
    p.add_argument("--client", action="append", default=[], metavar="NAME",
                   help="a client to make a key pair for (repeatable; letters, digits, - and _)")
    return p


def run(args: argparse.Namespace) -> int:
    from facerig.errors import FacerigError
    from facerig.wire.curve import make_keys

    for name in args.client:
        if not _NAME.fullmatch(name) or name == "server":
            raise FacerigError(f"facerig keys: --client {name!r}: use 1-64 letters, digits, - or _ (not 'server')")
    folder: Path = args.folder
    made = []
    for name, where in [("server", folder)] + [(c, folder / "clients") for c in args.client]:
        if (folder / f"{name}.key_secret").exists() or (where / f"{name}.key").exists():
            raise FacerigError(f"facerig keys: {name}'s keys already exist in {folder}; not overwriting them")
        public, secret = make_keys(where, name)
        if where != folder:
            secret = secret.rename(folder / secret.name)
        made += [public, secret]
    for path in made:
        print(path)
    return 0
