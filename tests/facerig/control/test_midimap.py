"""facerig.control.midimap: curves and their inverses, the edits `facerig midi learn` makes, the learner."""

from __future__ import annotations

import dataclasses
import os
import tomllib

import pytest

from facerig.control import midimap
from facerig.control.midimap import CCMap, Learner
from facerig.errors import ConfigError


@pytest.mark.parametrize("curve", midimap.CURVES)
def test_curves_keep_the_ends_and_invert(curve):
    m = CCMap(control=1, region="eyes", min=-1.0, max=3.0, curve=curve, shape=2.5)
    assert midimap.to_latent(m, 0.0) == pytest.approx(-1.0) and midimap.to_latent(m, 1.0) == pytest.approx(3.0)
    for u in (0.0, 0.1, 0.37, 0.5, 0.9, 1.0):
        assert midimap.from_latent(m, midimap.to_latent(m, u)) == pytest.approx(u)
    assert midimap.from_latent(m, 99.0) == 1.0 and midimap.from_latent(m, -99.0) == 0.0  # clipped to the travel


def test_a_reversed_range_turns_the_control_around():
    m = CCMap(control=1, region="eyes", min=4.0, max=-4.0)
    assert midimap.to_latent(m, 0.0) == 4.0 and midimap.to_latent(m, 1.0) == -4.0
    assert midimap.from_latent(m, 2.0) == pytest.approx(0.25)


def test_the_shipped_mapping_is_valid_and_documents_every_key():
    path = midimap.shipped_mapping()
    mapping = midimap.load_mapping(path)
    assert mapping.cc and mapping.pitchbend
    text = path.read_text()
    for cls in (midimap.CCMap, midimap.NoteMap, midimap.MSCOptions, midimap.FeedbackOptions):
        for f in dataclasses.fields(cls):
            assert f"{f.name} " in text or f"{f.name}=" in text, f"{cls.__name__}.{f.name} is not documented"


MAPPING = """# my show's controls
[msc]
device_id = 1

# faders
[[cc]]
control = 7
region = "mouth"
axis = 1   # the jaw

# the smile pad
[[note]]
note = 36
action = "preset"
name = "smile"

[[cc]]
control = 8
region = "eyes"
"""


def test_add_entry_appends_and_keeps_comments(tmp_path):
    path = tmp_path / "midi.toml"
    path.write_text(MAPPING)
    replaced = midimap.add_entry(path, "cc", {"control": 9, "channel": 2, "region": "mouth", "axis": 0})
    assert replaced == []
    text = path.read_text()
    assert text.startswith(MAPPING) and "axis = 1   # the jaw" in text
    assert [c["control"] for c in tomllib.loads(text)["cc"]] == [7, 8, 9]


def test_add_entry_replaces_the_control_and_the_axis_it_supersedes(tmp_path):
    path = tmp_path / "midi.toml"
    path.write_text(MAPPING)
    # the same note: the pad is learnt anew
    replaced = midimap.add_entry(path, "note", {"note": 36, "action": "clip", "name": "blink"})
    assert replaced == [("note", {"note": 36, "action": "preset", "name": "smile"})]
    # a new control for mouth.1 replaces cc 7, which drove it; eyes.0 keeps cc 8
    replaced = midimap.add_entry(path, "cc", {"control": 3, "bits": 14, "region": "mouth", "axis": 1})
    assert [r[1]["control"] for r in replaced] == [7]
    text = path.read_text()
    table = tomllib.loads(text)
    assert [c["control"] for c in table["cc"]] == [8, 3] and table["note"] == [
        {"note": 36, "action": "clip", "name": "blink"}]
    assert "# faders" in text and "# the smile pad" in text and "# my show's controls" in text
    assert "\n\n\n" not in text
    # a 14-bit pair's LSB (3 + 32) is taken too: a control on 35 replaces it
    replaced = midimap.add_entry(path, "cc", {"control": 35, "region": "eyes", "axis": 1})
    assert [r[1]["control"] for r in replaced] == [3]
    # keeping the other controls of an axis
    midimap.add_entry(path, "cc", {"control": 11, "region": "eyes", "axis": 1}, replace_axis=False)
    assert [c["control"] for c in tomllib.loads(path.read_text())["cc"]] == [8, 35, 11]


def test_add_entry_on_a_new_file_starts_from_the_mapping_in_use(tmp_path):
    path = tmp_path / "show" / "midi.toml"
    midimap.add_entry(path, "note", {"note": 40, "action": "cue_go"}, template=midimap.shipped_mapping())
    text = path.read_text()
    shipped = midimap.shipped_mapping().read_text()
    assert text.startswith(shipped)
    mapping = midimap.load_mapping(path)
    assert [n.note for n in mapping.note] == [40] and len(mapping.cc) == len(midimap.load_mapping(
        midimap.shipped_mapping()).cc)
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


def test_add_entry_never_writes_a_file_that_would_not_load(tmp_path):
    path = tmp_path / "midi.toml"
    path.write_text(MAPPING)
    with pytest.raises(ConfigError, match="cc\\[1\\].control"):
        midimap.add_entry(path, "cc", {"control": 300, "region": "eyes"})
    assert path.read_text() == MAPPING
    assert [p.name for p in tmp_path.iterdir()] == ["midi.toml"]  # no temporary file left behind
    path.write_text('cc = [{ control = 1, region = "eyes" }]\n')
    with pytest.raises(ConfigError, match="inline array"):
        midimap.add_entry(path, "cc", {"control": 2, "region": "eyes"})


def test_the_learner_finds_a_fader_among_noise():
    lr = Learner()
    lr.feed_cc(0, 64, 127)  # a sustain pedal, once
    for v in range(0, 128, 3):
        lr.feed_cc(1, 7, v)
    lr.feed_cc(0, 64, 0)
    d = lr.control()
    assert d.table == "cc" and d.keys == {"control": 7, "channel": 2}
    assert any("cc 7, channel 2" in line and "values 0..126" in line for line in lr.summary())


def test_the_learner_sees_a_14bit_pair():
    lr = Learner()
    for v in range(0, 16383, 300):
        lr.feed_cc(0, 3, v >> 7)
        lr.feed_cc(0, 35, v & 0x7F)
    d = lr.control()
    assert d.keys == {"control": 3, "channel": 1, "bits": 14}
    assert any("14-bit with cc 35" in line for line in lr.summary())


@pytest.mark.parametrize("values, style", [
    ([1, 1, 2, 1, 127, 127], "twos_complement"),
    ([65, 65, 66, 63, 63], "offset"),
    ([1, 2, 1, 65, 66], "sign_magnitude"),
])
def test_the_learner_tells_relative_encoders(values, style):
    lr = Learner()
    for v in values:
        lr.feed_cc(0, 20, v)
    assert lr.control().keys == {"control": 20, "channel": 1, "mode": "relative", "relative": style}
    assert lr.control(relative="offset").keys["relative"] == "offset"  # the user's word wins


def test_the_learner_takes_a_pitch_bend_and_a_pad():
    lr = Learner()
    for p in range(-8192, 8191, 512):
        lr.feed_bend(4, p)
    lr.feed_note(9, 36, 0)  # a note-off
    assert lr.pad() is None
    lr.feed_note(9, 36, 99)
    assert lr.control().table == "pitchbend" and lr.control().keys == {"channel": 5}
    assert lr.pad().keys == {"note": 36, "channel": 10}
