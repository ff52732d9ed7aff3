"""A real ``facerig serve`` in a subprocess, for the end-to-end tests: start it on free loopback ports,
ask it for its status over OSC, stop it (SIGTERM; a kill only when the hang guard runs out)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

from facerig.errors import FacerigError
from facerig.tools.send import send
from helpers import free_port
from waiting import HANG_GUARD_S


def start_server(head: Path | str, *extra: str, env: dict[str, str] | None = None, cwd: Path | None = None,
                 zmq_in: str = "none", zmq_pull: str = "none", web: str = "none",
                 vmc: str = "none") -> tuple[subprocess.Popen, int, str]:
    """``facerig serve --head HEAD`` with OSC and the frame stream on free ports -> (process, OSC port,
    PUB endpoint).  The web page is off unless ``web`` names an address (its default port 8000 would collide
    between tests), and VMC in too unless ``vmc`` does (its default port 39539 likewise).  ``extra`` flags
    come last, so they can override these."""
    osc, pub = free_port(), f"tcp://127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "facerig", "serve", "--head", str(head), "--osc", f"127.0.0.1:{osc}",
           "--zmq-out", pub, "--zmq-in", zmq_in, "--zmq-pull", zmq_pull, "--web", web, "--vmc", vmc, *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
    return proc, osc, pub


def stop_server(proc: subprocess.Popen, stop: bool = True) -> tuple[int, str]:
    """SIGTERM (unless ``stop`` is False: a ``--frames`` run ends by itself), then (exit code, stderr)."""
    if stop and proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err


def server_status(osc: int) -> dict:
    """``/facerig/status`` over OSC, parsed."""
    reply = send("/facerig/status", [], to=f"127.0.0.1:{osc}", timeout=HANG_GUARD_S)
    assert reply is not None and reply[0] == "/facerig/status", "no status reply"
    return json.loads(reply[1][0])


def answers(osc: int) -> bool:
    """Whether the server answers a ping yet (for waiting until it is up)."""
    try:
        return send("/facerig/ping", [], to=f"127.0.0.1:{osc}", timeout=0.5) is not None
    except (OSError, FacerigError):  # not listening yet
        return False
