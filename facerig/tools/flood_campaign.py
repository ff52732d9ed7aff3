"""``python -m facerig.tools.flood_campaign``: OSC and ZeroMQ floods into a serving facerig (issue 15 part 1).

    python -m facerig.tools.flood_campaign [--head DIR] [--osc 100000] [--osc-rate 20000] [--zmq 10000]
        [--zmq-rate 2000] [--quiet-s 10] [--json FILE]

One ``facerig serve`` (the demo head unless ``--head``; its default frame stream, OSC on UDP), one frame
subscriber counting received frames, and a sender in a process of its own that, after ``--quiet-s``
seconds of silence (the baseline), sends ``--osc`` datagrams at ``--osc-rate`` a second (every other one
malformed: cut short, wrong type tags, bytes flipped; the good ones set the latents) and at the same time
``--zmq`` control messages at ``--zmq-rate`` a second into the ZeroMQ PULL (every fifth one malformed).
Meanwhile a ping is sent every 0.5 s and its answer timed.  Reported: the received fps before, during and
after the flood (``after`` is the ``--quiet-s`` seconds after the sender stops), the pings answered and
their round trip, what the sender sent and at what rate it managed, and what the server's status counted
(OSC datagrams received, bad by reason; ZeroMQ received and bad).  Kernel UDP drops (a full receive
buffer) two ways: what the sender sent minus what the server received, and what the server's OSC source
reports from ``SO_RXQ_OVFL`` (``kernel_dropped``, Linux).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any


def _good_datagrams(kind: str) -> tuple[list[bytes], bytes]:
    """64 good datagrams for the UDP input ``kind`` (osc, vmc, livelink), and one of the right shape with
    values of the wrong type."""
    import math

    from facerig.wire import livelink, osc

    if kind == "vmc":
        good = [osc.encode_bundle([osc.encode_message("/VMC/Ext/Blend/Val", ["JawOpen", 0.5 + 0.5 * math.sin(i / 9)]),
                                   osc.encode_message("/VMC/Ext/Blend/Val", ["EyeBlink_L", 0.5 + 0.5 * math.cos(i / 7)]),
                                   osc.encode_message("/VMC/Ext/Blend/Apply", [])], None) for i in range(64)]
        return good, osc.encode_message("/VMC/Ext/Blend/Val", [1, "x"])
    if kind == "livelink":
        good = [livelink.encode([0.5 + 0.5 * math.sin(i / 9 + k) for k in range(61)], subject="flood", frame=i)
                for i in range(64)]
        return good, good[0][:-7] + b"\xff" * 7
    good = [osc.encode_message("/facerig/eyes/xy", [3 * math.sin(i / 50), 3 * math.cos(i / 70)]) for i in range(64)]
    return good, osc.encode_message("/facerig/eyes/xy", ["not", "numbers"])


def _flood(udp_kind: str, udp_port: int, pull: str, n_osc: int, osc_rate: float, n_zmq: int, zmq_rate: float,
           out: Any) -> None:
    """The sender process: both floods at once, paced in batches; puts its own counts on ``out``."""
    import math
    import random
    import socket

    import zmq

    from facerig.wire import control

    rng = random.Random(1)
    good, wrong_types = _good_datagrams(udp_kind)

    def bad(i: int) -> bytes:
        g = bytearray(good[i % len(good)])
        kind = i % 3
        if kind == 0:
            return bytes(g[: rng.randrange(1, len(g))])  # cut short
        if kind == 1:
            return wrong_types
        g[rng.randrange(len(g))] ^= 0xFF  # a byte flipped
        return bytes(g)

    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.SNDHWM, 1000)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(pull)
    sent = {"osc": 0, "osc_errors": 0, "zmq": 0, "zmq_full": 0}

    # Everything is built before the flood starts and paced in batches, so that the sender's own cost on
    # the cores it shares with the server is little more than its sends (a real flood comes from elsewhere).
    osc_data = [good[i % len(good)] if i % 2 == 0 else bad(i) for i in range(n_osc)]
    zmq_data = [b'{"eyes": [1, "x"]}' if i % 5 == 4 else
                control.encode_control({"mouth": [2 * math.sin(i / 40), 2 * math.cos(i / 30)]}) for i in range(n_zmq)]

    def zmq_loop() -> None:
        t0 = time.monotonic()
        batch = 20
        for start in range(0, n_zmq, batch):
            delay = t0 + start / zmq_rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for msg in zmq_data[start:start + batch]:
                try:
                    push.send(msg, zmq.NOBLOCK)
                    sent["zmq"] += 1
                except zmq.Again:
                    sent["zmq_full"] += 1

    zt = threading.Thread(target=zmq_loop, daemon=True)
    t0 = time.monotonic()
    zt.start()
    batch = 100
    for start in range(0, n_osc, batch):
        target = t0 + start / osc_rate
        delay = target - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        for data in osc_data[start:start + batch]:
            try:
                udp.sendto(data, ("127.0.0.1", udp_port))
                sent["osc"] += 1
            except OSError:
                sent["osc_errors"] += 1
    osc_s = time.monotonic() - t0
    zt.join()
    sent.update(osc_seconds=round(osc_s, 2), zmq_seconds=round(time.monotonic() - t0, 2))
    push.close(0)
    ctx.term()
    out.put(sent)


class _Frames(threading.Thread):
    def __init__(self, endpoint: str, stop: threading.Event) -> None:
        super().__init__(daemon=True)
        self.endpoint, self.stop, self.times = endpoint, stop, []

    def run(self) -> None:
        from facerig.tools.serving import frame_socket

        sock = frame_socket(self.endpoint)
        while not self.stop.is_set():
            if sock.poll(100):
                sock.recv_multipart(copy=False)
                self.times.append(time.monotonic())
        sock.close(0)

    def fps(self, a: float, b: float) -> float:
        n = sum(1 for t in self.times if a <= t < b)
        return round(n / max(b - a, 1e-9), 2)


def campaign(head: Path | None, n_osc: int, osc_rate: float, n_zmq: int, zmq_rate: float,
             quiet_s: float, udp: str = "osc") -> dict[str, Any]:
    from facerig.errors import FacerigError
    from facerig.tools.send import send
    from facerig.tools.serving import free_port, stop_server, wait_until_up
    from facerig.tools.serving import status as server_status

    osc_port, pub, pull = free_port(), f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    udp_port = osc_port if udp == "osc" else free_port()
    cmd = [sys.executable, "-m", "facerig", "serve", "--osc", f"127.0.0.1:{osc_port}", "--zmq-out", pub,
           "--zmq-in", "none", "--zmq-pull", pull, "--web", "none", "--midi", "none", "--show", "none",
           "--vmc", f"127.0.0.1:{udp_port}" if udp == "vmc" else "none"]
    if udp == "livelink":
        cmd += ["--livelink", f"127.0.0.1:{udp_port}"]
    if head is not None:
        cmd += ["--head", str(head)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stop = threading.Event()
    frames = _Frames(pub, stop)
    to = f"127.0.0.1:{osc_port}"

    def status() -> dict[str, Any] | None:
        return server_status(osc_port)

    pings: list[tuple[float, float | None]] = []

    stop_pings = threading.Event()

    def pinger() -> None:
        while not stop_pings.wait(0.5):
            t0 = time.monotonic()
            try:
                ok = send("/facerig/ping", [], to=to, timeout=1.0) is not None
            except (OSError, FacerigError):
                ok = False
            pings.append((t0, (time.monotonic() - t0) * 1e3 if ok else None))

    try:
        wait_until_up(proc, osc_port)
        frames.start()
        time.sleep(5.0)  # grids, warm-up
        st_before = status() or {}
        pt = threading.Thread(target=pinger, daemon=True)
        pt.start()
        t_quiet = time.monotonic()
        time.sleep(quiet_s)
        q: Any = multiprocessing.get_context("spawn").Queue()
        sender = multiprocessing.get_context("spawn").Process(
            target=_flood, args=(udp, udp_port, pull, n_osc, osc_rate, n_zmq, zmq_rate, q))
        t_flood = time.monotonic()
        sender.start()
        sent = q.get(timeout=600)
        sender.join(30)
        t_end = time.monotonic()
        time.sleep(quiet_s)
        t_after = time.monotonic()
        stop_pings.set()
        pt.join(5)  # every ping recorded before the last status: the counts below add up exactly
        time.sleep(0.5)  # the status is refreshed 10 times a second: it then counts every ping, not itself
        st_after = status() or {}
    finally:
        stop.set()
        stop_pings.set()
        stop_server(proc)

    def src(st: dict[str, Any], name: str) -> dict[str, Any]:
        return (st.get("sources") or {}).get(name) or {}

    o0, o1 = src(st_before, udp), src(st_after, udp)
    # the pings and the first status request arrive on OSC: counted with the flood only when it is OSC's
    others = len(pings) + 1 if udp == "osc" else 0
    z0, z1 = src(st_before, "zmq_pull"), src(st_after, "zmq_pull")
    during = [p for p in pings if t_flood <= p[0] < t_end]
    answered = [p[1] for p in during if p[1] is not None]
    received = o1.get("received", 0) - o0.get("received", 0)
    r = {
        "udp_input": udp,
        "osc": {"datagrams": n_osc, "rate": osc_rate}, "zmq": {"messages": n_zmq, "rate": zmq_rate}, "sent": sent,
        "fps_before": frames.fps(t_quiet, t_flood), "fps_during": frames.fps(t_flood, t_end),
        "fps_after": frames.fps(t_end, t_after), "flood_seconds": round(t_end - t_flood, 2),
        "pings_during": len(during), "pings_answered": len(answered),
        "ping_ms_p50": round(statistics.median(answered), 1) if answered else None,
        "ping_ms_max": round(max(answered), 1) if answered else None,
        # received (a difference of two status snapshots, each refreshed 10 times a second and so without
        # its own request) includes the pings and the first status request: flood + those = received + drops
        "osc_other_requests": others, "osc_received_total": received,
        "osc_received": received - others,
        "osc_kernel_dropped_by_count": max(0, sent["osc"] - (received - others)),
        "osc_kernel_dropped_reported": o1.get("kernel_dropped", 0) - o0.get("kernel_dropped", 0),
        "osc_bad_by_reason": {k: v - (o0.get("bad_by_reason") or {}).get(k, 0)
                              for k, v in (o1.get("bad_by_reason") or {}).items()},
        "zmq_received": z1.get("received", 0) - z0.get("received", 0),
        "zmq_bad": z1.get("bad", 0) - z0.get("bad", 0),
        "load": [round(x, 2) for x in os.getloadavg()],
    }
    r["fps_during_ratio"] = round(r["fps_during"] / max(r["fps_before"], 1e-9), 3)
    return r


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facerig.tools.flood_campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("--head", type=Path)
    p.add_argument("--osc", type=int, default=100_000)
    p.add_argument("--osc-rate", type=float, default=20_000.0)
    p.add_argument("--zmq", type=int, default=10_000)
    p.add_argument("--zmq-rate", type=float, default=2_000.0)
    p.add_argument("--quiet-s", type=float, default=10.0)
    p.add_argument("--udp", choices=["osc", "vmc", "livelink"], default="osc",
                   help="which UDP input the datagram flood goes to (default osc; the osc_* fields then count it)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    r = campaign(args.head, args.osc, args.osc_rate, args.zmq, args.zmq_rate, args.quiet_s, args.udp)
    if args.json:
        args.json.write_text(json.dumps(r, indent=1) + "\n")
    print(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
