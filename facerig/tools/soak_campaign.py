"""``python -m facerig.tools.soak_campaign``: a long run with every source and output on, sampling memory
and file descriptors (issue 15 part 7).

    python -m facerig.tools.soak_campaign [--minutes 30] [--head DIR] [--sample-s 10] [--json FILE]

One ``facerig serve`` of the demo head (unless ``--head``) at the live rate with, at once: OSC over UDP
(60 messages a second) and over TCP (a connection that sends 10 a second and is re-opened every 30 s),
ZeroMQ PUSH control every 5 ms, VMC in (a blend-value frame with Apply 30 times a second), the control
page's WebSocket (a value 10 times a second), the live capture in landmarks mode from the demo clip
looped, and as outputs the ZeroMQ frame stream (a subscriber reading every frame), H.264 over UDP, VMC
out and Live Link out (receivers draining them).  Controls change every frame.  Every ``--sample-s``
the server's resident memory (``VmRSS``) and open file descriptors are read from ``/proc``, with its
capture process's beside them.  Reported: both at the end of the first minute and at the end, the
growth between, the largest, and the server's fps and drops.  The claim checked: resident memory
grows by less than 50 MB after the first minute, file descriptors not at all.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from facerig.tools.serving import child_pids


def _proc_sample(pid: int) -> dict[str, int] | None:
    try:
        rss = next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                   if line.startswith("VmRSS:"))
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration, ValueError):
        return None
    return {"rss_kb": rss, "fds": fds}


def _drain(sock: socket.socket, stop: threading.Event, counts: dict[str, int], key: str) -> None:
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            sock.recv(65536)
            counts[key] += 1
        except (TimeoutError, OSError):
            continue


def _osc_udp(port: int, stop: threading.Event) -> None:
    from facerig.wire import osc

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    while not stop.wait(1 / 60):
        t = time.monotonic() - t0
        s.sendto(osc.encode_message("/facerig/eyes/xy", [2 * math.sin(t), 2 * math.cos(0.7 * t)]), ("127.0.0.1", port))
    s.close()


def _osc_tcp(port: int, stop: threading.Event) -> None:
    from facerig.wire import osc

    while not stop.is_set():
        try:
            conn = socket.create_connection(("127.0.0.1", port), timeout=2)
        except OSError:
            stop.wait(1)
            continue
        opened = time.monotonic()
        try:
            while not stop.wait(0.1) and time.monotonic() - opened < 30:
                conn.sendall(osc.frame_length_prefixed(osc.encode_message("/facerig/smoothing", [0.05])))
        except OSError:
            pass
        conn.close()


def _vmc(port: int, stop: threading.Event) -> None:
    from facerig.wire import osc

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    while not stop.wait(1 / 30):
        v = 0.5 + 0.5 * math.sin(time.monotonic() - t0)
        msgs = [osc.encode_message("/VMC/Ext/Blend/Val", [n, float(v)]) for n in ("jawOpen", "eyeBlinkLeft", "mouthSmileLeft")]
        s.sendto(osc.encode_bundle([*msgs, osc.encode_message("/VMC/Ext/Blend/Apply", [])]), ("127.0.0.1", port))
    s.close()


def _web(port: int, stop: threading.Event) -> None:
    import aiohttp

    async def run() -> None:
        while not stop.is_set():
            try:
                async with aiohttp.ClientSession() as s, s.ws_connect(f"http://127.0.0.1:{port}/ws") as ws:
                    t0 = time.monotonic()
                    while not stop.is_set():
                        t = time.monotonic() - t0
                        await ws.send_str(json.dumps({"type": "set", "region": "mouth", "axes": [0, 1],
                                                      "values": [math.sin(t), math.cos(t)]}))
                        await asyncio.sleep(0.1)
            except (aiohttp.ClientError, OSError):
                await asyncio.sleep(1)

    asyncio.run(run())


def plot(result: dict[str, Any], path: Path) -> None:
    """Resident memory and file descriptors of the server (and its children's memory) over the soak."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = [x for x in result["series"] if x["server"]]
    t = [x["t_s"] / 60 for x in series]
    fig, (mem, fds) = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True)
    mem.plot(t, [x["server"]["rss_kb"] / 1024 for x in series], label="server")
    width = max(len(x["children"]) for x in series)
    for i in range(width):
        mem.plot(t, [x["children"][i]["rss_kb"] / 1024 if i < len(x["children"]) else float("nan") for x in series],
                 lw=0.8, label=f"child {i + 1}")
    mem.set_ylabel("resident MB")
    mem.legend(fontsize=7, ncol=3)
    mem.set_title(f"soak: {result['minutes']:g} min, server +{result['rss_growth_mb']:g} MB after the first minute")
    fds.plot(t, [x["server"]["fds"] for x in series], color="C3")
    fds.set_ylabel("server fds")
    fds.set_xlabel("minutes")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _tail(path: Path, lines: int = 30) -> str:
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


def campaign(minutes: float, head: Path | None, sample_s: float, workdir: Path) -> dict[str, Any]:
    from facerig.tools.serving import frame_socket, free_port, latent_sender, stop_server, wait_until_up
    from facerig.tools.serving import status as server_status

    workdir.mkdir(parents=True, exist_ok=True)
    clip = workdir / "demo.mp4"
    if not clip.exists():
        subprocess.run([sys.executable, "-m", "facerig.demo.clip", str(clip), "--frames", "90", "--size", "256"],
                       check=True, stdout=subprocess.DEVNULL)
    osc, vmc, web = free_port(), free_port(), free_port()
    pub, pull = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    rx = {k: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for k in ("video", "vmc_out", "livelink_out")}
    for s in rx.values():
        s.bind(("127.0.0.1", 0))
    port = {k: s.getsockname()[1] for k, s in rx.items()}
    cmd = [sys.executable, "-m", "facerig", "serve", "--osc", f"127.0.0.1:{osc}", "--zmq-out", pub, "--zmq-in",
           "none", "--zmq-pull", pull, "--web", f"127.0.0.1:{web}", "--vmc", f"127.0.0.1:{vmc}", "--midi", "none",
           "--show", str(workdir / "show"), "--capture", str(clip), "--capture-loop", "--capture-mode", "landmarks",
           "--video-out", f"udp://127.0.0.1:{port['video']}", "--vmc-out", f"127.0.0.1:{port['vmc_out']}",
           "--livelink-out", f"127.0.0.1:{port['livelink_out']}"]
    if head is not None:
        cmd += ["--head", str(head)]
    log_path = workdir / "serve.log"  # a file, never a pipe nobody reads (a full pipe blocks the server's log)
    log_file = log_path.open("wb")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log_file)
    stop = threading.Event()
    counts = {k: 0 for k in rx} | {"frames": 0}
    threads: list[threading.Thread] = []
    samples: list[dict[str, Any]] = []
    t0 = time.monotonic()
    try:
        wait_until_up(proc, osc)
        for target, args in [(latent_sender, (pull, stop)), (_osc_udp, (osc, stop)), (_osc_tcp, (osc, stop)),
                             (_vmc, (vmc, stop)), (_web, (web, stop))] + [
                                 (_drain, (s, stop, counts, k)) for k, s in rx.items()]:
            t = threading.Thread(target=target, args=args, daemon=True)
            t.start()
            threads.append(t)
        sub = frame_socket(pub)

        def frames() -> None:
            while not stop.is_set():
                if sub.poll(200):
                    sub.recv_multipart(copy=False)
                    counts["frames"] += 1

        ft = threading.Thread(target=frames, daemon=True)
        ft.start()
        threads.append(ft)
        t0 = time.monotonic()
        end = t0 + minutes * 60
        while time.monotonic() < end and proc.poll() is None:
            s = _proc_sample(proc.pid)
            kids = [_proc_sample(c) for c in child_pids(proc.pid)]
            samples.append({"t_s": round(time.monotonic() - t0, 1), "server": s,
                            "children": [k for k in kids if k is not None], **{k: counts[k] for k in counts}})
            time.sleep(min(sample_s, max(0.0, end - time.monotonic())) or 0.01)
        st = server_status(osc) or {}
    finally:
        stop.set()
        for t in threads:
            t.join(5)
        exited_at = None if proc.poll() is None else round(time.monotonic() - t0, 1) if samples else 0.0
        stop_server(proc)
        log_file.close()
        for s in rx.values():
            s.close()
    first = next((x for x in samples if x["t_s"] >= 60), samples[0] if samples else None)
    last = samples[-1] if samples else None
    if not first or not last or not first["server"] or not last["server"]:
        raise RuntimeError("no samples: the server exited early")
    grow_mb = (last["server"]["rss_kb"] - first["server"]["rss_kb"]) / 1024
    return {
        "minutes": minutes, "samples": len(samples), "server_exited_at_s": exited_at,
        "server_returncode": proc.returncode if exited_at is not None else None,
        "server_log": str(log_path), "server_log_tail": _tail(log_path) if exited_at is not None else "",
        "rss_mb_at_1min": round(first["server"]["rss_kb"] / 1024, 1), "rss_mb_end": round(last["server"]["rss_kb"] / 1024, 1),
        "rss_growth_mb": round(grow_mb, 1),
        "rss_mb_max": round(max(x["server"]["rss_kb"] for x in samples if x["server"]) / 1024, 1),
        "fds_at_1min": first["server"]["fds"], "fds_end": last["server"]["fds"],
        "fds_max": max(x["server"]["fds"] for x in samples if x["server"]),
        "capture_rss_mb": [round(c["rss_kb"] / 1024, 1) for c in last["children"]],
        "received": {k: last[k] for k in counts}, "fps": st.get("fps"),
        "sinks_dropped": {k: v.get("dropped") for k, v in (st.get("sinks") or {}).items()},
        "sources_bad": {k: v.get("bad") for k, v in (st.get("sources") or {}).items()},
        "holds": exited_at is None and grow_mb < 50 and last["server"]["fds"] <= first["server"]["fds"],
        "series": samples,
    }


def main(argv: list[str] | None = None) -> int:
    import tempfile

    p = argparse.ArgumentParser(prog="python -m facerig.tools.soak_campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--head", type=Path)
    p.add_argument("--sample-s", type=float, default=10.0)
    p.add_argument("--json", type=Path)
    p.add_argument("--plot", type=Path, metavar="PNG", help="a figure of memory and file descriptors over time")
    p.add_argument("--workdir", type=Path, help="keep the clip, the show and the server's log here (default: a "
                                                 "temporary folder, removed at the end)")
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if args.workdir is not None:
        r = campaign(args.minutes, args.head, args.sample_s, args.workdir)
    else:
        with tempfile.TemporaryDirectory(prefix="facerig-soak-") as tmp:
            r = campaign(args.minutes, args.head, args.sample_s, Path(tmp))
    if args.json:
        args.json.write_text(json.dumps(r, indent=1) + "\n")
    if args.plot:
        plot(r, args.plot)
    print(json.dumps({k: v for k, v in r.items() if k != "series"}, indent=1))
    return 0 if r["holds"] else 1


if __name__ == "__main__":
    sys.exit(main())
