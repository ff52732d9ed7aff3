"""What the campaign tools share when they drive a real ``facerig serve``: a latent sender, the server's
status over OSC, waiting until it is up (issue 15's consumer, take and flood campaigns), and a process's
children from /proc (the soak and capture campaigns' CPU figures)."""

from __future__ import annotations

import json
import math
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

from facerig.runtime.netutil import free_port

__all__ = ["child_pids", "frame_socket", "free_port", "latent_sender", "status", "stop_server", "wait_until_up"]


def child_pids(pid: int) -> list[int]:
    """The live child processes of ``pid``, from every one of its threads' /proc entries (a child started
    from a thread other than the main one is listed only under that thread's); [] where unreadable."""
    out: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, ValueError):  # the thread ended while it was read
            continue
    return out


def frame_socket(endpoint: str, rcvhwm: int = 4) -> Any:
    """A ZeroMQ SUB socket on a server's frame stream (the ``frame`` topic), connected, not lingering."""
    import zmq

    from facerig.wire import stream

    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, stream.FRAME)
    sock.setsockopt(zmq.RCVHWM, rcvhwm)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    return sock


def latent_sender(endpoint: str, stop: threading.Event, period_s: float = 0.005, amplitude: float = 3.0) -> None:
    """Until ``stop``: both regions' latents along a Lissajous path every ``period_s``, as ZeroMQ PUSH
    control messages into ``endpoint`` (a server's ``--zmq-pull``), so every frame decodes and blends.
    Never blocks: a full queue skips a message."""
    import zmq

    from facerig.wire import control

    sock = zmq.Context.instance().socket(zmq.PUSH)
    sock.setsockopt(zmq.SNDHWM, 100)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    t0 = time.monotonic()
    a = amplitude
    while not stop.wait(period_s):
        t = time.monotonic() - t0
        msg = {"eyes": [a * math.sin(1.3 * t), a * math.cos(0.7 * t)], "mouth": [a * math.sin(0.9 * t), a * math.sin(1.7 * t)]}
        try:
            sock.send(control.encode_control(msg), zmq.NOBLOCK)
        except zmq.Again:
            pass
    sock.close(0)


def status(osc_port: int, timeout: float = 2.0) -> dict[str, Any] | None:
    """``/facerig/status`` over OSC, parsed; None when nothing answers (not up yet, or gone)."""
    from facerig.errors import FacerigError
    from facerig.tools.send import send

    try:
        reply = send("/facerig/status", [], to=f"127.0.0.1:{osc_port}", timeout=timeout)
    except (OSError, FacerigError):
        return None
    return json.loads(reply[1][0]) if reply else None


def wait_until_up(proc: subprocess.Popen, osc_port: int, timeout_s: float = 120.0) -> dict[str, Any]:
    """The first status the server answers; RuntimeError when it exits or does not answer in time."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = status(osc_port)
        if st is not None:
            return st
        if time.monotonic() > deadline or proc.poll() is not None:
            raise RuntimeError("facerig serve did not start")
        time.sleep(0.3)


def stop_server(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """SIGTERM, then SIGKILL if the server has not exited within ``timeout_s``."""
    proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
