"""facerig.wire.track: parameter tracks in both SPEC §1 spellings, with errors that name the line."""

from __future__ import annotations

import pytest

from facerig.wire.track import TrackError, format_track, read_track, track_format, write_track

ROWS = [{"t": 0.0, "eyes": [0.5, -1.0], "mouth": [2.0, 0.0], "tracked": True},
        {"t": 0.04, "eyes": [0.25, -1.0], "mouth": [2.0, 0.5], "tracked": False}]


def test_format_by_extension(tmp_path):
    assert track_format(tmp_path / "a.jsonl") == "jsonl"
    assert track_format(tmp_path / "a.NDJSON") == "jsonl"
    assert track_format(tmp_path / "a.CSV") == "csv"
    with pytest.raises(TrackError, match="unknown track format"):
        track_format(tmp_path / "a.txt")


def test_csv_has_the_spec_header(tmp_path):
    lines = format_track(ROWS, ["eyes", "mouth"], "csv").splitlines()
    assert lines[0] == "t,eyes.0,eyes.1,mouth.0,mouth.1,tracked"
    assert lines[1] == "0.0,0.5,-1.0,2.0,0.0,1" and lines[2].endswith(",0")


@pytest.mark.parametrize("name", ["t.jsonl", "t.csv"])
def test_round_trip(tmp_path, name):
    write_track(tmp_path / name, ROWS, ["eyes", "mouth"])
    track = read_track(tmp_path / name)
    assert track.times == [0.0, 0.04]
    assert track.latents == {"eyes": [[0.5, -1.0], [0.25, -1.0]], "mouth": [[2.0, 0.0], [2.0, 0.5]]}
    assert track.frame(1) == {"eyes": [0.25, -1.0], "mouth": [2.0, 0.5]}
    assert str(track.extra[1]["tracked"]) in ("False", "0")


def test_frames_without_t_are_spaced_at_fps(tmp_path):
    (tmp_path / "a.jsonl").write_text('{"mouth": [0, 1]}\n{"mouth": [0, 2]}\n\n{"mouth": [0, 3]}\n')
    track = read_track(tmp_path / "a.jsonl", fps=25)
    assert track.times == pytest.approx([0.0, 0.04, 0.08])
    (tmp_path / "b.csv").write_text("mouth.0,mouth.1\n0,1\n0,2\n")
    assert read_track(tmp_path / "b.csv", fps=10).times == pytest.approx([0.0, 0.1])


def test_a_take_header_and_unknown_keys_are_ignored(tmp_path):
    (tmp_path / "take.jsonl").write_text('{"format": "facerig-take", "version": 1, "start": 1.5}\n'
                                         '{"t": 0, "eyes": [1, 2], "controls": [{"eyes": [1, 2]}]}\n')
    track = read_track(tmp_path / "take.jsonl")
    assert track.header["format"] == "facerig-take"
    assert track.latents == {"eyes": [[1.0, 2.0]]} and track.extra[0]["controls"] == [{"eyes": [1, 2]}]


@pytest.mark.parametrize("name, text, words", [
    ("a.jsonl", '{"eyes": [0, 1]}\n{"eyes": [0, 1, 2]}\n', r"a.jsonl:2: 'eyes' has 3 axes"),
    ("a.jsonl", '{"eyes": [0, 1]}\nnot json\n', r"a.jsonl:2: not JSON"),
    ("a.jsonl", '{"t": 1, "eyes": [0, 1]}\n{"t": 0.5, "eyes": [0, 1]}\n', r"a.jsonl:2: t = 0.5 goes back"),
    ("a.jsonl", '{"t": 0, "eyes": [0, 1]}\n{"eyes": [0, 1]}\n', r"a.jsonl:2: 't' must be on every frame"),
    ("a.jsonl", '{"eyes": [0, 1]}\n{"mouth": [0, 1]}\n', r"a.jsonl:2: regions \['mouth'\] differ"),
    ("a.jsonl", '{"eyes": [0, NaN]}\n', r"a.jsonl:1: 'eyes': not a finite number"),
    ("a.jsonl", '[1, 2]\n', r"a.jsonl:1: expected a JSON object"),
    ("a.jsonl", '{"t": 0}\n', r"a.jsonl:1: no region latents"),
    ("a.jsonl", '\n', r"no frames"),
    ("a.csv", "t,eyes.0,eyes.1\n0,1,x\n", r"a.csv:2: eyes.1: 'x' is not a number"),
    ("a.csv", "t,eyes.0,eyes.1\n0,1\n", r"a.csv:2: 2 cells, the header has 3"),
    ("a.csv", "t,eyes.0,eyes.2\n0,1,2\n", r"a.csv:1: 'eyes' columns must be"),
    ("a.csv", "t,tracked\n0,1\n", r"a.csv:1: no REGION.k columns"),
    ("a.csv", "", r"a.csv: empty"),
])
def test_bad_lines_are_named(tmp_path, name, text, words):
    (tmp_path / name).write_text(text)
    with pytest.raises(TrackError, match=words):
        read_track(tmp_path / name)


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(TrackError, match="no such file"):
        read_track(tmp_path / "none.jsonl")
    (tmp_path / "bin.jsonl").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(TrackError, match="not UTF-8"):
        read_track(tmp_path / "bin.jsonl")
