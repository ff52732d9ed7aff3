"""The MIDI controller without MIDI hardware: real message bytes (what a port delivers) through the
dispatch the port reader uses; ports played by a fake MIDI system that comes and goes.  Real rtmidi
ports through JACK are in test_midi_jack.py."""

from __future__ import annotations

import logging
import textwrap
import time

import pytest

from facerig import ShowError
from facerig.control import midiport
from facerig.control.midiport import InputPorts, MidiUnavailable
from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.errors import ConfigError, FacerigError
from facerig.wire import midi as wire
from facerig_controllers.midi import MidiController
from waiting import wait_for

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}


class FakeShow:
    """A ShowTarget that records calls; ``refuse`` makes a call raise ShowError."""

    def __init__(self, refuse: dict[str, ShowError] | None = None) -> None:
        self.calls: list[tuple] = []
        self.refuse = refuse or {}

    def __getattr__(self, name):
        if name.startswith("_") or name in ("calls", "refuse"):
            raise AttributeError(name)

        def call(*args, **kwargs):
            if name in self.refuse:
                raise self.refuse[name]
            self.calls.append((name, *args, *kwargs.values()))
        return call


class FakePort:
    """An input (``inbox``: raw messages a device sent, taken by poll) or an output (``sent``)."""

    def __init__(self, name: str) -> None:
        self.name, self.inbox, self.sent, self.closed = name, [], [], False

    def poll(self):
        out, self.inbox = self.inbox, []
        return out

    def send(self, msg) -> None:
        self.sent.append(msg)

    def close(self) -> None:
        self.closed = True


class FakeSystem:
    """Ports a test can plug in and pull out."""

    api = "fake"

    def __init__(self, inputs=(), outputs=()) -> None:
        self.in_names, self.out_names = list(inputs), list(outputs)
        self.opened: list[FakePort] = []

    def inputs(self):
        return list(self.in_names)

    def outputs(self):
        return list(self.out_names)

    def open_input(self, name, virtual=False):
        port = FakePort(name)
        self.opened.append(port)
        return port

    def open_output(self, name, virtual=False):
        port = FakePort(name)
        self.opened.append(port)
        # a sending port is among everyone's inputs, as on JACK and ALSA: a virtual one by its name, a
        # connection to a named port by the port facerig's client makes for it
        self.in_names.append(f"RtMidiOut Client:{name}" if virtual else "RtMidiOut Client-01:RtMidi output")
        return port

    def close(self) -> None:
        pass


def mapping_file(tmp_path, text: str):
    path = tmp_path / "midi.toml"
    path.write_text(textwrap.dedent(text))
    return path


def make(tmp_path, text: str = "", show=None, status=lambda: {}, endpoint="all", system=None, **options):
    state = ControlState(BOUNDS, SmoothingConfig(time_constant=0))
    opts = {"mapping": str(mapping_file(tmp_path, text)), **options}
    ctrl = MidiController(endpoint, ControllerContext(state, status, show), opts, system=system)
    ctrl.load_mapping()
    return ctrl, state


def targets(state):
    return state.snapshot().targets


FADERS = """
[[cc]]
control = 7
region = "mouth"
axis = 1
min = -2.0
max = 4.0

[[cc]]
control = 2
bits = 14
region = "eyes"
axis = 0
"""


# -- faders, knobs, wheels ---------------------------------------------------------------------------
def test_a_7bit_fader_spans_its_range(tmp_path):
    ctrl, state = make(tmp_path, FADERS)
    ctrl.feed(bytes([0xB0, 7, 0]))
    assert targets(state)["mouth"][1] == -2.0
    ctrl.feed(bytes([0xB0, 7, 127]))
    assert targets(state)["mouth"][1] == 4.0
    ctrl.feed(bytes([0xB0, 7, 64]))
    assert targets(state)["mouth"][1] == pytest.approx(-2.0 + 6.0 * 64 / 127)
    assert ctrl.stats()["bad"] == 0


def test_a_14bit_pair_moves_in_steps_finer_than_a_7bit_step(tmp_path):
    ctrl, state = make(tmp_path, FADERS)
    seen = []
    for lsb in range(0, 8):
        ctrl.feed(bytes([0xB0, 2, 64, 0xB0, 34, lsb]))  # MSB on 2, LSB on 2 + 32
        seen.append(targets(state)["eyes"][0])
    steps = [b - a for a, b in zip(seen, seen[1:], strict=False)]
    seven_bit_step = 8.0 / 127
    assert all(0 < s < seven_bit_step / 100 for s in steps), steps
    assert seen[0] == pytest.approx(-4 + 8 * (64 << 7) / 16383)
    ctrl.feed(bytes([0xB0, 2, 127, 0xB0, 34, 127]))
    assert targets(state)["eyes"][0] == 4.0
    ctrl.feed(bytes([0xB0, 2, 0, 0xB0, 34, 0]))
    assert targets(state)["eyes"][0] == -4.0


def test_a_14bit_control_that_sends_only_msbs_still_moves(tmp_path):
    ctrl, state = make(tmp_path, FADERS)
    ctrl.feed(bytes([0xB0, 2, 64]))
    assert targets(state)["eyes"][0] == pytest.approx(-4 + 8 * (64 << 7) / 16383)


def test_curves_bend_the_travel_and_keep_the_ends(tmp_path):
    text = "".join(f"""
[[cc]]
control = {c}
region = "eyes"
axis = {axis}
min = 0.0
max = 4.0
curve = "{curve}"
shape = 4.0
""" for c, axis, curve in ((20, 0, "exp"), (21, 1, "log")))
    ctrl, state = make(tmp_path, text)
    ctrl.feed(bytes([0xB0, 20, 64, 0xB0, 21, 64]))
    exp_mid, log_mid = targets(state)["eyes"]
    linear = 4.0 * 64 / 127
    assert exp_mid < linear - 1 and log_mid > linear + 0.5  # exp: finer near min; log: finer near max
    ctrl.feed(bytes([0xB0, 20, 127, 0xB0, 21, 0]))
    assert targets(state)["eyes"] == (4.0, 0.0)


@pytest.mark.parametrize("style, up, down", [
    ("twos_complement", 0x01, 0x7F),
    ("offset", 0x41, 0x3F),
    ("sign_magnitude", 0x01, 0x41),
])
def test_relative_encoders_step_and_stop_at_the_range(tmp_path, style, up, down):
    ctrl, state = make(tmp_path, f"""
[[cc]]
control = 10
mode = "relative"
relative = "{style}"
step = 0.5
region = "mouth"
axis = 0
min = -1.0
max = 1.0
""")
    ctrl.feed(bytes([0xB0, 10, up]))
    assert targets(state)["mouth"][0] == 0.5  # from the middle (no status to start from)
    ctrl.feed(bytes([0xB0, 10, up, 0xB0, 10, up, 0xB0, 10, up]))
    assert targets(state)["mouth"][0] == 1.0  # held at max
    ctrl.feed(bytes([0xB0, 10, down]))
    assert targets(state)["mouth"][0] == 0.5


def test_an_idle_encoder_continues_from_where_another_source_left_the_axis(tmp_path, monkeypatch):
    import facerig_controllers.midi as m

    status = {"latents": {"mouth": [-3.0, 0.0]}}
    ctrl, state = make(tmp_path, """
[[cc]]
control = 10
mode = "relative"
step = 0.25
region = "mouth"
""", status=lambda: status)
    ctrl.feed(bytes([0xB0, 10, 1]))
    assert targets(state)["mouth"][0] == -2.75
    status["latents"]["mouth"][0] = 2.0  # a preset moved it
    clock = [time.monotonic() + m.RESYNC_S + 1]
    monkeypatch.setattr(m.time, "monotonic", lambda: clock[0])
    ctrl.feed(bytes([0xB0, 10, 1]))
    assert targets(state)["mouth"][0] == 2.25


def test_pitch_bend_centre_is_midway(tmp_path):
    ctrl, state = make(tmp_path, """
[[pitchbend]]
region = "eyes"
axis = 1
min = -2.0
max = 2.0
""")
    ctrl.feed(bytes([0xE0, 0x00, 0x40]))  # centre
    assert targets(state)["eyes"][1] == 0.0
    ctrl.feed(bytes([0xE0, 0x7F, 0x7F]))
    assert targets(state)["eyes"][1] == 2.0
    ctrl.feed(bytes([0xE0, 0x00, 0x00]))
    assert targets(state)["eyes"][1] == -2.0


def test_channel_filters(tmp_path):
    ctrl, state = make(tmp_path, """
[[cc]]
control = 7
channel = 2
region = "mouth"
axis = 1
""")
    ctrl.feed(bytes([0xB0, 7, 127]))  # channel 1: not this mapping
    assert targets(state)["mouth"][1] == 0.0
    assert ctrl.stats()["bad_by_reason"] == {"unmapped": 1}
    ctrl.feed(bytes([0xB1, 7, 127]))  # channel 2
    assert targets(state)["mouth"][1] == 4.0


def test_a_batch_of_moves_is_one_event_with_the_newest_values(tmp_path):
    ctrl, state = make(tmp_path, FADERS)
    ctrl.feed(b"".join(bytes([0xB0, 7, v]) for v in range(0, 128, 8)) + bytes([0xB0, 7, 5]))
    snap = state.snapshot()
    assert snap.applied == 1 and snap.targets["mouth"][1] == pytest.approx(-2.0 + 6.0 * 5 / 127)


def test_unmapped_and_odd_input_is_counted_never_raised(tmp_path):
    ctrl, state = make(tmp_path, FADERS)
    ctrl.feed(bytes([0xB0, 99, 1, 0x90, 60, 100, 0xC0, 5, 0xF8, 0x80, 60, 0]))
    s = ctrl.stats()
    assert s["bad_by_reason"] == {"unmapped": 3}  # cc 99, note 60, program change; clock and note-off pass
    assert s["received"] == 5


# -- pads, MSC and MTC to the show -------------------------------------------------------------------
PADS = """
[[note]]
note = 36
action = "preset"
name = "smile"
seconds = 1.26
velocity = true

[[note]]
note = 37
action = "clip"
name = "blink"
loop = true

[[note]]
note = 38
action = "cue_go"

[[note]]
note = 39
action = "cue_go"
name = "2.5"
channel = 10
"""


def test_pads_fire_show_actions_and_pass_velocity_where_asked(tmp_path):
    show = FakeShow()
    ctrl, _ = make(tmp_path, PADS, show=show)
    ctrl.feed(bytes([0x90, 36, 127, 0x90, 36, 1, 0x90, 36, 64]))
    ctrl.feed(bytes([0x90, 37, 100, 0x90, 38, 100, 0x99, 39, 100]))
    ctrl.feed(bytes([0x90, 39, 100, 0x90, 36, 0]))  # channel 1: unmapped; velocity 0 is a note-off
    assert show.calls == [("preset_recall", "smile", 1.26, 1.0), ("preset_recall", "smile", 1.26, 1 / 127),
                          ("preset_recall", "smile", 1.26, 64 / 127), ("clip_play", "blink", True, None),
                          ("cue_go", None), ("cue_go", "2.5")]
    assert ctrl.stats()["bad_by_reason"] == {"unmapped": 1}


def test_without_a_show_folder_show_input_is_counted(tmp_path):
    ctrl, _ = make(tmp_path, PADS, show=None)
    ctrl.feed(bytes([0x90, 36, 100]) + bytes([0xF0, *wire.encode_msc("GO", cue="1"), 0xF7]))
    assert ctrl.stats()["bad_by_reason"] == {"no_show": 2}


def test_refusals_of_the_show_are_counted_by_their_reason(tmp_path):
    show = FakeShow(refuse={"cue_go": ShowError("unknown_cue", "cue 9 is not in show.toml")})
    ctrl, _ = make(tmp_path, PADS, show=show)
    ctrl.feed(bytes([0xF0, *wire.encode_msc("GO", cue="9"), 0xF7]))
    assert ctrl.stats()["bad_by_reason"] == {"unknown_cue": 1}


def sysex(data: bytes) -> bytes:
    return bytes([0xF0]) + data + bytes([0xF7])


def test_msc_commands_reach_the_show(tmp_path):
    show = FakeShow()
    ctrl, _ = make(tmp_path, "", show=show)
    for command, cue in (("GO", "1.5"), ("GO", None), ("STOP", "1.5"), ("RESUME", None), ("LOAD", "3"),
                         ("ALL_OFF", None), ("RESET", None)):
        ctrl.feed(sysex(wire.encode_msc(command, device_id=1, command_format=0x10, cue=cue)))
    # a lighting desk's GO with number, list and path
    ctrl.feed(bytes([0xF0, 0x7F, 0x01, 0x02, 0x01, 0x01]) + b"12.5\x003\x001" + bytes([0xF7]))
    assert show.calls == [("cue_go", "1.5"), ("cue_go", None), ("cue_stop", "1.5"), ("cue_resume", None),
                          ("cue_load", "3"), ("all_off",), ("reset",), ("cue_go", "12.5")]
    assert ctrl.stats()["msc"] == 8 and ctrl.stats()["bad"] == 0


def test_msc_device_id_filter_with_all_call_and_groups(tmp_path):
    show = FakeShow()
    ctrl, _ = make(tmp_path, "[msc]\ndevice_id = 3\ngroups = [0x71]\n", show=show)
    for dev in (3, 0x7F, 0x71, 4, 0x72):
        ctrl.feed(sysex(wire.encode_msc("GO", device_id=dev, cue=str(dev))))
    assert show.calls == [("cue_go", "3"), ("cue_go", "127"), ("cue_go", "113")]
    assert ctrl.stats()["bad_by_reason"] == {"msc_other_device": 2}


@pytest.mark.parametrize("raw, reason", [
    (sysex(bytes([0x7F, 0x7F, 0x02])), "bad_sysex"),  # truncated: no format, no command
    (sysex(bytes([0x7F, 0x7F, 0x02, 0x7F, 0x01]) + b"1" * 200), "bad_sysex"),  # overlong
    (sysex(bytes([0x7F, 0x7F, 0x02, 0x7F, 0x01]) + b"1..2"), "bad_sysex"),
    (sysex(wire.encode_msc("LOAD")), "bad_sysex"),  # LOAD needs a cue
    (sysex(wire.encode_msc("FIRE")), "msc_unsupported"),
    (sysex(bytes([0x7E, 0x7F, 0x06, 0x01])), "unmapped"),  # a device inquiry, not for us
    (sysex(bytes([0x7F, 0x7F, 0x01, 0x01, 0x00, 0x3C, 0x00, 0x00])), "bad_sysex"),  # MTC minute 60
])
def test_bad_sysex_is_counted(tmp_path, raw, reason):
    show = FakeShow()
    ctrl, _ = make(tmp_path, "", show=show)
    ctrl.feed(raw)
    assert ctrl.stats()["bad_by_reason"] == {reason: 1} and show.calls == []


def test_mtc_quarter_and_full_frames_drive_the_show_clock(tmp_path):
    show = FakeShow()
    ctrl, _ = make(tmp_path, "", show=show)
    tc = wire.Timecode(1, 2, 3, 4, 25.0)
    ctrl.feed(b"".join(bytes([0xF1, b]) for b in wire.quarter_frames(tc)))
    # the receiver adds the two frames the eight pieces took to send
    assert show.calls == [("timecode", pytest.approx(3600 + 120 + 3 + 6 / 25))]
    ctrl.feed(sysex(bytes([0x7F, 0x7F, 0x01, 0x01, 1 << 5 | 1, 2, 3, 4])))  # full frame at 25 fps
    assert show.calls[-1] == ("timecode", pytest.approx(3600 + 120 + 3 + 4 / 25))


def test_msc_and_mtc_can_be_turned_off(tmp_path):
    show = FakeShow()
    ctrl, _ = make(tmp_path, "[msc]\nenabled = false\n[mtc]\nenabled = false\n", show=show)
    ctrl.feed(sysex(wire.encode_msc("GO", cue="1")))
    ctrl.feed(b"".join(bytes([0xF1, b]) for b in wire.quarter_frames(wire.Timecode(0, 0, 1, 0, 30.0))))
    assert show.calls == [] and ctrl.stats()["bad"] == 0 and ctrl.stats()["msc_ignored"] == 1


def test_dropped_input_is_logged_rate_limited(tmp_path, caplog, monkeypatch):
    import facerig_controllers.midi as m

    ctrl, _ = make(tmp_path, "")
    clock = [1000.0]
    monkeypatch.setattr(m.time, "monotonic", lambda: clock[0])
    with caplog.at_level(logging.WARNING):
        for _ in range(50):
            ctrl.feed(bytes([0xB0, 99, 1]))
        clock[0] += m.LOG_EVERY_S + 1
        ctrl.feed(bytes([0xB0, 99, 1]))
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines  # the first, then one summary line after the interval
    assert "50 more dropped (unmapped)" in lines[1]
    assert ctrl.stats()["bad"] == 51


# -- mapping files ----------------------------------------------------------------------------------
@pytest.mark.parametrize("text, words", [
    ("[[cc]]\ncontrol = 200\nregion = \"eyes\"\n", "cc[0].control: must be 0..127"),
    ("[[cc]]\ncontrol = 40\nbits = 14\nregion = \"eyes\"\n", "cc[0].control: must be 0..31"),
    ("[[cc]]\ncontrol = 4\nregion = \"eyes\"\nchannel = 17\n", "cc[0].channel"),
    ("[[cc]]\ncontrol = 4\nregion = \"eyes\"\ncurve = \"cubic\"\n", "cc[0].curve"),
    ("[[cc]]\ncontrol = 4\nregion = \"eyes\"\nwhat = 1\n", "cc[0].what: unknown key"),
    ("[[cc]]\ncontrol = 4\nregion = \"nose\"\n", "cc[0].region: this head has no region 'nose'"),
    ("[[cc]]\ncontrol = 4\nregion = \"eyes\"\naxis = 2\n", "cc[0].axis: region 'eyes' has 2 latent axes"),
    ("[[cc]]\ncontrol = 4\nbits = 14\nregion = \"eyes\"\n[[cc]]\ncontrol = 36\nregion = \"mouth\"\n",
     "cc[1] maps control 36, the LSB of cc[0]"),
    ("[[note]]\nnote = 1\naction = \"preset\"\n", "note[0].name: action 'preset' needs a name"),
    ("[[note]]\nnote = 1\naction = \"cue_go\"\nvelocity = true\n", "note[0].velocity"),
    ("[[note]]\nnote = 1\naction = \"preset\"\nname = \"a\"\nloop = true\n", "note[0].loop"),
    ("[[note]]\nnote = 1\naction = \"cue_go\"\nname = \"one\"\n", "note[0].name"),
    ("[msc]\ndevice_id = 120\n", "msc.device_id"),
    ("[[cc]]\ncontrol = 4\n", "cc[0].region: missing"),
])
def test_bad_mapping_files_name_the_file_and_key(tmp_path, text, words):
    with pytest.raises(ConfigError) as err:
        make(tmp_path, text)
    assert "midi.toml" in str(err.value) and words in str(err.value)


def test_the_shipped_mapping_loads_and_skips_regions_a_head_lacks(tmp_path, caplog):
    state = ControlState({"mouth": [[-4, 4], [-4, 4]]}, SmoothingConfig(time_constant=0))
    ctrl = MidiController("all", ControllerContext(state), {})
    with caplog.at_level(logging.INFO):
        ctrl.load_mapping()
    assert ctrl.mapping_file.name == "midi.toml" and ctrl.mapping.cc
    assert all(m.region == "mouth" for m in ctrl.mapping.cc) and not ctrl.mapping.pitchbend
    assert "no region 'eyes'" in caplog.text


def test_the_show_folders_mapping_replaces_the_shipped_one(tmp_path):
    show_dir = tmp_path / "show"
    show_dir.mkdir()
    (show_dir / "midi.toml").write_text("[[cc]]\ncontrol = 90\nregion = \"eyes\"\n")
    state = ControlState(BOUNDS, SmoothingConfig(time_constant=0))
    ctrl = MidiController("all", ControllerContext(state), {"show_dir": str(show_dir)})
    ctrl.load_mapping()
    assert ctrl.mapping_file == show_dir / "midi.toml" and [m.control for m in ctrl.mapping.cc] == [90]
    explicit = mapping_file(tmp_path, "[[cc]]\ncontrol = 91\nregion = \"eyes\"\n")
    ctrl = MidiController("all", ControllerContext(state), {"show_dir": str(show_dir), "mapping": str(explicit)})
    ctrl.load_mapping()
    assert [m.control for m in ctrl.mapping.cc] == [91]


# -- feedback ------------------------------------------------------------------------------------------
FEEDBACK = """
[feedback]
hold_s = 0.5
interval_s = 0.05

[[cc]]
control = 7
channel = 3
region = "mouth"
axis = 1
feedback = true

[[cc]]
control = 2
bits = 14
region = "eyes"
feedback = true

[[note]]
note = 36
action = "preset"
name = "smile"
feedback = true

[[note]]
note = 38
action = "cue_go"
name = "1.5"
feedback = true
"""


def test_motor_faders_follow_other_sources_but_not_the_hand(tmp_path):
    ctrl, _ = make(tmp_path, FEEDBACK)
    t0 = 100.0
    status = {"latents": {"mouth": [0.0, 4.0], "eyes": [0.0, 0.0]}}
    out = ctrl.feedback(status, now=t0)
    cc = [(m.channel, m.control, m.value) for m in out if m.type == "control_change"]
    assert (2, 7, 127) in cc  # channel 3 -> mido's 2
    assert (0, 2, 64) in cc and (0, 34, 0) in cc  # 14-bit: MSB then LSB of 8192
    assert ctrl.feedback(status, now=t0 + 1) == []  # nothing moved: nothing sent
    # the hand moves fader 7 to the middle: no feedback to it while it is held
    ctrl.feed(bytes([0xB2, 7, 64]))
    status["latents"]["mouth"][1] = -4.0  # while another source moves the axis
    held_from = time.monotonic()
    assert not [x for x in ctrl.feedback(status, now=held_from) if x.type == "control_change"]
    later = ctrl.feedback(status, now=held_from + 1.0)
    assert [(x.control, x.value) for x in later if x.type == "control_change"] == [(7, 0)]


def test_pads_light_for_the_active_preset_and_cue(tmp_path):
    ctrl, _ = make(tmp_path, FEEDBACK)
    port = FakePort("out")
    ctrl.out = port
    ctrl.feedback({"show": {"preset": None, "cue": None}}, now=1.0)
    assert [(m.note, m.velocity) for m in port.sent if m.type == "note_on"] == [(36, 0), (38, 0)]
    port.sent.clear()
    ctrl.feedback({"show": {"preset": "smile", "cue": "1.50"}}, now=2.0)  # 1.50 is cue 1.5
    assert [(m.note, m.velocity) for m in port.sent] == [(36, 127), (38, 127)]
    port.sent.clear()
    ctrl.feedback({"show": {"preset": "smile", "cue": "1.50"}}, now=3.0)
    assert port.sent == []  # only changes are sent
    ctrl.feedback({"show": {"preset": "frown", "cue": "1.50"}}, now=4.0)
    assert [(m.note, m.velocity) for m in port.sent] == [(36, 0)]
    assert ctrl.stats()["feedback_sent"] == 5


# -- ports (a fake MIDI system) -----------------------------------------------------------------------
def test_the_port_reader_reaches_the_control_state(tmp_path):
    system = FakeSystem(inputs=["nanoKONTROL2 MIDI 1"])
    ctrl, state = make(tmp_path, FADERS, system=system)
    ctrl.start()
    try:
        (port,) = system.opened
        port.inbox += [[0xB0, 7, 127], [0xB0, 2, 127], [0xB0, 34, 127]]  # what rtmidi's queue holds
        assert wait_for(lambda: targets(state) == {"eyes": (4.0, 0.0), "mouth": (0.0, 4.0)})
    finally:
        ctrl.stop()
    assert port.closed


def test_malformed_messages_from_a_port_are_counted(tmp_path):
    ctrl, state = make(tmp_path, FADERS)
    ctrl.handle_raw([("p", [0x90, 200, 1]), ("p", [0xB0, 7]), ("p", [0xB0, 7, 127])])
    assert ctrl.stats()["bad_by_reason"] == {"bad_message": 2} and targets(state)["mouth"][1] == 4.0


def test_short_pitch_bend_and_quarter_frame_from_a_port_are_counted_not_raised(tmp_path):
    """Found by the fuzz campaign (docs/reliability.md): mido indexes past a short pitch bend's or MTC
    quarter frame's data with an IndexError, which took the whole batch down with it."""
    ctrl, state = make(tmp_path, FADERS)
    ctrl.handle_raw([("p", [0xE0, 0]), ("p", [0xF1]), ("p", [0xB0, 7, 127])])
    assert ctrl.stats()["bad_by_reason"] == {"bad_message": 2} and targets(state)["mouth"][1] == 4.0


def test_hot_plug_a_port_that_vanishes_and_returns_is_reopened():
    names = ["pads"]
    opened = []
    ports = InputPorts("all", list_ports=lambda: list(names),
                       open_port=lambda name: opened.append(FakePort(name)) or opened[-1])
    ports.poll()
    assert ports.names() == ["pads"] and ports.opened == 1
    ports.poll()
    assert ports.opened == 1  # still there: left alone
    names.clear()
    ports.poll()
    assert ports.names() == [] and opened[0].closed and ports.closed == 1
    names.extend(["pads", "keys"])
    ports.poll()
    assert ports.names() == ["keys", "pads"] and ports.opened == 3


def test_a_named_port_matches_without_alsa_numbers_and_is_reopened():
    names = ["nanoKONTROL2:nanoKONTROL2 MIDI 1 20:0", "Midi Through:Midi Through Port-0 14:0"]
    ports = InputPorts("nanoKONTROL2:nanoKONTROL2 MIDI 1 20:0", list_ports=lambda: list(names),
                       open_port=FakePort)
    ports.poll()
    assert ports.names() == ["nanoKONTROL2:nanoKONTROL2 MIDI 1 20:0"]
    names[0] = "nanoKONTROL2:nanoKONTROL2 MIDI 1 24:0"  # plugged in again: ALSA gave it a new client id
    ports.poll()
    assert ports.names() == ["nanoKONTROL2:nanoKONTROL2 MIDI 1 24:0"]


@pytest.mark.parametrize("output, own", [("virtual", "RtMidiOut Client:facerig"),
                                         ("lights", "RtMidiOut Client-01:RtMidi output")])
def test_all_never_reads_its_own_feedback_output(tmp_path, output, own):
    system = FakeSystem(inputs=["keys"], outputs=["lights"])
    ctrl, _ = make(tmp_path, FEEDBACK, system=system, output=output)
    ctrl.start()
    try:
        assert own in system.inputs()
        ctrl.ports.poll()
        assert ctrl.ports.names() == ["keys"]
    finally:
        ctrl.stop()


def test_a_feedback_output_that_vanishes_and_returns_is_reopened_and_told_again(tmp_path):
    system = FakeSystem(inputs=["keys"], outputs=["lights"])
    ctrl, _ = make(tmp_path, FEEDBACK, system=system, output="lights")
    ctrl.load_mapping()
    ctrl._open()
    try:
        first = ctrl.out
        ctrl.feedback({"show": {"preset": "smile"}}, now=1.0)
        assert [(m.note, m.velocity) for m in first.sent] == [(36, 127), (38, 0)]
        system.out_names.clear()  # unplugged
        ctrl._watch_output()
        assert ctrl.out is None and first.closed
        ctrl.feedback({"show": {"preset": "smile"}}, now=2.0)  # nowhere to send: nothing breaks
        system.out_names.append("lights")  # plugged back in
        ctrl._watch_output()
        assert ctrl.out is not None and ctrl.out is not first
        ctrl.feedback({"show": {"preset": "smile"}}, now=3.0)
        assert [(m.note, m.velocity) for m in ctrl.out.sent] == [(36, 127), (38, 0)]  # the lights again
        ctrl.ports.poll()
        assert ctrl.ports.names() == ["keys"]  # neither output connection is read back in
    finally:
        ctrl._close()


def test_unknown_port_name_at_start_lists_the_ports(tmp_path):
    system = FakeSystem(inputs=["keys", "pads"])
    ctrl, _ = make(tmp_path, FADERS, system=system, endpoint="drums")
    with pytest.raises(FacerigError, match="no input port 'drums'; input ports: 'keys', 'pads'"):
        ctrl.start()
    ctrl, _ = make(tmp_path, FADERS, system=system, output="lights")
    with pytest.raises(FacerigError, match="no output port 'lights'"):
        ctrl.start()


def test_no_midi_system_is_not_an_error_for_all_but_is_for_a_name(tmp_path, monkeypatch, caplog):
    import facerig_controllers.midi as m

    def none(api):
        raise MidiUnavailable("no MIDI system: alsa: no ALSA sequencer; jack: no JACK server running")
    monkeypatch.setattr(m, "open_system", none)
    ctrl, _ = make(tmp_path, FADERS)
    with caplog.at_level(logging.INFO):
        ctrl.start()
    ctrl.stop()
    assert "MIDI input is off" in caplog.text and ctrl.stats()["ports"] == []
    for endpoint in ("keys", "virtual"):
        ctrl, _ = make(tmp_path, FADERS, endpoint=endpoint)
        with pytest.raises(FacerigError, match="no MIDI system"):
            ctrl.start()


def test_auto_falls_back_past_an_api_that_raises_system_error(monkeypatch, caplog):
    import rtmidi

    tried = []

    class Probe:
        def __init__(self, api):
            tried.append(api)
            if api == "alsa":
                raise rtmidi.SystemError("MidiInAlsa::initialize: error creating ALSA sequencer client object.")
            self.api = api

    monkeypatch.setattr(midiport, "MidiSystem", Probe)
    monkeypatch.setattr(midiport, "_compiled", lambda: ["alsa", "jack"])
    monkeypatch.setattr(midiport, "_probe_skip", lambda name: None)
    monkeypatch.setattr(midiport, "_told", set())
    with caplog.at_level(logging.INFO):
        assert midiport.open_system("auto").api == "jack"
        assert midiport.open_system("auto").api == "jack"
    assert tried == ["alsa", "jack", "alsa", "jack"]
    assert caplog.text.count("using rtmidi's jack API (alsa: MidiInAlsa::initialize") == 1  # logged once
    with pytest.raises(MidiUnavailable, match="midi api alsa: MidiInAlsa::initialize"):
        midiport.open_system("alsa")
    with pytest.raises(MidiUnavailable, match="expected one of auto, alsa, jack"):
        midiport.open_system("oss")


# -- serve config and the command line ------------------------------------------------------------------
def test_the_midi_table_of_the_serve_config_is_checked(tmp_path):
    from facerig.runtime.config import ServeConfig, load_serve_config

    assert ServeConfig().endpoints.midi == "all" and ServeConfig().midi.api == "auto"  # SPEC §4
    path = tmp_path / "serve.toml"
    path.write_text('[midi]\napi = "oss"\n')
    with pytest.raises(ConfigError, match="serve.toml: midi.api: must be one of auto, alsa, jack"):
        load_serve_config(path)


@pytest.mark.parametrize("argv, words", [
    (["midi", "list", "--api", "oss"], "midi api 'oss': expected one of auto"),
    (["midi", "learn", "--axis", "mouth"], "expected REGION.AXIS"),
    (["midi", "learn", "--axis", "mouth.1", "--preset", "smile"], "not allowed with argument"),
])
def test_facerig_midi_errors_are_one_line(argv, words):
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "facerig", *argv], capture_output=True, text=True, timeout=60)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode != 0 and len(lines) == 1 and words in lines[0], res.stderr
