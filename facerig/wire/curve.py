"""ZeroMQ CURVE for facerig's ZeroMQ endpoints: encryption, and optionally a list of allowed clients.

Off by default (every endpoint is on loopback).  When facerig serves beyond loopback, ``[zmq]
curve_secret_key`` names the server's secret certificate (``facerig keys DIR`` makes one, with a
client's): the control sockets (``--zmq-in``, ``--zmq-pull``) and the frame stream (``--zmq-out``) then
speak CURVE, so only a client holding the server's *public* key can connect, and what travels is
encrypted.  ``[zmq] curve_clients`` names a folder of client public certificates: then only those
clients are let in (ZeroMQ's ZAP authentication, run on a thread of the socket's context).

Certificates are ZeroMQ's own text files (``NAME.key`` public, ``NAME.key_secret`` secret), read with
pyzmq's ``zmq.auth``; pyzmq is imported inside the functions so discovery never needs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from facerig.errors import FacerigError


@dataclass(frozen=True)
class CurveOptions:
    """The server side: plain values, so they cross a spawn."""

    secret_key: str = ""  # the server's NAME.key_secret; "" = CURVE off
    clients: str = ""  # a folder of allowed clients' NAME.key files; "" = any client that has the server key

    @property
    def on(self) -> bool:
        return bool(self.secret_key)

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> CurveOptions:
        return cls(str(options.get("curve_secret_key", "") or ""), str(options.get("curve_clients", "") or ""))


def load_keys(path: str | Path, secret: bool) -> tuple[bytes, bytes | None]:
    """(public, secret) from a certificate file; FacerigError naming the file when it is not one (or, with
    ``secret``, when it holds no secret key)."""
    import zmq.auth

    p = Path(path)
    try:
        public, secret_key = zmq.auth.load_certificate(str(p))
    except (OSError, ValueError) as e:
        raise FacerigError(f"{p}: not a ZeroMQ certificate ({e}); make one with facerig keys DIR") from None
    if secret and not secret_key:
        raise FacerigError(f"{p}: holds no secret key (give the NAME.key_secret file, not NAME.key)")
    return public, secret_key


def make_keys(folder: str | Path, name: str) -> tuple[Path, Path]:
    """Write ``folder/NAME.key`` and ``folder/NAME.key_secret`` (a new key pair)."""
    import zmq.auth

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    public, secret = zmq.auth.create_certificates(str(folder), name)
    Path(secret).chmod(0o600)
    return Path(public), Path(secret)


def serve_curve(ctx: Any, sock: Any, options: CurveOptions) -> Any:
    """Make ``sock`` (before it binds) a CURVE server; returns the authenticator to stop at close (or None).

    With ``options.clients`` a ZAP authenticator on ``ctx`` admits only the clients whose public
    certificates are in that folder; without, any client that has the server's public key."""
    if not options.on:
        return None
    import zmq

    if not zmq.has("curve"):
        raise FacerigError("[zmq] curve_secret_key: this libzmq was built without CURVE (libsodium)")
    public, secret = load_keys(options.secret_key, secret=True)
    auth = None
    if options.clients:
        clients = Path(options.clients)
        if not clients.is_dir() or not any(clients.glob("*.key")):
            raise FacerigError(f"[zmq] curve_clients: {clients} is not a folder of client certificates (NAME.key)")
        from zmq.auth.thread import ThreadAuthenticator

        auth = ThreadAuthenticator(ctx)
        auth.start()
        auth.configure_curve(domain="*", location=str(clients))
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_server = True
    return auth


def connect_curve(sock: Any, server_key: str | Path, client_secret: str | Path) -> None:
    """Make ``sock`` (before it connects) a CURVE client of the server whose public certificate is
    ``server_key``, as the client ``client_secret``."""
    server_public, _ = load_keys(server_key, secret=False)
    public, secret = load_keys(client_secret, secret=True)
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_serverkey = server_public
