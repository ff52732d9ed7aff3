"""The show folder, live, against a real control state: presets saved and recalled through show.toml,
edits reloaded (a bad one kept out), clips on region subsets, joined clips, cues as an operator fires
them, takes (and folders that cannot take them), timecode chase.  Frames are stepped by hand with a
made-up clock; the show's own thread (reloads, saves) is waited for by polling, under a hang guard."""

import errno
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from facerig.control.source import ShowError
from facerig.control.state import ControlEvent, ControlState, SmoothingConfig
from facerig.show.show import Show
from facerig.show.showfile import STATE_FILE, parse_show_text
from facerig.wire.track import read_track
from waiting import wait_for

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}
DIMS = {"eyes": 2, "mouth": 2}

SHOW = """\
# Act one.  This comment, and the ones below, must survive preset saves.
[settings]
blend_s = 0.0        # clips cut in: the tests read exact clip values
window_s = 0.5

[presets.neutral]    # the rest pose
eyes = [0.0, 0.0]
mouth = [0.0, 0.0]

[presets.smile]
mouth = [2.0, 0.5]   # mouth only: the eyes stay live

[clips.blink]
file = "clips/blink.jsonl"
regions = ["eyes"]

[clips.ramp]
file = "clips/ramp.jsonl"

[[cues]]
number = 1
preset = "smile"
seconds = 1.0

[[cues]]
number = "2"
clip = "blink"
loop = true

[[cues]]
number = 3
clip_stop = true

[[cues]]
number = 10
actions = [{ preset = "neutral" }, { clip = "ramp" }]
"""


def write_track(path, eyes, mouth=None, fps=10.0):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        for i, e in enumerate(eyes):
            row = {"t": i / fps, "eyes": [float(e), 0.0]}
            if mouth is not None:
                row["mouth"] = [float(mouth[i]), 0.0]
            fh.write(json.dumps(row) + "\n")


def make_folder(tmp_path, text=SHOW):
    folder = tmp_path / "show"
    write_track(folder / "clips/blink.jsonl", [0.0, -3.0, -3.0, 0.0])
    write_track(folder / "clips/ramp.jsonl", np.arange(10) * 0.1, mouth=np.arange(10) * -0.1)
    (folder / "show.toml").write_text(text)
    return folder


@dataclass
class FakeFrame:
    t: float
    latents: dict


class Rig:
    """A control state and a show on one made-up clock; ``frames(n)`` renders n frames 0.1 s apart."""

    def __init__(self, folder, start_thread=True, **kw):
        self.t = 1000.0
        self.state = ControlState(BOUNDS, SmoothingConfig(time_constant=0), clock=lambda: self.t)
        self.show = Show(folder, self.state, poll_s=0.01, clock=lambda: self.t, **kw)
        self.tap = self.show.tap(self.state)
        if start_thread:
            self.show.start()
        self.frames(1)  # the loop has been running: the show's clock has a previous frame

    def frames(self, n=1, dt=0.1):
        snap = None
        for _ in range(n):
            self.t += dt
            self.show.advance(self.t)
            snap = self.state.snapshot(self.t)
            self.show.observe(snap)
            self.show.frame_rendered(FakeFrame(self.t, dict(snap.latents)))
        return snap

    def send(self, region, *values, source="osc"):
        self.tap.apply(ControlEvent(source, tuple((region, i, float(v)) for i, v in enumerate(values)),
                                    received=self.t))

    def targets(self):
        return self.state.snapshot(self.t).targets

    def close(self):
        self.show.close()


@pytest.fixture
def rig(tmp_path):
    r = Rig(make_folder(tmp_path))
    yield r
    r.close()


def reason(call, *args):
    with pytest.raises(ShowError) as info:
        call(*args)
    return info.value.reason


# -- presets ------------------------------------------------------------------------------------------------
def test_preset_save_and_recall_round_trip_through_show_toml_with_its_comments(tmp_path):
    folder = make_folder(tmp_path)
    rig = Rig(folder)
    try:
        rig.send("eyes", 1.5, -0.5)
        rig.send("mouth", 2.25, 1.0)
        rig.frames(1)
        rig.show.preset_save("grin")
        path = folder / "show.toml"
        assert wait_for(lambda: "grin" in path.read_text())
        text = path.read_text()
        for line in SHOW.splitlines():
            assert line in text  # every comment and line the operator wrote is still there
        assert parse_show_text(text, "show.toml", DIMS).presets["grin"] == {"eyes": (1.5, -0.5),
                                                                         "mouth": (2.25, 1.0)}
        rig.send("eyes", -3.0, 3.0)
        rig.send("mouth", 0.0, 0.0)
        rig.frames(1)
        rig.show.preset_recall("grin", 0.5)
        rig.frames(6)
        assert rig.targets() == {"eyes": (1.5, -0.5), "mouth": (2.25, 1.0)}
        assert rig.show.status()["preset"] == "grin"
        assert wait_for(lambda: (folder / STATE_FILE).exists()
                        and json.loads((folder / STATE_FILE).read_text())["preset"] == "grin")
    finally:
        rig.close()
    # After a restart the last recalled preset is where the face starts.
    again = Rig(folder)
    try:
        assert "grin" in again.show.names()["presets"]
        again.frames(1)
        assert again.targets() == {"eyes": (1.5, -0.5), "mouth": (2.25, 1.0)}
    finally:
        again.close()


def test_a_recall_fades_over_its_seconds_and_only_on_the_preset_regions(rig):
    rig.send("eyes", 1.0, 1.0)
    rig.frames(1)
    rig.show.preset_recall("smile", 1.0)
    mouth = [rig.frames(1).targets["mouth"][0] for _ in range(12)]
    assert mouth[4] == pytest.approx(1.0)  # halfway at 0.5 s (an S-curve: half the way at half the time)
    assert mouth[9:] == [2.0, 2.0, 2.0] and all(a <= b for a, b in zip(mouth, mouth[1:], strict=False))
    assert rig.targets()["eyes"] == (1.0, 1.0)  # not in the preset: untouched
    rig.show.preset_recall("neutral", 2.0, velocity=1.0)  # a hard hit: the fade shortens to nothing
    rig.frames(1)
    assert rig.targets() == {"eyes": (0.0, 0.0), "mouth": (0.0, 0.0)}


def test_names_the_address_space_uses_are_refused(rig):
    for name in ("save", "eyes", "a/b", "../x", "go", ""):
        assert reason(rig.show.preset_save, name) == "bad_name"
    assert reason(rig.show.preset_recall, "nope") == "unknown_preset"
    assert reason(rig.show.preset_recall, "smile", -1.0) == "bad_value"


def test_a_show_without_a_folder_creates_it_only_when_it_writes(tmp_path):
    folder = tmp_path / "later"
    rig = Rig(folder)
    try:
        rig.frames(3)
        assert reason(rig.show.cue_go) == "end_of_cues"
        assert not folder.exists()
        rig.send("eyes", 0.5, 0.5)
        rig.frames(1)
        rig.show.preset_save("first")
        assert wait_for(lambda: (folder / "show.toml").exists() and "first" in (folder / "show.toml").read_text())
        assert "# facerig show file" in (folder / "show.toml").read_text()
    finally:
        rig.close()


# -- reloads ------------------------------------------------------------------------------------------------
def test_a_bad_edit_is_reported_and_the_last_good_version_kept_until_it_is_fixed(rig):
    path = rig.show.path
    path.write_text(SHOW + "\n[presets.wink]\neyes = [1, 2, 3]\n")
    assert wait_for(lambda: rig.show.status()["reload_error"] is not None)
    err = rig.show.status()["reload_error"]
    assert "show.toml" in err and "presets.wink.eyes" in err
    assert "wink" not in rig.show.names()["presets"] and "smile" in rig.show.names()["presets"]
    rig.show.cue_go("1")  # the last good show still runs
    path.write_text(SHOW + "\n[presets.wink]\neyes = [1, 2]\n")
    assert wait_for(lambda: "wink" in rig.show.names()["presets"])
    assert rig.show.status()["reload_error"] is None


def test_a_missing_clip_file_is_counted_and_picked_up_once_it_appears(tmp_path):
    folder = make_folder(tmp_path, SHOW.replace('file = "clips/ramp.jsonl"', 'file = "clips/later.jsonl"'))
    rig = Rig(folder)
    try:
        assert reason(rig.show.clip_play, "ramp") == "bad_clip"
        assert "later.jsonl" in rig.show.status()["clip_errors"]["ramp"]
        assert reason(rig.show.cue_go, "10") == "bad_clip"  # the cue's preset still ran
        assert rig.show.status()["transitions"][0]["preset"] == "neutral"
        write_track(folder / "clips/later.jsonl", [1.0, 2.0])
        assert wait_for(lambda: "ramp" not in rig.show.status()["clip_errors"])
        rig.show.clip_play("ramp")
    finally:
        rig.close()


# -- clips --------------------------------------------------------------------------------------------------
def test_a_clip_on_some_regions_leaves_the_others_live(rig):
    rig.show.clip_play("blink", loop=True)
    rig.send("mouth", 3.0, -1.0)
    eyes = []
    for _ in range(9):
        rig.send("mouth", 3.0, -1.0)  # live input between frames
        snap = rig.frames(1)
        eyes.append(snap.targets["eyes"][0])
        assert snap.targets["mouth"] == (3.0, -1.0)
    assert eyes == pytest.approx([-3.0, -3.0, 0.0, 0.0, -3.0, -3.0, 0.0, 0.0, -3.0], abs=1e-9)  # 0.4 s loop


def test_speed_and_stop(rig):
    rig.show.clip_play("ramp")
    rig.frames(2)
    assert rig.show.status()["playing"][0]["pos"] == pytest.approx(0.2)
    rig.show.clip_speed(0.5)
    rig.frames(2)
    assert rig.show.status()["playing"][0]["pos"] == pytest.approx(0.3)
    assert reason(rig.show.clip_speed, float("nan")) == "bad_value"
    rig.show.clip_stop()
    held = rig.targets()
    rig.frames(3)
    assert rig.targets() == held and rig.show.status()["clip"] is None  # stopped where it was
    assert reason(rig.show.clip_speed, 1.0) == "no_clip"


def test_a_clip_ends_once_through(rig):
    rig.show.clip_play("ramp")
    rig.frames(12)
    assert rig.targets()["eyes"][0] == pytest.approx(0.9) and rig.targets()["mouth"][0] == pytest.approx(-0.9)
    assert rig.show.status()["clip"] is None


def test_a_clip_that_follows_another_joins_it_at_the_best_matching_frames(tmp_path):
    """``a`` rises 0..9; ``next = "b"`` whose frames 0..2 (20, 12, 8.5) match nothing in a's last half
    second and whose frame 3 (6) is a's frame 6, then falls to 0: b starts there, so the face never shows
    20, 12 or 8.5 and never jumps (played end to start it would jump 9 -> 20)."""
    folder = tmp_path / "show"
    write_track(folder / "a.jsonl", np.arange(10.0) * 0.4)
    write_track(folder / "b.jsonl", np.array([20, 12, 8.5, 6, 5, 4, 3, 2, 1, 0]) * 0.4)
    (folder / "show.toml").write_text('[settings]\nwindow_s = 0.5\nblend_s = 0.2\n'
                                      '[clips.a]\nfile = "a.jsonl"\nregions = ["eyes"]\nnext = "b"\n'
                                      '[clips.b]\nfile = "b.jsonl"\nregions = ["eyes"]\n')
    rig = Rig(folder)
    try:
        rig.show.clip_play("a")
        seen, clips = [], []
        for _ in range(20):
            seen.append(rig.frames(1).targets["eyes"][0] / 0.4)
            clips.append(rig.show.status()["clip"])
        assert "b" in clips and clips[-1] is None  # b took over, then ended
        assert max(seen) <= 6.0 + 1e-9  # a never got past its frame 6: that is where b joined
        assert max(abs(x - y) for x, y in zip(seen, seen[1:], strict=False)) <= 2.0 + 1e-9  # end to start: 11
        assert seen[-1] == pytest.approx(0.0)
    finally:
        rig.close()


def test_clips_chase_timecode_when_the_show_says_so(tmp_path):
    folder = make_folder(tmp_path, SHOW.replace("window_s = 0.5", "window_s = 0.5\nchase_timecode = true"))
    rig = Rig(folder)
    try:
        rig.show.clip_play("ramp")
        rig.show.timecode(3600.0)
        rig.frames(5)
        assert rig.show.status()["playing"][0]["pos"] == 0.0  # no timecode running: it holds
        rig.show.timecode(3600.2)
        rig.frames(1)
        assert rig.show.status()["playing"][0]["pos"] == pytest.approx(0.2)
        rig.show.timecode(3600.1)  # the timeline went back: so does the clip
        rig.frames(1)
        assert rig.show.status()["playing"][0]["pos"] == pytest.approx(0.1)
    finally:
        rig.close()


# -- cues ---------------------------------------------------------------------------------------------------
def test_cues_as_an_operator_fires_them(rig):
    st = rig.show.status
    assert st()["standby"] == "1"
    rig.show.cue_go()  # GO: the standby cue, 1 (smile over 1 s)
    rig.frames(3)
    assert (st()["standby"], st()["cue"], st()["cues_running"]) == ("2", "1", ["1"])
    rig.show.cue_stop("1")  # STOP 1: the fade holds where it is
    held = rig.targets()
    rig.frames(5)
    assert rig.targets() == held
    rig.show.cue_resume()  # RESUME: it goes on
    rig.frames(10)
    assert rig.targets()["mouth"] == (2.0, 0.5)
    rig.show.cue_go("2.0")  # cue numbers are decimals: 2.0 is cue "2"
    rig.frames(1)
    assert st()["clip"] == "blink" and st()["standby"] == "3"
    rig.show.cue_stop()  # STOP with no number: everything holds
    pos = st()["playing"][0]["pos"]
    rig.frames(3)
    assert st()["playing"][0]["pos"] == pos and st()["playing"][0]["paused"]
    rig.show.cue_resume("2")
    rig.frames(1)
    assert st()["playing"][0]["pos"] > pos
    rig.show.cue_go()  # 3: clip_stop
    assert st()["clip"] is None and st()["standby"] == "10"
    rig.show.cue_load("1")  # LOAD: stands by, nothing moves
    assert st()["standby"] == "1" and not st()["transitions"]
    rig.show.cue_go("10")  # a cue with two actions
    rig.frames(1)
    assert st()["clip"] == "ramp" and st()["standby"] is None
    assert reason(rig.show.cue_go) == "end_of_cues"
    assert reason(rig.show.cue_go, "7") == "unknown_cue"
    assert reason(rig.show.cue_go, "x1") == "bad_cue"
    rig.show.all_off()  # ALL_OFF: nothing plays, the face goes to neutral
    rig.frames(1)
    assert st()["clip"] is None and rig.targets() == {"eyes": (0.0, 0.0), "mouth": (0.0, 0.0)}
    rig.show.reset()  # RESET: back to the top of the list
    assert st()["standby"] == "1" and st()["cue"] is None


def test_the_standby_cue_survives_a_restart(tmp_path):
    folder = make_folder(tmp_path)
    rig = Rig(folder)
    rig.show.cue_go("2")
    assert wait_for(lambda: (folder / STATE_FILE).exists()
                    and json.loads((folder / STATE_FILE).read_text())["standby"] == "3")
    rig.close()
    again = Rig(folder)
    try:
        assert again.show.status()["standby"] == "3"
    finally:
        again.close()


# -- takes --------------------------------------------------------------------------------------------------
def test_a_take_is_a_track_of_the_rendered_frames_and_the_controls_behind_them(rig):
    name = rig.show.record_start("scene")
    assert name == "scene"
    rendered = []
    for i in range(5):
        rig.send("eyes", i * 0.5, 0.0)
        rendered.append(dict(rig.frames(1).latents))
    rig.show.cue_go("1")
    rig.frames(1)
    rig.show.record_stop()
    assert rig.show.record_start("scene") == "scene-2"  # a new take, never appended to the old one
    rig.frames(2)
    rig.close()
    take = read_track(rig.show.folder / "takes/scene.jsonl")
    assert take.header["format"] == "facerig-take" and take.header["version"] == 1
    assert take.header["regions"] == DIMS and take.header["start"] == pytest.approx(1000.1)
    assert len(take) == 6
    assert take.times[:5] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    for i, latents in enumerate(rendered):
        assert take.frame(i) == {r: list(v) for r, v in latents.items()}
    first = take.extra[0]["controls"]
    assert first == [{"source": "osc", "axes": [["eyes", 0, 0.0], ["eyes", 1, 0.0]]}]
    assert {"source": "show", "command": "cue_go", "args": ["1"]} in take.extra[5]["controls"]
    assert len(read_track(rig.show.folder / "takes/scene-2.jsonl")) == 2
    assert rig.show.status()["last_take"]["written"] == 2


def test_a_take_plays_back_as_a_clip(tmp_path):
    folder = make_folder(tmp_path)
    rig = Rig(folder)
    rig.show.record_start("moves")
    for i in range(6):
        rig.send("mouth", i * 0.25, 0.0)
        rig.frames(1)
    rig.show.record_stop()
    rig.close()
    (folder / "show.toml").write_text(SHOW + '\n[clips.moves]\nfile = "takes/moves.jsonl"\nregions = ["mouth"]\n')
    again = Rig(folder)
    try:
        again.show.clip_play("moves")
        seen = [again.frames(1).targets["mouth"][0] for _ in range(7)]
        assert seen == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.25, 1.25, 1.25])
    finally:
        again.close()


def test_recording_twice_and_stopping_nothing_are_refused(rig):
    rig.show.record_start("a")
    assert reason(rig.show.record_start, "b") == "already_recording"
    rig.show.record_stop()
    assert reason(rig.show.record_stop) == "not_recording"
    assert reason(rig.show.record_start, "../evil") == "bad_name"


def test_a_takes_folder_that_cannot_be_written_is_counted_and_the_show_goes_on(tmp_path):
    folder = make_folder(tmp_path)
    (folder / "takes").write_text("not a folder")  # mkdir and open fail for real (ENOTDIR, EEXIST)
    rig = Rig(folder)
    try:
        rig.show.record_start("lost")
        rig.show.clip_play("ramp")
        rig.frames(5)
        assert wait_for(lambda: rig.show.status()["recording"]["failed"] == 5)
        rec = rig.show.status()["recording"]
        assert rec["written"] == 0 and rec["error"]
        assert rig.show.status()["playing"][0]["pos"] == pytest.approx(0.5)  # the show kept playing
        rig.show.record_stop()
    finally:
        rig.close()


def test_a_read_only_takes_folder(tmp_path):
    from helpers import read_only_folder

    folder = make_folder(tmp_path)
    (folder / "takes").mkdir()
    with read_only_folder(folder / "takes"):
        rig = Rig(folder)
        try:
            rig.show.record_start("ro")
            rig.frames(3)
            assert wait_for(lambda: rig.show.status()["recording"]["failed"] == 3)
            error = rig.show.status()["recording"]["error"]
            assert "Permission denied" in error or "Operation not permitted" in error, error
            assert rig.show.status()["recording"]["written"] == 0
        finally:
            rig.close()


def test_a_read_only_show_folder_keeps_a_saved_preset_recallable_and_says_why_it_is_not_saved(tmp_path):
    from helpers import read_only_folder

    folder = make_folder(tmp_path)
    before = (folder / "show.toml").read_text()
    with read_only_folder(folder):
        rig = Rig(folder)
        try:
            rig.send("mouth", 2.25, 1.0)
            rig.frames(1)
            rig.show.preset_save("grin")
            assert wait_for(lambda: rig.show.status()["errors"].get("save_errors", 0) == 1)
            assert "preset grin: cannot save to" in rig.show.status()["save_error"]
            assert rig.show.status()["unsaved_presets"] == ["grin"]
            rig.send("mouth", 0.0, 0.0)
            rig.frames(1)
            rig.show.preset_recall("grin", 0.0)  # the show goes on: the preset is recallable all the same
            rig.frames(2)
            assert rig.targets()["mouth"] == (2.25, 1.0)
        finally:
            rig.close()
    assert (folder / "show.toml").read_text() == before


def test_a_full_disk_loses_the_frames_it_cannot_hold_and_no_line_is_left_half_written(tmp_path):
    """/dev/full fails every write with ENOSPC, as a full disk does."""
    def full(path: Path) -> int:
        path.parent.mkdir(parents=True, exist_ok=True)
        return os.open("/dev/full", os.O_WRONLY)

    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    rig = Rig(make_folder(tmp_path), take_opener=full)
    try:
        rig.show.record_start("full")
        rig.frames(4)
        assert wait_for(lambda: rig.show.status()["recording"]["failed"] == 4)
        assert os.strerror(errno.ENOSPC) in rig.show.status()["recording"]["error"]
        assert rig.show.status()["recording"]["written"] == 0
    finally:
        rig.close()


def test_a_bounded_queue_drops_rows_rather_than_wait(tmp_path):
    """A writer that cannot keep up (here: blocked in its opener) never makes the frame loop wait."""
    import threading

    release = threading.Event()

    def slow(path: Path) -> int:
        release.wait(60)
        path.parent.mkdir(parents=True, exist_ok=True)
        return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)

    rig = Rig(make_folder(tmp_path), take_opener=slow, take_queue_rows=4)
    try:
        rig.show.record_start("slow")
        rig.frames(10)  # returns: the rows beyond the queue's 4 are dropped, not waited for
        rec = rig.show.status()["recording"]
        assert rec["frames"] == 4 and rec["dropped"] == 6
        release.set()
        assert wait_for(lambda: rig.show.status()["recording"]["written"] == 4)
    finally:
        release.set()
        rig.close()
