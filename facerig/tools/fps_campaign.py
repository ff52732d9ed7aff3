"""Received fps of ``facerig serve`` with each live output, or every extra source, or the web page, on against
off, measured in one run (issues 11, 13 and 14).

``python -m facerig.tools.fps_campaign [--head DIR] [--frames N] [--rounds R] [--fps F | --unpaced]
[--settings off,video,jpeg,sources,web,vmc_out,livelink_out,plate,ndi] [--json FILE]``

Each round serves the head once per setting, in turn, through the real server (the one ``facerig serve``
runs), and measures the same window of frames:

- ``off``: the ZeroMQ frame stream only, with one frame subscriber (what every setting has);
- ``video``: plus ``--video-out udp://127.0.0.1:PORT`` (H.264, MPEG-TS over UDP), with a receiver that
  drains the datagrams (a player would decode them on its own machine);
- ``jpeg``: plus a subscriber to the ``jpeg`` topic, so the PUB sink JPEG-encodes every frame;
- ``sources``: plus every other control source at once, each at the rate a real one sends: OSC over UDP
  (60 messages a second, as TouchDesigner at 60 Hz), a ZeroMQ SUB (60 a second), MIDI through a real
  rtmidi port (a 14-bit fader, 100 CC pairs a second, into ``--midi virtual`` on a private JACK server;
  left out, and said so, where jackd is missing) and a looping clip of the show folder (an eye blink);
- ``web``: plus the control page (``--web``) open in headless Chromium (Debian's ``/usr/bin/chromium``
  driven by Playwright, on the same machine, so its cores are the server's too), streaming the preview;
  the page's own count of preview frames drawn gives the preview's fps in the browser;
- ``vmc_out``: plus ``--vmc-out 127.0.0.1:PORT`` (a VMC bundle per frame: the latents as 52 ARKit
  blendshapes, the head bone), with a receiver draining the datagrams as a marionette's socket;
- ``livelink_out``: plus ``--livelink-out 127.0.0.1:PORT`` (a Live Link Face packet per frame), likewise;
- ``plate``: plus ``--plate head`` (the face over the head's own plate, composited on the GL side; the
  demo head's is its portrait): what it costs shows in the GL stage (``gl_ms_p50``: draw, resolve and
  read back per frame, in every setting);
- ``ndi``: plus ``--ndi NAME`` (cyndilib, the ``ndi`` extra), with ``python -m facerig.tools.ndi_receive``
  receiving in a process of its own on the same machine (NDI's unicast discovery on 127.0.0.1), so that
  NDI compresses and sends every frame as it does for a mixer; its frames and fps are reported.

VMC in is off in every setting (``facerig serve`` has it on by default; it costs nothing while nobody
sends to it).

A sender moves both regions' latents every 5 ms along a Lissajous path (ZeroMQ PUSH into the server's
PULL), so every frame decodes and blends, as when a performer drives the face.  ``fps`` is the frames the
frame subscriber received per second of the window (``fps_rendered`` the frames the server rendered);
``ratio`` is a setting's median fps over the rounds divided by ``off``'s, ``ratio_paired`` the median over the
rounds of its fps over the same round's ``off`` (each window also notes the load average at its end).  The settings alternate within
each round so a machine whose speed drifts (shared cores) weighs on all of them alike; compare figures
only within one run.  Paced at ``--fps`` (default 30, as ``facerig serve``) the ratio says whether the
output costs frames at the served rate; ``--unpaced`` renders as fast as it can and shows the headroom.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import platform
import shutil
import signal
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError
from facerig.runtime.netutil import free_port
from facerig.tools.jack import private_jack

log = logging.getLogger(__name__)

SETTINGS = ("off", "video", "jpeg", "sources", "web", "vmc_out", "livelink_out", "plate", "ndi")
AVATAR_OUT = ("vmc_out", "livelink_out")
CHROMIUM = "/usr/bin/chromium"
SOURCE_PERIOD_S = {"osc": 1 / 60, "zmq_sub": 1 / 60, "midi": 1 / 100}
BLINK_CLIP = [{"t": round(i / 30, 4), "eyes": [0.0, round(3.0 - 6.0 * abs(math.sin(math.pi * i / 30)), 4)]}
              for i in range(31)]  # eyes open -> closed -> open in a second
SEND_PERIOD_S = 0.005


class _FrameCounter(threading.Thread):
    """A ZeroMQ SUB on one topic: the ``seq`` of every message received, and the payload bytes."""

    def __init__(self, endpoint: str, topic: bytes) -> None:
        super().__init__(name=f"liveout-{topic.decode()}", daemon=True)
        import zmq

        self.sock = zmq.Context.instance().socket(zmq.SUB)
        self.sock.setsockopt(zmq.SUBSCRIBE, topic)
        self.sock.setsockopt(zmq.RCVHWM, 4)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.seqs: list[int] = []
        self.payload_bytes: list[int] = []

    def run(self) -> None:
        from facerig.wire import stream

        try:
            while not self.stop.is_set():
                if self.sock.poll(50):
                    msg = stream.decode(self.sock.recv_multipart())
                    with self.lock:
                        self.seqs.append(int(msg.header["seq"]))
                        self.payload_bytes.append(len(msg.jpeg or b""))
        finally:
            self.sock.close(0)

    def in_window(self, first: int, end: int) -> list[int]:
        with self.lock:
            return [i for i, s in enumerate(self.seqs) if first <= s < end]


class _UDPDrain(threading.Thread):
    """A UDP receiver bound where the video goes: reads and counts the datagrams, as a player's socket."""

    def __init__(self, port: int) -> None:
        super().__init__(name="liveout-udp", daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.stop = threading.Event()
        self.datagrams = 0
        self.bytes = 0

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                try:
                    data = self.sock.recv(65536)
                except TimeoutError:
                    continue
                self.datagrams += 1
                self.bytes += len(data)
        finally:
            self.sock.close()


class _Sender(threading.Thread):
    """Moves every region's latents along a Lissajous path, one ZeroMQ control message every 5 ms."""

    def __init__(self, endpoint: str, regions: list[str]) -> None:
        super().__init__(name="liveout-sender", daemon=True)
        self.endpoint, self.regions = endpoint, regions
        self.stop = threading.Event()

    def run(self) -> None:
        import zmq

        from facerig.wire.control import encode_control

        sock = zmq.Context.instance().socket(zmq.PUSH)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDHWM, 16)
        sock.connect(self.endpoint)
        t0, seq = time.monotonic(), 0
        try:
            while not self.stop.wait(SEND_PERIOD_S):
                t = time.monotonic() - t0
                seq += 1
                msg = {name: [3.0 * math.sin(2.1 * t + k), 3.0 * math.sin(1.3 * t + 0.7 * k)]
                       for k, name in enumerate(self.regions)}
                try:
                    sock.send(encode_control({**msg, "seq": seq, "t": time.time()}), zmq.NOBLOCK)
                except zmq.Again:
                    pass
        finally:
            sock.close(0)


class _SourceSender(threading.Thread):
    """One extra control source at its own rate: OSC over UDP, ZeroMQ PUB, or MIDI CCs into a real port."""

    def __init__(self, kind: str, target: str) -> None:
        super().__init__(name=f"campaign-{kind}", daemon=True)
        self.kind, self.target = kind, target
        self.stop = threading.Event()
        self.sent = 0

    def run(self) -> None:
        send, close = self._open()
        t0 = time.monotonic()
        try:
            while not self.stop.wait(SOURCE_PERIOD_S[self.kind]):
                send(math.sin(1.7 * (time.monotonic() - t0)))  # -1..1
                self.sent += 1
        finally:
            close()

    def _open(self):
        if self.kind == "osc":
            from facerig.wire.osc import encode_message

            host, port = self.target.rsplit(":", 1)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            addr = (host, int(port))
            return (lambda x: sock.sendto(encode_message("/facerig/mouth/x", [2.0 * x]), addr)), sock.close
        if self.kind == "zmq_sub":
            import zmq

            from facerig.wire.control import encode_control

            pub = zmq.Context.instance().socket(zmq.PUB)
            pub.setsockopt(zmq.LINGER, 0)
            pub.connect(self.target)
            return (lambda x: pub.send(encode_control({"eyes": [1.5 * x, 0.0]}))), lambda: pub.close(0)
        import mido

        backend = mido.Backend("mido.backends.rtmidi", api="UNIX_JACK", load=True)
        guard = time.monotonic() + 10.0  # hang guard: facerig's virtual input registers in milliseconds
        while self.target not in backend.get_output_names() and time.monotonic() < guard:
            time.sleep(0.05)
        port = backend.open_output(self.target)

        def cc(x: float) -> None:  # the default mapping's 14-bit fader on CC 18/50 (mouth axis 0)
            v = int((x + 1) / 2 * 16383)
            port.send(mido.Message("control_change", control=18, value=v >> 7))
            port.send(mido.Message("control_change", control=50, value=v & 0x7F))

        return cc, port.close


def _blink_show(root: Path) -> Path:
    """A show folder with one looping clip, an eye blink."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "blink.jsonl").write_text("".join(json.dumps(r) + "\n" for r in BLINK_CLIP))
    (root / "show.toml").write_text('[clips.blink]\nfile = "blink.jsonl"\nregions = ["eyes"]\nloop = true\n')
    return root


class _Browser(threading.Thread):
    """Headless Chromium with the control page open; ``ask(js)`` evaluates in the page from this thread
    (Playwright's sync API belongs to the thread that started it)."""

    def __init__(self, url: str) -> None:
        super().__init__(name="campaign-browser", daemon=True)
        import queue

        self.url = url
        self.jobs: queue.Queue[tuple[str, Any] | None] = queue.Queue()
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        try:
            from playwright.sync_api import sync_playwright

            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
                page = browser.new_context(viewport={"width": 1400, "height": 900}, bypass_csp=True).new_page()
                page.goto(self.url)
                page.wait_for_function("window.facerigPage && window.facerigPage.ready && "
                                       "window.facerigPage.previewFrames > 0", timeout=60_000)
                self.ready.set()
                while True:
                    job = self.jobs.get()
                    if job is None:
                        break
                    js, box = job
                    box["value"] = page.evaluate(js)
                    box["done"].set()
                browser.close()
        except BaseException as exc:  # noqa: BLE001 - reported by the campaign
            self.error = exc
            self.ready.set()

    def ask(self, js: str) -> Any:
        box: dict[str, Any] = {"done": threading.Event()}
        self.jobs.put((js, box))
        if not box["done"].wait(30):  # a hang guard: an evaluation takes milliseconds
            raise FacerigError("the browser did not answer")
        return box["value"]

    def close(self) -> None:
        self.jobs.put(None)
        self.join(30)


PAGE_MARK = "[window.facerigPage.previewFrames, performance.now(), window.facerigPage.previewSeq]"


def measure(head_dir: Path | None, setting: str, frames: int, fps: float, warmup: int = 30,
            midi: bool = False) -> dict[str, Any]:
    """Serve the head with one setting for a warm-up and a window of ``frames`` frames; the window's figures."""
    from facerig.head import demo_head_path, load_head
    from facerig.registry import Registry
    from facerig.runtime.config import EndpointsConfig, MidiOptions, ServeConfig
    from facerig.runtime.server import Server

    if setting not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}")
    pull, pub = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    video_port = free_port()
    video_out = f"udp://127.0.0.1:{video_port}" if setting == "video" else "none"
    sources = setting == "sources"
    osc = f"127.0.0.1:{free_port()}" if sources else "none"
    zmq_in = f"tcp://127.0.0.1:{free_port()}" if sources else "none"
    show_dir = _blink_show(Path(tempfile.mkdtemp(prefix="facerig-campaign-show-"))) if sources else None
    web = f"127.0.0.1:{free_port()}" if setting == "web" else "none"
    avatar = {key: f"127.0.0.1:{video_port}" if setting == key else "none" for key in AVATAR_OUT}
    ndi_name = f"facerig-campaign-{os.getpid()}" if setting == "ndi" else "none"
    cfg = ServeConfig(
        fps=fps, status_interval_s=3600.0, show=str(show_dir) if show_dir else "none",
        plate=_plate_for(head_dir) if setting == "plate" else "none",
        endpoints=EndpointsConfig(osc=osc, zmq_in=zmq_in, zmq_pull=pull, zmq_out=pub, web=web,
                                  midi="virtual" if sources and midi else "none", video_out=video_out,
                                  vmc="none", ndi=ndi_name, **avatar),
        midi=MidiOptions(api="jack") if sources and midi else MidiOptions(),
    )
    head = load_head(head_dir or demo_head_path())
    server = Server(cfg, head, Registry())
    threads: list[Any] = []
    drain = _UDPDrain(video_port) if setting in ("video", *AVATAR_OUT) else None
    senders: list[_SourceSender] = []
    browser: _Browser | None = None
    receiver: _NDIReceiver | None = None
    page0 = page1 = None
    if sources:
        senders = [_SourceSender("osc", osc), _SourceSender("zmq_sub", zmq_in)]
        if midi:
            senders.append(_SourceSender("midi", f"RtMidiIn Client:{cfg.midi.virtual_name}"))
    try:
        server.start(wait_for_grids=True)
        if server.show is not None:
            server.show.clip_play("blink", loop=True)
        threads += senders
        frames_sub = _FrameCounter(pub, b"frame")
        threads.append(frames_sub)
        jpeg_sub = _FrameCounter(pub, b"jpeg") if setting == "jpeg" else None
        sender = _Sender(pull, [r.name for r in head.regions])
        threads += [t for t in (jpeg_sub, drain, sender) if t is not None]
        for t in threads:
            t.start()
        if setting == "web":
            browser = _page_open(server, f"http://{web}/")
        if setting == "ndi":
            receiver = _NDIReceiver(server, ndi_name)
        server.run(frames=warmup)  # subscribers connect, the encoder starts, grids are warm
        if browser is not None:
            page0 = browser.ask(PAGE_MARK)
        seq0 = server.seq
        sinks = {s.name: s for s in server.sinks}
        for s in sinks.values():
            s.send_ms.clear()
        stats0 = {name: s.stats() for name, s in sinks.items()}
        t0 = time.perf_counter()
        rendered = server.run(frames=frames)
        wall = time.perf_counter() - t0
        if browser is not None:
            page1 = browser.ask(PAGE_MARK)
        seq1 = server.seq
        stats1 = {name: s.stats() for name, s in sinks.items()}
        send_ms = {name: list(s.send_ms) for name, s in sinks.items()}
        guard = time.monotonic() + 5.0  # a hang guard for the window's last frames to arrive
        while time.monotonic() < guard and not frames_sub.in_window(seq1 - 1, seq1):
            time.sleep(0.01)
    finally:
        if browser is not None:
            browser.close()
        ndi_received = receiver.close() if receiver is not None else None
        for t in threads:
            t.stop.set()
        for t in threads:
            if t.is_alive():
                t.join(2)
        gl = server.renderer.gl_renderer if server.renderer is not None else "unknown"
        status = server.status()
        server.close()
        if show_dir is not None:
            shutil.rmtree(show_dir, ignore_errors=True)
    received = len(frames_sub.in_window(seq0, seq1))
    out: dict[str, Any] = {
        "setting": setting, "fps": round(received / wall, 2), "fps_rendered": round(rendered / wall, 2),
        "frames": rendered, "frames_received": received, "wall_s": round(wall, 3), "gl_renderer": gl,
        "late_frames": server.stats.late,
        "load_1min": round(os.getloadavg()[0], 2),  # the machine's load average at the window's end
    }
    if setting == "video":
        v0, v1 = stats0["video"], stats1["video"]
        ms = send_ms["video"]
        out["video"] = {
            "encoded": v1["encoded"] - v0["encoded"], "keyframes": v1["keyframes"] - v0["keyframes"],
            "queue_dropped": v1["queue_dropped"] - v0["queue_dropped"],
            "refused": v1["refused"] - v0["refused"],
            "mbit_s": round((v1["bytes"] - v0["bytes"]) * 8 / wall / 1e6, 2),
            "encode_mux_send_ms_p50": round(float(np.median(ms)), 2) if ms else None,
            "received_datagrams": drain.datagrams if drain else 0,
        }
    if setting in AVATAR_OUT:
        a0, a1 = stats0[setting], stats1[setting]
        ms = send_ms[setting]
        sent = a1["datagrams"] - a0["datagrams"]
        out[setting] = {
            "sent": sent, "queue_dropped": a1["queue_dropped"] - a0["queue_dropped"],
            "refused": a1["refused"] - a0["refused"], "received_datagrams": drain.datagrams if drain else 0,
            "bytes_per_frame": round((a1["bytes"] - a0["bytes"]) / max(sent, 1)),
            "map_encode_send_ms_p50": round(float(np.median(ms)), 3) if ms else None,
        }
    if setting == "ndi":
        n0, n1 = stats0.get("ndi"), stats1.get("ndi")
        if n0 is None or n1 is None:
            raise FacerigError(f"ndi: NDI out did not start ({status.get('outputs_off', {}).get('ndi')})")
        ms = send_ms["ndi"]
        out["ndi"] = {
            "sent": n1["sent"] - n0["sent"], "failed": n1["failed"] - n0["failed"],
            "queue_dropped": n1["queue_dropped"] - n0["queue_dropped"], "connections": n1["connections"],
            "convert_send_ms_p50": round(float(np.median(ms)), 2) if ms else None,
            "receiver_frames": (ndi_received or {}).get("frames"), "receiver_fps": (ndi_received or {}).get("fps"),
        }
    if setting == "jpeg":
        j0, j1 = stats0["zmq"]["jpeg"], stats1["zmq"]["jpeg"]
        sizes = [jpeg_sub.payload_bytes[i] for i in jpeg_sub.in_window(seq0, seq1)]
        out["jpeg"] = {
            "encoded": j1["encoded"] - j0["encoded"], "received": len(sizes),
            "encode_ms_p50": stats1["zmq"]["jpeg"]["encode_ms_p50"],
            "kb_per_frame": round(float(np.mean(sizes)) / 1024, 1) if sizes else None,
        }
    if sources:
        mixer = status.get("mixer", {}).get("sources", {})
        out["sources"] = {
            "sent": {t.kind: t.sent for t in senders},
            "messages": {name: st["messages"] for name, st in mixer.items()},  # what the control state took
            "bad": {name: st.get("bad", 0) for name, st in status.get("sources", {}).items()},
            "clip": (status.get("show") or {}).get("clip"),
            "midi": "on" if midi else "off",
        }
    if setting == "web" and page0 is not None and page1 is not None:
        web_stats = status.get("sources", {}).get("web", {})
        out["web"] = {
            "preview_fps_browser": round((page1[0] - page0[0]) / ((page1[1] - page0[1]) / 1e3), 2),
            "preview_frames_drawn": page1[0] - page0[0],
            "preview_encoded": web_stats.get("preview_encoded", 0), "preview_sent": web_stats.get("preview_sent", 0),
            "preview_dropped": web_stats.get("preview_dropped", 0),
            "encode_ms_p50": web_stats.get("preview_encode_ms_p50"), "bad": web_stats.get("bad", 0),
        }
    out["publish_ms_p50"] = round(float(np.median(send_ms["zmq"])), 2) if send_ms.get("zmq") else None
    out["render_ms_p50"] = status.get("stages_ms_p50", {}).get("render_ms")  # the GL draw
    # The whole GL stage per frame, draw + resolve + read back (with a plate the resolve moves into the draw,
    # before the plate pass), over the window's last frames: the plate's cost is the difference to off's.
    stages = server.stats.stages
    gl = [a + b for a, b in zip(list(stages["render_ms"])[-frames:], list(stages["readback_ms"])[-frames:],
                                strict=True)]
    out["gl_ms_p50"] = round(float(np.median(gl)), 2) if gl else None
    if setting == "plate":
        out["plate"] = {"gl_ms_p50": out["gl_ms_p50"], "file": (status.get("plate") or {}).get("file")}
    return out


class _NDIReceiver:
    """``python -m facerig.tools.ndi_receive`` in a process of its own, connected before the window: the
    server renders meanwhile (NDI sends only to a connected receiver), as ``_page_open`` does."""

    def __init__(self, server: Any, name: str) -> None:
        import subprocess

        self.proc = subprocess.Popen([sys.executable, "-m", "facerig.tools.ndi_receive", name, "--ips", "127.0.0.1",
                                      "--seconds", "3600"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        sink = next((s for s in server.sinks if s.name == "ndi"), None)
        if sink is None:
            self.close()
            raise FacerigError(f"ndi: NDI out did not start ({server.outputs_off.get('ndi')})")
        guard = time.monotonic() + 60.0  # a hang guard: discovery and connection take about a second
        while sink.connections < 1 and time.monotonic() < guard and self.proc.poll() is None:
            server.run(frames=15)
        if sink.connections < 1:
            self.close()
            raise FacerigError("ndi: the receiver did not connect")

    def close(self) -> dict[str, Any] | None:
        """Stop the receiver; its summary (frames, fps), or None."""
        import subprocess

        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, _ = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return None


def _plate_for(head_dir: Path | None) -> str:
    """The plate setting's plate: the head's own ("head"), else the demo head's portrait as a file."""
    from facerig.head import demo_head_path, load_head

    if load_head(head_dir or demo_head_path()).plate_path is not None:
        return "head"
    return str(load_head(demo_head_path()).plate_path)


def _page_open(server: Any, url: str) -> _Browser:
    """Chromium with the page open and its preview drawing; the server renders meanwhile (the preview needs
    frames), in this thread, as the campaign's window does."""
    if not Path(CHROMIUM).exists():
        raise FacerigError(f"web: {CHROMIUM} is missing (apt-get install chromium)")
    browser = _Browser(url)
    browser.start()
    guard = time.monotonic() + 120.0  # a hang guard: Chromium starts in seconds
    while not browser.ready.is_set() and time.monotonic() < guard:
        server.run(frames=15)
    if browser.error is not None or not browser.ready.is_set():
        raise FacerigError(f"web: the page did not open in Chromium: {browser.error}")
    return browser


def run(head_dir: Path | None = None, frames: int = 300, rounds: int = 3, fps: float = 30.0,
        settings: tuple[str, ...] = SETTINGS) -> dict[str, Any]:
    """Every setting once per round, alternating; the rounds' figures and each setting's median."""
    with contextlib.ExitStack() as stack:
        midi_note = "not measured"
        if "sources" in settings:
            try:
                stack.enter_context(private_jack())
                midi_note = "on: a 14-bit fader through a real rtmidi port on a private JACK server"
            except FacerigError as exc:
                midi_note = f"left out: {exc}"
                log.warning("sources: MIDI %s", midi_note)
        result = _rounds(head_dir, frames, rounds, fps, settings, midi=midi_note.startswith("on"))
        result["midi"] = midi_note
        return result


def _rounds(head_dir: Path | None, frames: int, rounds: int, fps: float, settings: tuple[str, ...],
            midi: bool) -> dict[str, Any]:
    runs: list[dict[str, Any]] = []
    for r in range(rounds):
        for setting in settings:
            res = measure(head_dir, setting, frames, fps, midi=midi)
            res["round"] = r
            runs.append(res)
            log.info("round %d %-5s: %.1f fps received (%.1f rendered)", r, setting, res["fps"], res["fps_rendered"])
    summary = {}
    for setting in settings:
        mine = [x for x in runs if x["setting"] == setting]
        summary[setting] = {"fps": statistics.median(x["fps"] for x in mine),
                            "fps_rendered": statistics.median(x["fps_rendered"] for x in mine)}
    if "off" in summary:
        for s in summary.values():
            s["ratio"] = round(s["fps"] / summary["off"]["fps"], 3) if summary["off"]["fps"] else None
        # Paired: each round's fps over the same round's off, the median over the rounds.  On a machine
        # whose other jobs come and go, a slow spell hits one round's settings alike more than one setting's
        # rounds, so this is the steadier figure of the two.
        off = {x["round"]: x["fps"] for x in runs if x["setting"] == "off"}
        for setting, s in summary.items():
            pairs = [x["fps"] / off[x["round"]] for x in runs if x["setting"] == setting and off.get(x["round"])]
            s["ratio_paired"] = round(statistics.median(pairs), 3) if pairs else None
    loads = [x["load_1min"] for x in runs]
    return {"fps_target": fps if fps < 1000 else "unpaced", "frames": frames, "rounds": rounds,
            "summary": summary, "runs": runs,
            "machine": {"cores": os.cpu_count(), "python": platform.python_version(),
                        "gl_renderer": runs[0]["gl_renderer"] if runs else None,
                        "load_1min": {"min": min(loads), "median": statistics.median(loads), "max": max(loads)}
                        if loads else None}}


def table(result: dict[str, Any]) -> str:
    lines = [f"outputs and sources, {result['frames']} frames x {result['rounds']} rounds, fps target "
             f"{result['fps_target']} ({result['machine']['cores']} cores, {result['machine']['gl_renderer']})",
             f"{'setting':12} {'fps recv':>9} {'rendered':>9} {'vs off':>7} {'paired':>7}"]
    for setting, s in result["summary"].items():
        ratio = "-" if s.get("ratio") is None else f"{100 * s['ratio']:.1f}%"
        paired = "-" if s.get("ratio_paired") is None else f"{100 * s['ratio_paired']:.1f}%"
        lines.append(f"{setting:12} {s['fps']:9.2f} {s['fps_rendered']:9.2f} {ratio:>7} {paired:>7}")
    load = result["machine"].get("load_1min")
    if load:
        lines.append(f"load average (1 min) at the windows' ends: {load['min']:.2f} .. {load['max']:.2f}, "
                     f"median {load['median']:.2f}")
    for x in result["runs"]:
        extra = next((x[k] for k in ("video", "jpeg", "sources", "web", *AVATAR_OUT, "plate", "ndi") if x.get(k)),
                     {"gl_ms_p50": x.get("gl_ms_p50")})
        lines.append(f"  round {x['round']} {x['setting']:12} {x['fps']:7.2f} fps  load {x['load_1min']:.2f}  "
                     + " ".join(f"{k}={v}" for k, v in extra.items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facerig.tools.fps_campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("--head", type=Path, help="head folder (default: the built-in demo head)")
    p.add_argument("--frames", type=int, default=300, help="frames per window (default 300)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of every setting (default 3)")
    p.add_argument("--fps", type=float, default=30.0, help="paced frame rate (default 30, as facerig serve)")
    p.add_argument("--unpaced", action="store_true", help="render as fast as possible instead")
    p.add_argument("--settings", default=",".join(SETTINGS), help=f"comma-separated subset of {','.join(SETTINGS)}")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    args = p.parse_args(argv)
    settings = tuple(s for s in args.settings.split(",") if s)
    if not set(settings) <= set(SETTINGS) or args.frames < 1 or args.rounds < 1:
        p.error(f"--settings must be a subset of {','.join(SETTINGS)}; --frames and --rounds at least 1")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # unwind, so servers and jackd are closed
    for noisy in ("facerig.runtime.server", "facerig_controllers", "facerig.sinks", "facerig.compose"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    result = run(args.head, args.frames, args.rounds, 1000.0 if args.unpaced else args.fps, settings)
    print(table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
