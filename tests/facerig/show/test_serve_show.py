"""The show folder through a real ``facerig serve`` (subprocess, OSC over UDP, a ZeroMQ subscriber):
an OSC cue GO starts a clip whose latents appear in the frame stream; a preset saved by OSC lands in
show.toml and recalls; a take being recorded when the server gets SIGKILL reads back whole, losing no
frame the server had reported written; a show.toml with an error stops the start with one line.
Every wait is a hang guard (tests/waiting.py), never a speed claim."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from facerig.head import demo_head_path
from facerig.tools.send import send
from facerig.wire.track import read_track
from helpers import free_port
from serving import answers, server_status
from waiting import HANG_GUARD_S, wait_for

pytestmark = pytest.mark.gl

CLIP_MOUTH = [2.5, -1.5]  # far from where the demo face rests: it can only come from the clip

SHOW = """\
# A two-cue show.  The comments must outlive a preset saved over OSC.
[settings]
blend_s = 0.0

[clips.talk]                # the mouth only: the eyes stay live
file = "clips/talk.jsonl"
regions = ["mouth"]

[[cues]]
number = 1
clip = "talk"
loop = true

[[cues]]
number = "1.5"
clip_stop = true
"""


def make_show(folder: Path) -> Path:
    clips = folder / "clips"
    clips.mkdir(parents=True)
    with open(clips / "talk.jsonl", "w") as fh:
        for i in range(30):
            fh.write(json.dumps({"t": i / 30, "eyes": [0.0, 0.0], "mouth": CLIP_MOUTH}) + "\n")
    (folder / "show.toml").write_text(SHOW)
    return folder


class Stream:
    """A ZeroMQ subscriber to the frame stream, read from the test's thread."""

    def __init__(self, endpoint: str) -> None:
        import zmq

        self.sock = zmq.Context.instance().socket(zmq.SUB)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"frame")
        self.sock.setsockopt(zmq.RCVHWM, 4)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)

    def wait_latents(self, pred, action=None) -> dict | None:
        """The first frame header whose latents satisfy ``pred`` (``action()`` between polls, e.g. a resend)."""
        from facerig.wire import stream

        hang_guard_deadline = time.monotonic() + HANG_GUARD_S
        while time.monotonic() < hang_guard_deadline:
            if action is not None:
                action()
            if self.sock.poll(200):
                header = stream.decode(self.sock.recv_multipart()).header
                if pred(header["latents"]):
                    return header
        return None

    def close(self) -> None:
        self.sock.close(0)


def close_to(values, expected, tol=1e-3) -> bool:
    return all(abs(a - b) <= tol for a, b in zip(values, expected, strict=True))


def serve(show: Path | str, *extra: str) -> tuple[subprocess.Popen, int, str]:
    osc, pub = free_port(), f"tcp://127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "facerig", "serve", "--head", str(demo_head_path()), "--show", str(show),
           "--osc", f"127.0.0.1:{osc}", "--zmq-out", pub, "--zmq-in", "none", "--zmq-pull", "none", "--web", "none",
           *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), osc, pub


def test_cues_presets_and_a_take_that_survives_sigkill(tmp_path):
    folder = make_show(tmp_path / "show")
    proc, osc, pub = serve(folder)
    stream = Stream(pub)
    to = f"127.0.0.1:{osc}"
    try:
        assert stream.wait_latents(lambda lat: True) is not None, "no frames arrived"
        # An OSC cue GO (as QLab's network cue sends it) starts the clip: its latents reach the stream.
        send("/facerig/cue/go", ["1"], to=to)
        assert stream.wait_latents(lambda lat: close_to(lat["mouth"], CLIP_MOUTH)) is not None
        st = server_status(osc)["show"]
        assert st["clip"] == "talk" and st["cue"] == "1" and st["standby"] == "1.5"

        # A preset saved over OSC goes into show.toml (comments kept) and recalls.
        send("/facerig/eyes/xy", ["1.5", "-1"], to=to)
        assert stream.wait_latents(lambda lat: close_to(lat["eyes"], [1.5, -1.0])) is not None
        send("/facerig/preset/save", ["grin"], to=to)
        path = folder / "show.toml"
        assert wait_for(lambda: "[presets.grin]" in path.read_text())
        assert all(line in path.read_text() for line in SHOW.splitlines())
        send("/facerig/eyes/xy", ["-2", "2"], to=to)
        assert stream.wait_latents(lambda lat: close_to(lat["eyes"], [-2.0, 2.0])) is not None
        send("/facerig/preset/grin", ["0.3"], to=to)
        assert stream.wait_latents(lambda lat: close_to(lat["eyes"], [1.5, -1.0])) is not None

        # A take, then SIGKILL: every frame the server reported written is in the file, which reads whole.
        send("/facerig/record/start", ["crash"], to=to)
        assert wait_for(lambda: (server_status(osc)["show"]["recording"] or {}).get("written", 0) >= 15)
        written = server_status(osc)["show"]["recording"]["written"]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=HANG_GUARD_S)
    finally:
        stream.close()
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=HANG_GUARD_S)
    take_file = folder / "takes" / "crash.jsonl"
    text = take_file.read_text()
    assert text.endswith("\n")  # no half-written line
    take = read_track(take_file)
    assert take.header["format"] == "facerig-take" and take.header["name"] == "crash"
    assert len(take) >= written
    assert all(close_to(m, CLIP_MOUTH) for m in take.latents["mouth"])  # the clip was playing throughout
    assert all(close_to(e, [1.5, -1.0]) for e in take.latents["eyes"])
    assert all(a < b for a, b in zip(take.times, take.times[1:], strict=False))


def test_sigterm_closes_the_take_and_a_second_take_gets_a_new_name(tmp_path):
    folder = make_show(tmp_path / "show")
    (folder / "takes").mkdir()
    (folder / "takes" / "scene.jsonl").write_text('{"format": "facerig-take", "version": 1, "start": 0}\n')
    proc, osc, pub = serve(folder)
    try:
        assert wait_for(lambda: proc.poll() is not None or answers(osc))
        send("/facerig/record/start", ["scene"], to=f"127.0.0.1:{osc}")
        assert wait_for(lambda: (server_status(osc)["show"]["recording"] or {}).get("written", 0) >= 5)
        assert server_status(osc)["show"]["recording"]["take"] == "scene-2"  # never appended to the old take
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "take scene-2: closed" in err, err
    assert len(read_track(folder / "takes" / "scene-2.jsonl")) >= 5
    assert (folder / "takes" / "scene.jsonl").read_text().count("\n") == 1


def test_a_show_toml_with_an_error_stops_the_start_with_one_line(tmp_path):
    folder = tmp_path / "show"
    folder.mkdir()
    (folder / "show.toml").write_text("[presets.smile]\nmouth = [1, 2, 3]\n")
    res = subprocess.run([sys.executable, "-m", "facerig", "serve", "--show", str(folder), "--frames", "1",
                          "--osc", "none", "--zmq-out", "none", "--zmq-in", "none", "--zmq-pull", "none",
                          "--web", "none"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    assert "show.toml: presets.smile.mouth: expected a list of 2 numbers" in lines[0]
    assert "Traceback" not in res.stderr


def test_without_a_show_folder_nothing_is_created_and_show_commands_are_counted(tmp_path):
    proc, osc, _ = serve(tmp_path / "absent")
    try:
        assert wait_for(lambda: proc.poll() is not None or answers(osc))
        assert proc.poll() is None, proc.communicate()
        send("/facerig/cue/go", ["1"], to=f"127.0.0.1:{osc}")
        assert wait_for(lambda: server_status(osc)["sources"]["osc"]["bad_by_reason"].get("unknown_cue") == 1)
        assert not (tmp_path / "absent").exists()
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 0, err
    proc, osc, _ = serve("none")
    try:
        assert wait_for(lambda: proc.poll() is not None or answers(osc))
        assert proc.poll() is None, proc.communicate()
        send("/facerig/preset/smile", [], to=f"127.0.0.1:{osc}")
        assert wait_for(lambda: server_status(osc)["sources"]["osc"]["bad_by_reason"].get("no_show") == 1)
        assert server_status(osc)["show"] is None
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 0, err
