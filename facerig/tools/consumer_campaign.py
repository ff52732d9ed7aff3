"""``python -m facerig.tools.consumer_campaign``: the frame stream with many consumers, one of them stalled
and one coming and going (issue 15 part 2).

    python -m facerig.tools.consumer_campaign [--head DIR] [--seconds 30] [--healthy 6] [--size 512x512]
        [--json FILE]

Two windows of ``--seconds`` each against one ``facerig serve`` (the real server, its default frame
stream: SNDHWM 2, NOBLOCK sends): first one healthy subscriber alone (the baseline), then ``--healthy``
healthy subscribers, one **stalled** subscriber (connected and subscribed to ``frame``, it never reads:
its socket buffers fill and libzmq drops its frames at the high-water mark) and one **flapping**
subscriber (connects, waits for one frame, disconnects, again and again).  A sender moves the latents
every 5 ms (ZeroMQ PUSH), so every frame decodes and blends.  Each healthy subscriber runs in its own
thread of this process (ZeroMQ receives without the GIL) and counts the frames it received and the gaps
in their ``seq`` (frames it missed).  Reported: the render rate (``/facerig/status`` fps, the server's own
count) and each healthy subscriber's received fps and missed frames, in both windows; the flapper's
connections and the frames it got; what the server's status says of its sink's drops (a PUB socket cannot
see a subscriber's: ``subscriber_drops``).  The load average is noted (the machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any


class _Subscriber(threading.Thread):
    """A healthy frame subscriber: receives every frame it can, counts frames and seq gaps."""

    def __init__(self, endpoint: str, stop: threading.Event) -> None:
        super().__init__(daemon=True)
        self.endpoint, self.stop = endpoint, stop
        self.received: list[float] = []
        self.missed = 0
        self.counting = threading.Event()

    def run(self) -> None:
        from facerig.tools.serving import frame_socket

        sock = frame_socket(self.endpoint)
        last = None
        try:
            while not self.stop.is_set():
                if not sock.poll(100):
                    continue
                parts = sock.recv_multipart(copy=False)
                header = json.loads(bytes(parts[1]))
                seq = int(header["seq"])
                if self.counting.is_set():
                    self.received.append(time.monotonic())
                    if last is not None and seq > last + 1:
                        self.missed += seq - last - 1
                last = seq
        finally:
            sock.close(0)

    def reset(self) -> None:
        self.received, self.missed = [], 0
        self.counting.set()

    def fps(self) -> float:
        r = self.received
        return (len(r) - 1) / max(r[-1] - r[0], 1e-9) if len(r) > 1 else 0.0


def _stalled(endpoint: str) -> Any:
    """Connected and subscribed, never reading."""
    import zmq

    from facerig.wire import stream

    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, stream.FRAME)
    sock.setsockopt(zmq.RCVHWM, 2)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    return sock


def _flapper(endpoint: str, stop: threading.Event, counts: dict[str, int]) -> None:
    import zmq

    from facerig.wire import stream

    ctx = zmq.Context.instance()
    while not stop.is_set():
        sock = ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.SUBSCRIBE, stream.FRAME)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(endpoint)
        counts["connections"] += 1
        if sock.poll(1000):
            sock.recv_multipart()
            counts["frames"] += 1
        sock.close(0)


def campaign(head: Path | None, seconds: float, healthy: int, size: str) -> dict[str, Any]:
    from facerig.tools.serving import free_port, latent_sender, stop_server, wait_until_up
    from facerig.tools.serving import status as server_status

    osc, pub, pull = free_port(), f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "facerig", "serve", "--osc", f"127.0.0.1:{osc}", "--zmq-out", pub, "--zmq-in",
           "none", "--zmq-pull", pull, "--web", "none", "--vmc", "none", "--midi", "none", "--show", "none",
           "--size", size]
    if head is not None:
        cmd += ["--head", str(head)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stop = threading.Event()

    def status() -> dict[str, Any] | None:
        return server_status(osc)

    def window(subs: list[_Subscriber]) -> dict[str, Any]:
        st0 = status() or {}
        for s in subs:
            s.reset()
        t0 = time.monotonic()
        time.sleep(seconds)
        st1 = status() or {}
        frames = (st1.get("frames", 0) - st0.get("frames", 0))
        return {"render_fps": round(frames / max(time.monotonic() - t0, 1e-9), 2),
                "subscribers": [{"fps": round(s.fps(), 2), "received": len(s.received), "missed": s.missed}
                                for s in subs],
                "sink": (st1.get("sinks") or {}).get("zmq"), "load": [round(x, 2) for x in os.getloadavg()]}

    threads: list[threading.Thread] = []
    stalled = None
    try:
        wait_until_up(proc, osc)
        sender = threading.Thread(target=latent_sender, args=(pull, stop), daemon=True)
        sender.start()
        threads.append(sender)
        first = _Subscriber(pub, stop)
        first.start()
        threads.append(first)
        time.sleep(5.0)  # grids, warm-up
        baseline = window([first])
        subs = [first] + [_Subscriber(pub, stop) for _ in range(healthy - 1)]
        for s in subs[1:]:
            s.start()
            threads.append(s)
        stalled = _stalled(pub)
        flaps = {"connections": 0, "frames": 0}
        flapper = threading.Thread(target=_flapper, args=(pub, stop, flaps), daemon=True)
        flapper.start()
        threads.append(flapper)
        time.sleep(3.0)  # the stalled one's buffers fill
        loaded = window(subs)
        loaded["flapping"] = dict(flaps)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
        if stalled is not None:
            stalled.close(0)
        stop_server(proc)
    return {"seconds": seconds, "size": size, "healthy": healthy, "baseline": baseline, "loaded": loaded,
            "render_ratio": round(loaded["render_fps"] / max(baseline["render_fps"], 1e-9), 3),
            "healthy_fps_min": min(s["fps"] for s in loaded["subscribers"]),
            "healthy_missed_max": max(s["missed"] for s in loaded["subscribers"])}


def markdown(r: dict[str, Any]) -> str:
    b, lo = r["baseline"], r["loaded"]
    fps = ", ".join(f"{s['fps']:.1f}" for s in lo["subscribers"])
    missed = ", ".join(str(s["missed"]) for s in lo["subscribers"])
    return "\n".join([
        "| window | render fps | healthy subscribers' fps | frames they missed | load |",
        "|---|---|---|---|---|",
        f"| 1 subscriber | {b['render_fps']} | {b['subscribers'][0]['fps']:.1f} | {b['subscribers'][0]['missed']} | "
        f"{b['load'][0]} |",
        f"| {r['healthy']} healthy + 1 stalled + 1 flapping | {lo['render_fps']} ({100 * r['render_ratio']:.1f} %) | "
        f"{fps} | {missed} | {lo['load'][0]} |",
        "",
        f"Flapping subscriber: {lo['flapping']['connections']} connections, {lo['flapping']['frames']} frames. "
        f"The server's sink status: {json.dumps({k: (lo['sink'] or {}).get(k) for k in ('sent', 'dropped', 'subscriber_drops', 'subscriptions')})}.",
    ]) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facerig.tools.consumer_campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("--head", type=Path)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--healthy", type=int, default=6, help="healthy subscribers in the second window (default 6)")
    p.add_argument("--size", default="512x512", help="frame size (default 512x512, serve's own)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    r = campaign(args.head, args.seconds, max(1, args.healthy), args.size)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=1) + "\n")
    print(markdown(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
