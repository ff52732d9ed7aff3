"""MIDI through real rtmidi ports: a JACK server with its dummy backend (these machines have no ALSA
sequencer; ../shared/MEASURED.md), rtmidi's JACK API, mido on both ends.

The module starts a JACK server of its own under a private name (``JACK_DEFAULT_SERVER``, inherited by
the ``facerig serve`` subprocesses; facerig.tools.jack), so it neither needs nor disturbs a server
someone else runs, and stops it at the end.  Skipped where jackd is not installed (``apt-get install jackd2``; CI installs it).
Every wait is a hang guard (tests/waiting.py), never a speed claim.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.wire import midi as wire
from facerig_controllers.midi import MidiController
from helpers import free_port
from serving import start_server
from waiting import HANG_GUARD_S, returns, wait_for

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}
FACERIG_IN = "RtMidiIn Client:facerig"  # how facerig's virtual input looks to other JACK clients


@pytest.fixture(scope="module")
def jack():
    """A private JACK server (dummy backend) for this module (facerig.tools.jack: it dies with this
    process however it ends); a client of the tests' own on its JACK API."""
    if shutil.which("jackd") is None:
        pytest.skip("jackd is not installed (apt-get install jackd2): real-port MIDI tests need a JACK server")
    import mido

    from facerig.tools.jack import private_jack

    with private_jack(f"facerig-test-{os.getpid()}"):
        ports = JackPorts(mido.Backend("mido.backends.rtmidi", api="UNIX_JACK", load=True))
        try:
            yield ports
        finally:
            ports.close()


class JackPorts:
    """mido's JACK backend for opening ports, and one client kept open for listing them: mido's own
    get_*_names() registers a new JACK client per call, and doing that in a polling loop while another
    process joins the server was seen to hang client creation here."""

    def __init__(self, backend) -> None:
        import rtmidi

        self.backend = backend
        self._in = rtmidi.MidiIn(rtapi=rtmidi.API_UNIX_JACK, name="test-lister")
        self._out = rtmidi.MidiOut(rtapi=rtmidi.API_UNIX_JACK, name="test-lister")

    def get_input_names(self) -> list[str]:
        return self._in.get_ports()

    def get_output_names(self) -> list[str]:
        return self._out.get_ports()

    def open_input(self, *args, **kwargs):
        return self.backend.open_input(*args, **kwargs)

    def open_output(self, *args, **kwargs):
        return self.backend.open_output(*args, **kwargs)

    def close(self) -> None:
        self._in.delete()
        self._out.delete()


def mapping(tmp_path, text: str) -> str:
    path = tmp_path / "midi.toml"
    path.write_text(text)
    return str(path)


FOURTEEN_BIT = """
[[cc]]
control = 3
bits = 14
region = "mouth"
axis = 1
"""


def controller(tmp_path, endpoint: str, text: str = FOURTEEN_BIT, show=None, status=lambda: {}, **options):
    state = ControlState(BOUNDS, SmoothingConfig(time_constant=0))
    opts = {"api": "jack", "mapping": mapping(tmp_path, text), "poll_s": 0.1, **options}
    return MidiController(endpoint, ControllerContext(state, status, show), opts), state


def fourteen_bit(value: int):
    import mido

    return [mido.Message("control_change", control=3, value=value >> 7),
            mido.Message("control_change", control=35, value=value & 0x7F)]


def latent(value: int) -> float:
    return -4.0 + 8.0 * value / 16383


def send_until(out, msgs, done, every_s: float = 0.5) -> bool:
    """Send ``msgs``, again every ``every_s`` until ``done()``: a JACK connection made a moment ago may
    not carry the first messages (it joins the graph at the next process cycle).  Only for messages
    whose repetition changes nothing."""
    hang_guard_deadline = time.monotonic() + HANG_GUARD_S
    while time.monotonic() < hang_guard_deadline:
        for msg in msgs:
            out.send(msg)
        if wait_for(done, hang_guard_s=every_s):
            return True
    return False


def connected(out, ctrl) -> bool:
    """Clock ticks (ignored, but counted as received) until the controller hears the port."""
    import mido

    return send_until(out, [mido.Message("clock")], lambda: ctrl.stats().get("received", 0) > 0)


def test_a_14bit_cc_through_a_virtual_port_moves_an_axis_finer_than_7_bits(jack, tmp_path):
    ctrl, state = controller(tmp_path, "virtual")
    ctrl.start()
    try:
        assert wait_for(lambda: FACERIG_IN in jack.get_output_names())
        with jack.open_output(FACERIG_IN) as out:
            seen = []
            for value in (8192, 8193, 8194):
                assert send_until(out, fourteen_bit(value),
                                  lambda v=value: state.snapshot().targets["mouth"][1] == pytest.approx(latent(v)))
                seen.append(state.snapshot().targets["mouth"][1])
        steps = [b - a for a, b in zip(seen, seen[1:], strict=False)]
        assert all(0 < s < (8.0 / 127) / 100 for s in steps), steps
        assert ctrl.stats()["bad"] == 0
    finally:
        ctrl.stop()


class RecordingShow:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def cue_go(self, number=None):
        self.calls.append(("cue_go", number))

    def timecode(self, seconds):
        self.calls.append(("timecode", seconds))


def test_msc_go_and_mtc_from_a_midi_port_reach_the_show(jack, tmp_path):
    """Unit level, with a show that records calls (the show folder's own test drives a real show)."""
    import mido

    show = RecordingShow()
    ctrl, _ = controller(tmp_path, "virtual", text="[msc]\ndevice_id = 1\n", show=show)
    ctrl.start()
    try:
        assert wait_for(lambda: FACERIG_IN in jack.get_output_names())
        with jack.open_output(FACERIG_IN) as out:
            assert connected(out, ctrl)
            out.send(mido.Message("sysex", data=wire.encode_msc("GO", device_id=2, cue="9")))  # not for us
            out.send(mido.Message("sysex", data=wire.encode_msc("GO", device_id=1, command_format=0x10, cue="1.5")))
            for b in wire.quarter_frames(wire.Timecode(0, 0, 10, 0, 30.0)):
                out.send(mido.Message.from_bytes([0xF1, b]))
            assert wait_for(lambda: len(show.calls) == 2)
        assert show.calls == [("cue_go", "1.5"), ("timecode", pytest.approx(10 + 2 / 30))]
        assert ctrl.stats()["bad_by_reason"] == {"msc_other_device": 1}
    finally:
        ctrl.stop()


SENDER = """
import sys, time, mido
from facerig.wire import midi as wire
b = mido.Backend("mido.backends.rtmidi", api="UNIX_JACK", load=True)
out = b.open_output("RtMidiIn Client:facerig")
print("ready", flush=True)
sys.stdin.readline()
go = mido.Message("sysex", data=wire.encode_msc("GO", cue="1"))
for i in range(20):
    out.send(mido.Message("note_on", note=36, velocity=100))
    out.send(go)
    out.send(mido.Message("note_on", note=37, velocity=100))
    time.sleep(0.05)
sys.stdin.readline()
"""


@pytest.mark.skipif(os.environ.get("FACERIG_STRESS") != "1",
                    reason="a stress run (FACERIG_STRESS=1): it failed 3 of 6 runs while jackd's log went to an "
                           "undrained pipe (jackd blocked on it under load); 6 of 6 passed since the log goes to "
                           "a file; opt-in until it has more runs behind it")
def test_no_message_is_lost_or_doubled_while_another_thread_holds_the_gil(jack, tmp_path):
    """A Python callback on JACK's process thread (mido's ports always install one) lost and doubled
    messages while the receiving process's other thread held the GIL, as a render loop does; the reader
    takes them from rtmidi's own queue instead.  Run with FACERIG_STRESS=1."""
    import threading

    show = RecordingShow()
    ctrl, _ = controller(tmp_path, "virtual", text="", show=show)
    ctrl.start()
    stop = threading.Event()

    def hog() -> None:
        x = 0
        while not stop.is_set():
            for i in range(200_000):
                x += i

    sender = None
    try:
        assert wait_for(lambda: FACERIG_IN in jack.get_output_names())
        sender = subprocess.Popen([sys.executable, "-c", SENDER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  text=True)
        assert sender.stdout.readline().strip() == "ready"
        hogs = [threading.Thread(target=hog, daemon=True) for _ in range(2)]
        for t in hogs:
            t.start()
        sender.stdin.write("go\n")
        sender.stdin.flush()
        assert wait_for(lambda: ctrl.stats().get("received", 0) >= 60)
        stop.set()
        sender.stdin.write("done\n")
        sender.stdin.flush()
        sender.wait(timeout=HANG_GUARD_S)
        s = ctrl.stats()
        assert s["received"] == 60 and s["msc"] == 20 and s["bad_by_reason"] == {"unmapped": 40}, s
        assert show.calls == [("cue_go", "1")] * 20
    finally:
        stop.set()
        if sender is not None and sender.poll() is None:
            sender.kill()
        ctrl.stop()


def test_hot_plug_a_jack_port_that_vanishes_and_returns_is_reopened(jack, tmp_path):
    ctrl, state = controller(tmp_path, "all")
    ctrl.start()
    port_name = "RtMidiOut Client:hotplug"
    try:
        out = jack.open_output("hotplug", virtual=True)
        assert wait_for(lambda: port_name in ctrl.ports.names())
        assert send_until(out, fourteen_bit(1000),
                          lambda: state.snapshot().targets["mouth"][1] == pytest.approx(latent(1000)))
        out.close()  # the device goes away; mido says nothing
        assert wait_for(lambda: port_name not in ctrl.ports.names())
        out = jack.open_output("hotplug", virtual=True)  # and comes back
        assert wait_for(lambda: port_name in ctrl.ports.names())
        assert ctrl.ports.opened == 2 and ctrl.ports.closed == 1
        assert send_until(out, fourteen_bit(15000),
                          lambda: state.snapshot().targets["mouth"][1] == pytest.approx(latent(15000)))
        out.close()
    finally:
        ctrl.stop()


def test_feedback_lights_a_pad_on_a_real_output_port(jack, tmp_path):
    status = {"show": {"preset": None}}
    text = "[[note]]\nnote = 36\naction = \"preset\"\nname = \"smile\"\nfeedback = true\n"
    ctrl, _ = controller(tmp_path, "virtual", text=text, status=lambda: status, output="virtual")
    got = []
    ctrl.start()
    try:
        feedback_port = "RtMidiOut Client:facerig"
        assert wait_for(lambda: feedback_port in jack.get_input_names())
        with jack.open_input(feedback_port, callback=got.append):
            status["show"] = {"preset": "smile"}
            assert wait_for(lambda: any(m.type == "note_on" and m.velocity == 127 for m in got))
        assert [(m.note, m.velocity) for m in got if m.type == "note_on"][-1] == (36, 127)
    finally:
        ctrl.stop()


def test_all_does_not_read_back_its_feedback_to_a_named_port(jack, tmp_path):
    """The connection to a named output is a sending port of facerig's own, listed among the inputs:
    read back, every pad light would press the pad again."""
    show = RecordingShow()
    show.preset_recall = lambda *a: show.calls.append(("preset_recall", *a))
    status = {"show": {"preset": None}}
    text = "[[note]]\nnote = 36\naction = \"preset\"\nname = \"smile\"\nfeedback = true\n"
    got = []
    with jack.open_input("pads", virtual=True, callback=got.append), jack.open_output("pad-keys", virtual=True) as out:
        ctrl, _ = controller(tmp_path, "all", text=text, show=show, status=lambda: status,
                             output="RtMidiIn Client:pads")
        ctrl.start()
        try:
            assert "RtMidiOut Client:pad-keys" in ctrl.ports.names()
            assert connected(out, ctrl)
            out.send(mido_note(36))
            assert wait_for(lambda: show.calls)
            status["show"] = {"preset": "smile"}
            assert wait_for(lambda: any(m.type == "note_on" and m.velocity == 127 for m in got))
            ctrl.ports.poll()
            assert ctrl.ports.names() == ["RtMidiOut Client:pad-keys"], ctrl.ports.names()
            assert any(n.startswith("facerig-feedback") for n in jack.get_output_names() + jack.get_input_names())
            assert show.calls == [("preset_recall", "smile", None, None)]  # the light pressed nothing
        finally:
            ctrl.stop()


def mido_note(note: int, velocity: int = 100):
    import mido

    return mido.Message("note_on", note=note, velocity=velocity)


# -- the real server and the CLI ---------------------------------------------------------------------
def serve(head, tmp_path, *extra: str) -> tuple[subprocess.Popen, str]:
    config = tmp_path / "serve.toml"
    config.write_text(f"[smoothing]\ntime_constant = 0.0\n[midi]\napi = \"jack\"\nmapping = "
                      f"\"{mapping(tmp_path, FOURTEEN_BIT)}\"\n")
    proc, _, pub = start_server(head, "--config", str(config), *extra, cwd=tmp_path)
    _SPAWNED.append(proc)
    return proc, pub


def mouth_frame(sub, matches, resend) -> list[float] | None:
    """The mouth latents of the first received frame for which ``matches(mouth)`` holds, ``resend()``
    every half second meanwhile (see send_until); None when the hang guard runs out."""
    from facerig.wire import stream

    hang_guard_deadline = time.monotonic() + HANG_GUARD_S
    next_send = 0.0
    while time.monotonic() < hang_guard_deadline:
        if time.monotonic() >= next_send:
            resend()
            next_send = time.monotonic() + 0.5
        if sub.poll(100):
            mouth = stream.decode(sub.recv_multipart()).header["latents"]["mouth"]
            if matches(mouth):
                return mouth
    return None


def frame_showing(sub, want: float, resend) -> float:
    """mouth.1 of the first frame whose header shows ``want``."""
    mouth = mouth_frame(sub, lambda m: m[1] == pytest.approx(want, abs=1e-9), resend)
    if mouth is None:
        pytest.fail(f"hang guard: no frame showed mouth.1 = {want}")
    return mouth[1]


@pytest.mark.gl
def test_serve_shows_a_14bit_cc_in_the_frame_stream(jack, tmp_path, synthetic_head):
    import zmq

    proc, pub = serve(synthetic_head, tmp_path, "--midi", "virtual")
    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"frame")
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(pub)
    try:
        assert wait_for(lambda: FACERIG_IN in jack.get_output_names() or proc.poll() is not None, poll_s=0.05)
        assert proc.poll() is None, proc.communicate()[1]
        with jack.open_output(FACERIG_IN) as out:
            shown = []
            for value in (4000, 4001):
                msgs = fourteen_bit(value)
                shown.append(frame_showing(sub, latent(value), lambda msgs=msgs: [out.send(m) for m in msgs]))
        assert 0 < shown[1] - shown[0] < 8.0 / 127 / 100  # one 14-bit step: far finer than a 7-bit one
    finally:
        sub.close(0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 0 and "Traceback" not in err, err


@pytest.mark.gl
def test_serve_with_an_unknown_port_is_one_line_listing_the_ports(jack, tmp_path, synthetic_head):
    with jack.open_output("keys", virtual=True):
        proc, _ = serve(synthetic_head, tmp_path, "--midi", "drums")
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode != 0
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1 and "no input port 'drums'" in errors[0] and "'RtMidiOut Client:keys'" in errors[0], err
    assert "Traceback" not in err


_SPAWNED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _reap():
    """A facerig process a failed test leaves behind is killed: left alone it would wait forever on the
    module's JACK server, which is gone once the module ends."""
    yield
    while _SPAWNED:
        proc = _SPAWNED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def facerig(*args: str, cwd=None, **kwargs) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "facerig", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=cwd, **kwargs)
    _SPAWNED.append(proc)
    return proc


def first_line(proc: subprocess.Popen) -> str:
    """The process's first line of output; a failure after the hang guard (a bare readline could block)."""
    return returns(proc.stdout.readline, what="the first line of facerig midi learn")


def test_midi_list_prints_the_ports(jack):
    with jack.open_output("faders", virtual=True), jack.open_input("lights", virtual=True):
        out, err = facerig("midi", "list", "--api", "jack").communicate(timeout=HANG_GUARD_S)
    assert "MIDI API: jack" in out, err
    inputs, _, outputs = out.partition("output ports")
    assert "RtMidiOut Client:faders" in inputs and "RtMidiIn Client:lights" in outputs


def test_midi_learn_writes_a_14bit_fader_and_a_pad_into_the_show_folder(jack, tmp_path):
    import mido

    show = tmp_path / "facerig-show"
    with jack.open_output("surface", virtual=True) as out:
        proc = facerig("midi", "learn", "--api", "jack", "--axis", "mouth.1", "--settle", "0.5", cwd=tmp_path)
        assert "listening on RtMidiOut Client:surface" in first_line(proc)
        sweep = [msg for v in range(0, 16384, 256) for msg in fourteen_bit(v)]
        send_until(out, sweep, lambda: proc.poll() is not None, every_s=2.0)  # settle is 0.5 s
        stdout, err = proc.communicate(timeout=HANG_GUARD_S)
        assert proc.returncode == 0, err
        assert "14-bit" in stdout and "cc 3 + 35" in stdout

        proc = facerig("midi", "learn", "--api", "jack", "--preset", "smile", "--seconds", "0.5", "--velocity",
                       "--feedback", cwd=tmp_path)
        first_line(proc)
        send_until(out, [mido.Message("note_on", channel=9, note=40, velocity=90)], lambda: proc.poll() is not None)
        stdout, err = proc.communicate(timeout=HANG_GUARD_S)
        assert proc.returncode == 0, err
    from facerig.control import midimap

    learnt = midimap.load_mapping(show / "midi.toml")
    (fader,) = [m for m in learnt.cc if (m.region, m.axis) == ("mouth", 1)]
    assert (fader.control, fader.bits, fader.channel) == (3, 14, 1)
    (pad,) = learnt.note
    assert (pad.note, pad.channel, pad.action, pad.name, pad.seconds, pad.velocity, pad.feedback) == (
        40, 10, "preset", "smile", 0.5, True, True)
    assert "# facerig MIDI mapping" in (show / "midi.toml").read_text()  # started from the mapping in use


def test_midi_learn_gives_up_with_one_line(jack, tmp_path):
    proc = facerig("midi", "learn", "--api", "jack", "--axis", "eyes.0", "--timeout", "0.5", cwd=tmp_path)
    _, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 1 and "nothing to learn within 0.5 s" in err and "Traceback" not in err
    assert not (tmp_path / "facerig-show").exists()


SHOW = """\
[settings]
blend_s = 0.0
preset_seconds = 0.0

[presets.smile]
mouth = [3.0, 1.0]

[clips.talk]
file = "talk.jsonl"
regions = ["mouth"]

[[cues]]
number = "1.5"
clip = "talk"
loop = true
"""
SHOW_MIDI = """\
[[note]]
note = 36
action = "preset"
name = "smile"
feedback = true
"""
CLIP_MOUTH = [2.5, -1.5]


@pytest.mark.gl
def test_msc_go_and_a_pad_drive_the_show_of_a_real_server(jack, tmp_path, synthetic_head):
    """MSC GO from a MIDI port starts the cue's clip, whose latents reach the frame stream; a pad (mapped
    in the show folder's own midi.toml) recalls a preset, and its light comes on at the feedback port."""
    import json

    import mido
    import zmq


    show = tmp_path / "show"
    show.mkdir()
    (show / "show.toml").write_text(SHOW)
    (show / "midi.toml").write_text(SHOW_MIDI)
    with open(show / "talk.jsonl", "w") as fh:
        for i in range(30):
            fh.write(json.dumps({"t": i / 30, "mouth": CLIP_MOUTH}) + "\n")
    config = tmp_path / "serve.toml"
    config.write_text("[smoothing]\ntime_constant = 0.0\n[midi]\napi = \"jack\"\noutput = \"virtual\"\n")
    pub = f"tcp://127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "facerig", "serve", "--head", str(synthetic_head), "--config", str(config),
         "--show", str(show), "--midi", "virtual", "--osc", "none", "--zmq-out", pub, "--zmq-in", "none",
         "--zmq-pull", "none", "--web", "none"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"frame")
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(pub)

    def mouth_shows(want, resend) -> bool:
        close = lambda m: all(abs(a - b) < 1e-6 for a, b in zip(m, want, strict=True))  # noqa: E731
        return mouth_frame(sub, close, resend) is not None

    lights = []
    try:
        assert wait_for(lambda: FACERIG_IN in jack.get_output_names() or proc.poll() is not None, poll_s=0.05)
        assert proc.poll() is None, proc.communicate()[1]
        with jack.open_output(FACERIG_IN) as out, jack.open_input("RtMidiOut Client:facerig", callback=lights.append):
            go = mido.Message("sysex", data=wire.encode_msc("GO", device_id=0, command_format=0x10, cue="1.50"))
            assert mouth_shows(CLIP_MOUTH, lambda: out.send(go)), "the cue's clip never reached the stream"
            pad = mido.Message("note_on", note=36, velocity=100)
            assert mouth_shows([3.0, 1.0], lambda: out.send(pad)), "the pad's preset never reached the stream"
            assert wait_for(lambda: any(m.type == "note_on" and m.note == 36 and m.velocity == 127 for m in lights))
    finally:
        sub.close(0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert f"mapping {show / 'midi.toml'}" in err  # the show folder's own mapping replaced the shipped one
