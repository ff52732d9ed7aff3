"""facerig.wire.midi: MSC, MTC, 14-bit and relative CCs, on the bytes real senders emit."""

from __future__ import annotations

import mido
import pytest
from hypothesis import given
from hypothesis import strategies as st

from facerig.wire import midi
from facerig.wire.midi import MidiFormatError, Timecode


def test_msc_go_from_a_lighting_desk_with_number_list_and_path():
    # F0 7F 01 02 01 01 "12.5" 00 "3" 00 "1" F7, as a desk sends it (device 1, lighting format 01)
    raw = bytes([0xF0, 0x7F, 0x01, 0x02, 0x01, 0x01]) + b"12.5\x003\x001" + bytes([0xF7])
    (msg,) = mido.parse_all(raw)
    sc = midi.parse_msc(msg.data)
    assert sc == midi.ShowControl(device_id=1, command_format=1, command="GO", cue="12.5", cue_list="3",
                                  cue_path="1")


@pytest.mark.parametrize("command", ["GO", "STOP", "RESUME", "LOAD"])
def test_encode_parse_round_trip(command):
    data = midi.encode_msc(command, device_id=0x70, cue="1.50", cue_list="2")
    sc = midi.parse_msc(data)
    assert (sc.command, sc.device_id, sc.cue, sc.cue_list, sc.cue_path) == (command, 0x70, "1.50", "2", None)


def test_commands_without_cue_data():
    for command in ("ALL_OFF", "RESET", "RESTORE"):
        assert midi.parse_msc(midi.encode_msc(command)).cue is None
    assert midi.parse_msc(midi.encode_msc("GO")).cue is None  # GO without a number: the next cue


def test_cue_numbers_compare_as_decimals():
    assert midi.cue_key("1.5") == midi.cue_key("1.50")
    assert midi.cue_key("2") < midi.cue_key("10")
    assert midi.cue_key("1.05") != midi.cue_key("1.5")
    with pytest.raises(MidiFormatError):
        midi.cue_key("one")


def test_device_ids_all_call_and_groups():
    assert midi.msc_addressed_to(0x7F, mine=3)
    assert midi.msc_addressed_to(3, mine=3)
    assert not midi.msc_addressed_to(4, mine=3)
    assert midi.msc_addressed_to(0x71, mine=3, groups={0x71})
    assert not midi.msc_addressed_to(0x72, mine=3, groups={0x71})


@pytest.mark.parametrize("data, words", [
    (b"\x7f\x01\x02", "too short"),
    (b"\x7f\x01\x03\x01\x01", "not a MIDI Show Control"),
    (b"\x7f\x01\x02\x01\x55", "unknown command"),
    (b"\x7f\x01\x02\x01\x01" + b"1\x002\x003\x004", "at most 3"),
    (b"\x7f\x01\x02\x01\x01" + b"1..2", "digits with dots"),
    (b"\x7f\x01\x02\x01\x01" + b"A", "digits with dots"),
    (b"\x7f\x01\x02\x01\x01" + b"\x00" * 200, "more than"),
    (b"\x7f\x01\x02\x01\x01\x81", "not a MIDI data byte"),
])
def test_malformed_msc_is_named(data, words):
    with pytest.raises(MidiFormatError, match=words):
        midi.parse_msc(data)


@given(st.binary(max_size=300))
def test_msc_parser_raises_only_its_own_error(data):
    try:
        midi.parse_msc(data)
    except MidiFormatError:
        pass


@pytest.mark.parametrize("fps", [24.0, 25.0, 29.97, 30.0])
def test_quarter_frames_give_the_time_two_frames_on(fps):
    tc = Timecode(1, 2, 3, 4, fps)
    clock = midi.QuarterFrameClock()
    out = [clock.feed(b) for b in midi.quarter_frames(tc)]
    assert out[:7] == [None] * 7
    assert out[7] == Timecode(1, 2, 3, 6, fps)
    assert out[7].total_seconds == pytest.approx(3723 + 6 / (30 if fps == 29.97 else fps))


def test_quarter_frames_out_of_order_restart_the_assembly():
    clock = midi.QuarterFrameClock()
    qf = midi.quarter_frames(Timecode(0, 0, 10, 0, 25.0))
    assert [clock.feed(b) for b in qf[:4] + qf[6:]] == [None] * 6  # pieces 4, 5 lost: no time
    assert [clock.feed(b) for b in qf][-1] == Timecode(0, 0, 10, 2, 25.0)


def test_quarter_frames_wrap_at_midnight():
    clock = midi.QuarterFrameClock()
    out = [clock.feed(b) for b in midi.quarter_frames(Timecode(23, 59, 59, 29, 30.0))]
    assert out[-1] == Timecode(0, 0, 0, 1, 30.0)


def test_mtc_full_frame():
    data = bytes([0x7F, 0x7F, 0x01, 0x01, 0x61, 0x02, 0x03, 0x04])  # rate 3 (30 fps), 01:02:03:04
    assert midi.is_mtc_full_frame(data)
    assert midi.parse_mtc_full_frame(data) == Timecode(1, 2, 3, 4, 30.0)
    with pytest.raises(MidiFormatError, match="not a time"):
        midi.parse_mtc_full_frame(bytes([0x7F, 0x7F, 0x01, 0x01, 0x20, 0x02, 0x03, 0x1F]))  # frame 31 at 25
    with pytest.raises(MidiFormatError, match="expected"):
        midi.parse_mtc_full_frame(bytes([0x7F, 0x7F, 0x01, 0x01, 0x20]))


@pytest.mark.parametrize("style, value, step", [
    ("twos_complement", 1, 1), ("twos_complement", 63, 63), ("twos_complement", 127, -1),
    ("twos_complement", 65, -63), ("offset", 64, 0), ("offset", 65, 1), ("offset", 63, -1),
    ("sign_magnitude", 1, 1), ("sign_magnitude", 65, -1), ("sign_magnitude", 0x40 | 5, -5),
])
def test_relative_encoder_styles(style, value, step):
    assert midi.relative_step(value, style) == step


def test_relative_encoder_rejects_bad_values():
    with pytest.raises(MidiFormatError):
        midi.relative_step(128, "offset")
    with pytest.raises(ValueError, match="unknown relative style"):
        midi.relative_step(1, "gray")


def test_14bit_cc_moves_in_steps_finer_than_7bit():
    pair = midi.Pair14()
    assert pair.feed(0, 33, 5) is None  # an LSB before its MSB says nothing yet
    assert pair.feed(0, 1, 64) == (1, (64 << 7) / 16383)
    key, value = pair.feed(0, 33, 1)
    assert key == 1 and 0 < value - (64 << 7) / 16383 < 1 / 127
    assert pair.feed(0, 1, 64) == (1, (64 << 7) / 16383)  # a new MSB resets the LSB
    assert pair.feed(1, 33, 1) is None  # channels are apart
    assert pair.feed(0, 70, 1) is None  # not a 14-bit controller


def test_pitch_bend_is_centred_and_reaches_both_ends():
    assert midi.pitch_bend_unit(0) == 0.0
    assert midi.pitch_bend_unit(-8192) == -1.0
    assert midi.pitch_bend_unit(8191) == 1.0
    with pytest.raises(MidiFormatError):
        midi.pitch_bend_unit(9000)
